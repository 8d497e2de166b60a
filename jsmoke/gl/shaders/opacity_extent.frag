#version 330 core
// Deep opacity maps' first pass (MODEL.md 8.4; Yuksel & Keyser 2008), blended with MIN: per
// texel the least z_p - r_p (red) and, negated, the largest z_p + r_p (green) of the
// light-facing billboards that cover it (kappa f > 0), as jsmoke/_opacity.py (`extents`).
// The target is cleared to (far, 0): texels no particle covers keep them.

in vec2 g_q;
flat in float g_z;
flat in float g_radius;
flat in float g_fade;

out vec4 o_extent;

void main() {
    float q2 = g_q.x * g_q.x + g_q.y * g_q.y;
    float k = max(1.0 - q2, 0.0);
    if (!((k * k) * g_fade > 0.0)) discard;
    o_extent = vec4(g_z - g_radius, -(g_z + g_radius), 0.0, 0.0);
}
