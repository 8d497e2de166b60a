// The opacity shadow map's lookup (MODEL.md 8.4), shared by the mesh pass and the particle
// pass; include after shadow_taps.glsl, whose light uniforms it uses. The same arithmetic,
// in the same order, as jsmoke/_opacity.py (`opacity_at`): the light projected by dot
// products with its axes, the texel centres and edge clamp of shadow_taps, the 4 texels of
// each texel's two layers around the point's light depth read with texelFetch, interpolated
// in depth from that texel's own d_0, and weighted by hand.

uniform sampler2D u_opacity0;   // RGBA32F: layers 1-4; u_opacity1: 5-8; ...; row 0 at t = 0
uniform sampler2D u_opacity1;
uniform sampler2D u_opacity2;
uniform sampler2D u_opacity3;
uniform sampler2D u_opacity4;
uniform sampler2D u_opacity5;
uniform sampler2D u_opacity6;
uniform sampler2D u_opacity7;
uniform int u_opacity_size;
uniform int u_opacity_layers;     // K
uniform sampler2D u_opacity_start;  // R32F d_0 per texel (row 0 at t = 0)
uniform float u_opacity_step;     // Delta

// GLSL 3.30 indexes sampler arrays by constants only: one branch a colour attachment
vec4 opacity_group(int g, ivec2 t) {
    if (g == 0) return texelFetch(u_opacity0, t, 0);
    if (g == 1) return texelFetch(u_opacity1, t, 0);
    if (g == 2) return texelFetch(u_opacity2, t, 0);
    if (g == 3) return texelFetch(u_opacity3, t, 0);
    if (g == 4) return texelFetch(u_opacity4, t, 0);
    if (g == 5) return texelFetch(u_opacity5, t, 0);
    if (g == 6) return texelFetch(u_opacity6, t, 0);
    return texelFetch(u_opacity7, t, 0);
}

// O_k at texel t, k = 0..K (O_0 = 0)
float opacity_layer(int k, ivec2 t) {
    if (k <= 0) return 0.0;
    return opacity_group((k - 1) / 4, t)[(k - 1) % 4];
}

// texel t's column at light depth z: linear between its layers around z, from its own d_0
float opacity_column(ivec2 t, float z) {
    float kk = float(u_opacity_layers);
    float d0 = texelFetch(u_opacity_start, t, 0).r;
    float uz = clamp((z - d0) / u_opacity_step, 0.0, kk);
    float k0 = min(floor(uz), kk - 1.0);
    float frac = uz - k0;
    int k = int(k0);
    return (1.0 - frac) * opacity_layer(k, t) + frac * opacity_layer(k + 1, t);
}

// O(p): at each of the 4 texels around p linear in light depth between its layers, then
// bilinear over the 4; 0
// outside the light's frustum
float opacity_at(vec3 p) {
    vec3 d = p - u_light_eye;
    float x = dot(d, u_light_right);
    float y = dot(d, u_light_up);
    float z = dot(d, u_light_forward);
    float zs = abs(z) > 1e-12 ? z : 1e-12;
    float s = 0.5 * (x / (zs * u_light_tan_half_fov * u_light_aspect) + 1.0);
    float t = 0.5 * (y / (zs * u_light_tan_half_fov) + 1.0);
    if (!(z > u_light_near && z < u_light_far && s >= 0.0 && s <= 1.0 && t >= 0.0
          && t <= 1.0)) return 0.0;
    float size = float(u_opacity_size);
    float u = s * size - 0.5;
    float v = t * size - 0.5;
    float i0 = floor(u);
    float j0 = floor(v);
    float fu = u - i0;
    float fv = v - j0;
    ivec4 ij = ivec4(clamp(int(i0), 0, u_opacity_size - 1),
                     clamp(int(i0) + 1, 0, u_opacity_size - 1),
                     clamp(int(j0), 0, u_opacity_size - 1),
                     clamp(int(j0) + 1, 0, u_opacity_size - 1));
    vec4 w = vec4((1.0 - fu) * (1.0 - fv), fu * (1.0 - fv), (1.0 - fu) * fv, fu * fv);
    float o = w.x * opacity_column(ij.xz, z);
    o += w.y * opacity_column(ij.yz, z);
    o += w.z * opacity_column(ij.xw, z);
    o += w.w * opacity_column(ij.yw, z);
    return o;
}
