#version 330 core
// A billboard fragment (MODEL.md 4): sprite kernel, soft-particle fade against the opaque
// view depth, life fade, external shadow, the light's falloff and the lit gain (MODEL.md
// 8.2-8.3); blended into two float targets: attachment 0
// starts as the mesh colour (the final frame), attachment 1 at zero (the smoke layer alone).
// Additive (the thesis): (c, alpha) under SRC_ALPHA, ONE. Over (MODEL.md 8.1): opacity
// 1 - exp(-alpha), premultiplied (opacity c, opacity) under ONE, ONE_MINUS_SRC_ALPHA, drawn
// back to front; attachment 1's alpha, cleared to 1 and blended ZERO, ONE_MINUS_SRC_ALPHA,
// is the transmittance. Weighted blended OIT (MODEL.md 8.6): the same opacity a, weight
// w = a g(z), unsorted, into an accumulation target (c a w, a) and a weight target (a w, 0,
// 0, a) under ONE, ONE (colour) and ZERO, ONE_MINUS_SRC_ALPHA (alpha, cleared to 1: the
// revealage prod (1 - a)); `wboit_composite.frag` then resolves them.

#include "shadow_taps.glsl"
#include "falloff.glsl"
#include "opacity_taps.glsl"
#include "wboit_weight.glsl"

in vec2 g_q;
in vec3 g_world;
flat in float g_depth;
flat in float g_fade;
flat in float g_lit;
flat in float g_falloff;
flat in vec3 g_centre;

uniform sampler2D u_scene_depth;   // R32F opaque view depth, `far` where empty
uniform float u_fade_distance;     // delta
uniform float u_density;
uniform float u_smoke_ambient;     // A_s
uniform vec3 u_smoke_albedo;       // rho_s
uniform vec3 u_light_intensity;    // I_L
uniform int u_lit_mode;            // 0: lit = 1; 1: pixel (here, at w); 2: center (from the VS);
                                   // 3: blend (here, at w_beta)
uniform float u_bias;
uniform float u_softness;
uniform int u_falloff_mode;        // 0: off; 1: F at w (here); 2: at the centre (from the VS);
                                   // 3: at w_beta (here)
uniform float u_lit_gain;          // g (MODEL.md 8.3)
uniform bool u_over;               // blend = over
uniform bool u_wboit;              // blend = wboit
uniform int u_opacity_mode;        // MODEL.md 8.4: 0 off; 1 pixel (here, at w); 2 center (VS);
                                   // 3 blend (here, at w_beta)
uniform float u_shadow_blend;      // beta of shadow_mode = blend (MODEL.md 4)

layout(location = 0) out vec4 o_final;
layout(location = 1) out vec4 o_smoke;

void main() {
    float q2 = g_q.x * g_q.x + g_q.y * g_q.y;
    float k = max(1.0 - q2, 0.0);
    float kappa = k * k;
    // the opaque scene's depth at this pixel: same window coordinates, same texel
    float z_s = texelFetch(u_scene_depth, ivec2(gl_FragCoord.xy), 0).r;
    float x = clamp((z_s - g_depth) / u_fade_distance, 0.0, 1.0);
    float lo = 2.0 * x;
    float hi = 2.0 * (1.0 - x);
    float phi = x <= 0.5 ? 0.5 * (lo * lo) : 1.0 - 0.5 * (hi * hi);   // Lorach's C(x, 2)
    float alpha = u_density * kappa * g_fade * phi;
    // The fragment's shadow point: w, or in blend mode w_beta = (1 - beta) w + beta c, written
    // out as the JAX path writes it (mix may be w + beta (c - w), whose beta = 1 is not c).
    // Modes 1 and 3 share the per-fragment lookups; pixel mode never forms w_beta.
    bool at_blend = u_lit_mode == 3 || u_falloff_mode == 3 || u_opacity_mode == 3;
    vec3 sp = at_blend ? g_world * (1.0 - u_shadow_blend) + g_centre * u_shadow_blend : g_world;
    float lit = (u_lit_mode == 1 || u_lit_mode == 3)
        ? soft_lit(shadow_taps(sp), u_bias, u_softness) : g_lit;
    float f = (u_falloff_mode == 1 || u_falloff_mode == 3) ? falloff(sp, u_light_eye) : g_falloff;
    if (u_opacity_mode == 1 || u_opacity_mode == 3)
        lit *= exp(-u_density * opacity_at(sp));   // the smoke's shadow
    vec3 c = u_smoke_albedo * (u_smoke_ambient + u_lit_gain * u_light_intensity * (lit * f));
    if (u_wboit) {
        float a = 1.0 - exp(-alpha);
        float w = a * depth_weight(g_depth);
        o_final = vec4(c * (a * w), a);
        o_smoke = vec4(a * w, 0.0, 0.0, a);
        return;
    }
    vec4 o = u_over ? vec4((1.0 - exp(-alpha)) * c, 1.0 - exp(-alpha)) : vec4(c, alpha);
    o_final = o;
    o_smoke = o;
}
