// The light's geometric factor F (MODEL.md 8.2), as jsmoke/_falloff.py: the lit term's
// irradiance at x is I_L F(x), F(x) = F_dist(x) cone(x).
// F_dist = |target - p_L|^2 / max(|x - p_L|^2, 1e-12) with inverse-square falloff (the floor
// keeps a point on the light finite), 1 without. cone: Mitsuba's spot profile in the angle
// theta from the axis, 1 inside the beam, 0 past the cutoff, linear in theta between; 1
// without a cone. The callers call falloff() only when F is formed at all.

uniform float u_falloff_d2;      // |target - p_L|^2 of this frame's light position
uniform int u_falloff_dist;      // 1: F_dist is the inverse square; 0: F_dist = 1
uniform int u_spot;              // 1: the spot cone is on
uniform vec3 u_spot_axis;        // unit (target - p_L) of this frame's light position
uniform float u_spot_cos_cutoff; // cos theta_c
uniform float u_spot_cos_beam;   // cos theta_b
uniform float u_spot_cutoff;     // theta_c, radians
uniform float u_spot_inv_width;  // 1 / (theta_c - theta_b), 0 for an empty ramp

// theta = acos(c) for c in (-1, 1), to ~1e-6 rad. GLSL leaves acos's precision to the
// implementation, and Mesa's llvmpipe is off by up to ~8e-5 rad, which the ramp's slope
// 1 / (theta_c - theta_b) turns into more than the smoke's parity bar; one Newton step on
// cos(theta) = c, with cos and sin good to ~1e-7, removes it.
float acos_refined(float c) {
    float t = acos(c);
    return t + (cos(t) - c) / sin(t);
}

float spot_cone(vec3 d) {
    float c = dot(d, u_spot_axis) / sqrt(max(dot(d, d), 1e-12));
    if (c <= u_spot_cos_cutoff) return 0.0;
    if (c >= u_spot_cos_beam) return 1.0;
    // the ramp is linear in the angle, as Mitsuba's spot: acos, not cos
    return (u_spot_cutoff - acos_refined(c)) * u_spot_inv_width;
}

float falloff(vec3 x, vec3 light_pos) {
    vec3 d = x - light_pos;
    float f = u_falloff_dist != 0 ? u_falloff_d2 / max(dot(d, d), 1e-12) : 1.0;
    return u_spot != 0 ? f * spot_cone(d) : f;
}
