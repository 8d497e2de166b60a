#version 330 core
// A billboard fragment (MODEL.md 4): sprite kernel, soft-particle fade against the opaque
// view depth, life fade, external shadow, the light's falloff and the lit gain (MODEL.md
// 8.2-8.3); blended into two float targets: attachment 0
// starts as the mesh colour (the final frame), attachment 1 at zero (the smoke layer alone).
// Additive (the thesis): (c, alpha) under SRC_ALPHA, ONE. Over (MODEL.md 8.1): opacity
// 1 - exp(-alpha), premultiplied (opacity c, opacity) under ONE, ONE_MINUS_SRC_ALPHA, drawn
// back to front; attachment 1's alpha, cleared to 1 and blended ZERO, ONE_MINUS_SRC_ALPHA,
// is the transmittance.

#include "shadow_taps.glsl"
#include "falloff.glsl"
#include "opacity_taps.glsl"

in vec2 g_q;
in vec3 g_world;
flat in float g_depth;
flat in float g_fade;
flat in float g_lit;
flat in float g_falloff;

uniform sampler2D u_scene_depth;   // R32F opaque view depth, `far` where empty
uniform float u_fade_distance;     // delta
uniform float u_density;
uniform float u_smoke_ambient;     // A_s
uniform vec3 u_smoke_albedo;       // rho_s
uniform vec3 u_light_intensity;    // I_L
uniform int u_lit_mode;            // 0: lit = 1; 1: pixel (here, at w); 2: center (from the VS)
uniform float u_bias;
uniform float u_softness;
uniform int u_falloff_mode;        // 0: off; 1: F at w (here); 2: at the centre (from the VS)
uniform float u_lit_gain;          // g (MODEL.md 8.3)
uniform bool u_over;               // blend = over
uniform int u_opacity_mode;        // MODEL.md 8.4: 0 off; 1 pixel (here, at w); 2 center (VS)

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
    float lit = u_lit_mode == 1 ? soft_lit(shadow_taps(g_world), u_bias, u_softness) : g_lit;
    float f = u_falloff_mode == 1 ? falloff(g_world, u_light_eye) : g_falloff;
    if (u_opacity_mode == 1) lit *= exp(-u_density * opacity_at(g_world));   // the smoke's shadow
    vec3 c = u_smoke_albedo * (u_smoke_ambient + u_lit_gain * u_light_intensity * (lit * f));
    vec4 o = u_over ? vec4((1.0 - exp(-alpha)) * c, 1.0 - exp(-alpha)) : vec4(c, alpha);
    o_final = o;
    o_smoke = o;
}
