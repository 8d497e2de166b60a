#version 330 core
// Weighted blended OIT's composite (MODEL.md 8.6): the accumulation target holds
// (sum c a w, prod (1 - a)), the weight target (sum a w, 0, 0, prod (1 - a)). Out:
// (accum / max(A, eps), R), blended ONE_MINUS_SRC_ALPHA, SRC_ALPHA onto the mesh colour
// (attachment 0: the frame, avg (1 - R) + C_mesh R) and onto zero (attachment 1: the smoke
// layer alone), the alpha written as R (ONE, ZERO).

uniform sampler2D u_accum;
uniform sampler2D u_weight;

layout(location = 0) out vec4 o_final;
layout(location = 1) out vec4 o_smoke;

void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    vec4 accum = texelFetch(u_accum, px, 0);
    float a = texelFetch(u_weight, px, 0).r;
    vec4 o = vec4(accum.rgb / max(a, 1e-12), accum.a);
    o_final = o;
    o_smoke = o;
}
