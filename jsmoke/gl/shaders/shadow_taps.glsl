// Shadow-map lookups shared by the mesh pass (hard_lit: 2x2 PCF) and the particle pass
// (soft_lit: the external shadow's soft weight). The same arithmetic, in the same order,
// as jsmoke/_shadow.py (`shadow_taps`, `hard_lit`, `soft_lit`): the light is projected by
// dot products with its axes (not a matrix) so that s, t and the linear light depth z are
// formed as the JAX path forms them, and the four texels are read with texelFetch and
// weighted by hand, because what a sampler2DShadow with LINEAR filtering returns is
// implementation-defined (MODEL.md 3).

uniform vec3 u_light_eye;
uniform vec3 u_light_right;
uniform vec3 u_light_up;
uniform vec3 u_light_forward;
uniform float u_light_tan_half_fov;
uniform float u_light_aspect;
uniform float u_light_near;
uniform float u_light_far;
uniform sampler2D u_shadow_map;   // R32F linear light depth, row 0 at t = 0
uniform int u_shadow_size;

struct Taps {
    vec4 weights;   // bilinear weights of texels (i0,j0), (i1,j0), (i0,j1), (i1,j1)
    vec4 depths;    // their stored linear light depths
    float z;        // linear light depth of the query point
    bool inside;    // in the light's frustum
};

Taps shadow_taps(vec3 p) {
    vec3 d = p - u_light_eye;
    float x = dot(d, u_light_right);
    float y = dot(d, u_light_up);
    float z = dot(d, u_light_forward);
    float zs = abs(z) > 1e-12 ? z : 1e-12;
    float s = 0.5 * (x / (zs * u_light_tan_half_fov * u_light_aspect) + 1.0);
    float t = 0.5 * (y / (zs * u_light_tan_half_fov) + 1.0);
    Taps r;
    r.z = z;
    r.inside = z > u_light_near && z < u_light_far && s >= 0.0 && s <= 1.0
        && t >= 0.0 && t <= 1.0;
    if (!r.inside) {  // answered with lit = 1; keep the (unused) taps finite
        s = 0.5;
        t = 0.5;
    }
    float size = float(u_shadow_size);
    float u = s * size - 0.5;
    float v = t * size - 0.5;
    float i0 = floor(u);
    float j0 = floor(v);
    float fu = u - i0;
    float fv = v - j0;
    int ia = clamp(int(i0), 0, u_shadow_size - 1);
    int ib = clamp(int(i0) + 1, 0, u_shadow_size - 1);
    int ja = clamp(int(j0), 0, u_shadow_size - 1);
    int jb = clamp(int(j0) + 1, 0, u_shadow_size - 1);
    // texelFetch's y is the texture row, and row 0 is t = 0: the map is used as written
    r.depths = vec4(texelFetch(u_shadow_map, ivec2(ia, ja), 0).r,
                    texelFetch(u_shadow_map, ivec2(ib, ja), 0).r,
                    texelFetch(u_shadow_map, ivec2(ia, jb), 0).r,
                    texelFetch(u_shadow_map, ivec2(ib, jb), 0).r);
    r.weights = vec4((1.0 - fu) * (1.0 - fv), fu * (1.0 - fv), (1.0 - fu) * fv, fu * fv);
    return r;
}

// The hard test z <= z_i + bias, bilinearly filtered (2x2 PCF); 1 outside the frustum.
float hard_lit(Taps taps, float bias) {
    if (!taps.inside) return 1.0;
    vec4 hit = vec4(lessThanEqual(vec4(taps.z), taps.depths + bias));
    return dot(taps.weights, hit);
}

float sigmoid(float x) {
    return 1.0 / (1.0 + exp(-x));
}

// render.soft_weight = "one_sided" (MODEL.md 8.5): 2 sigma(min(m, 0) / softness), fully lit
// in front of the occluder, soft only into its shadow
uniform bool u_one_sided;

// sum_i b_i sigma((z_i + bias - z) / softness); 1 outside the frustum.
float soft_lit(Taps taps, float bias, float softness) {
    if (!taps.inside) return 1.0;
    vec4 m = taps.depths + bias - taps.z;
    if (u_one_sided) m = min(m, vec4(0.0));
    vec4 arg = m / softness;
    vec4 lit = vec4(sigmoid(arg.x), sigmoid(arg.y), sigmoid(arg.z), sigmoid(arg.w));
    return u_one_sided ? 2.0 * dot(taps.weights, lit) : dot(taps.weights, lit);
}
