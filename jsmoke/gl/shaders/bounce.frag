#version 330 core
// The surfaces' light scattered by the smoke (MODEL.md 8.7), one axis of its separable
// Gaussian blur a pass: taps |x| <= R = ceil(3 sigma), weights exp(-x^2 / 2 sigma^2) over
// their sum, the image reflected at its edges (-1 reads 0, n reads n - 1), as
// jsmoke/_bounce.py. Pass 1 (u_compose false): the mesh colour blurred along u_axis, out as
// is. Pass 2 (u_compose true): that blurred along the other axis, times b rho_s (1 - T), T
// the smoke target's alpha, out to be added onto the frame (blend ONE, ONE).

uniform sampler2D u_src;
uniform sampler2D u_smoke;
uniform int u_axis;          // 0: x, 1: y
uniform int u_radius;        // R
uniform float u_sigma;       // pixels
uniform float u_gain;        // b, the bounce gain
uniform vec3 u_albedo;       // rho_s
uniform bool u_compose;

out vec4 o_color;

int reflected(int i, int n) {
    // GLSL leaves % undefined for a negative operand (llvmpipe's differs from C's): mirror
    // a negative index about the edge first (-1 reads 0, the period 2n's symmetry), then fold
    if (i < 0) i = -i - 1;
    int j = i % (2 * n);
    return j >= n ? 2 * n - 1 - j : j;
}

void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    ivec2 size = textureSize(u_src, 0);
    int n = u_axis == 0 ? size.x : size.y;
    vec3 sum = vec3(0.0);
    float wsum = 0.0;
    for (int x = -u_radius; x <= u_radius; ++x) {
        float s = float(x) / u_sigma;
        float w = exp(-0.5 * s * s);
        ivec2 q = u_axis == 0 ? ivec2(reflected(px.x + x, n), px.y)
                              : ivec2(px.x, reflected(px.y + x, n));
        sum += w * texelFetch(u_src, q, 0).rgb;
        wsum += w;
    }
    vec3 blurred = sum / wsum;
    if (u_compose) {
        float t = texelFetch(u_smoke, px, 0).a;
        o_color = vec4(u_gain * (1.0 - t) * u_albedo * blurred, 0.0);
    } else {
        o_color = vec4(blurred, 0.0);
    }
}
