#version 330 core
// One light-facing billboard fragment into the opacity layers (MODEL.md 8.4), blended ONE,
// ONE: layer k (k = 1..K, four a colour attachment, attachment g holding k = 4g+1..4g+4)
// gets kappa(q) f w_pk, w_pk = sat((d_k - (z_p - r_p)) / (2 r_p)) the particle's share in
// front of d_k = d_0 + k Delta, d_0 the texel's own (one value everywhere for uniform maps,
// the texel's nearest smoke for deep ones). In the order of jsmoke/_opacity.py (`layers`).

in vec2 g_q;
flat in float g_z;
flat in float g_radius;
flat in float g_fade;

uniform sampler2D u_opacity_start;   // R32F d_0 per texel, row 0 at t = 0 (as this target)
uniform float u_opacity_step;
uniform int u_opacity_layers;

layout(location = 0) out vec4 o_layers0;
layout(location = 1) out vec4 o_layers1;
layout(location = 2) out vec4 o_layers2;
layout(location = 3) out vec4 o_layers3;
layout(location = 4) out vec4 o_layers4;
layout(location = 5) out vec4 o_layers5;
layout(location = 6) out vec4 o_layers6;
layout(location = 7) out vec4 o_layers7;

void main() {
    float q2 = g_q.x * g_q.x + g_q.y * g_q.y;
    float k = max(1.0 - q2, 0.0);
    float a = (k * k) * g_fade;
    float d0 = texelFetch(u_opacity_start, ivec2(gl_FragCoord.xy), 0).r;
    float o[32];
    for (int i = 0; i < 32; ++i) {
        float d = d0 + float(i + 1) * u_opacity_step;
        float w = clamp((d - (g_z - g_radius)) / (2.0 * g_radius), 0.0, 1.0);
        o[i] = i < u_opacity_layers ? a * w : 0.0;
    }
    o_layers0 = vec4(o[0], o[1], o[2], o[3]);
    o_layers1 = vec4(o[4], o[5], o[6], o[7]);
    o_layers2 = vec4(o[8], o[9], o[10], o[11]);
    o_layers3 = vec4(o[12], o[13], o[14], o[15]);
    o_layers4 = vec4(o[16], o[17], o[18], o[19]);
    o_layers5 = vec4(o[20], o[21], o[22], o[23]);
    o_layers6 = vec4(o[24], o[25], o[26], o[27]);
    o_layers7 = vec4(o[28], o[29], o[30], o[31]);
}
