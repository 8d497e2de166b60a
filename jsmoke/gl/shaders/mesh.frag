#version 330 core
// Mesh shading (MODEL.md 3): Blinn-Phong with the 2x2 PCF shadow, the rim term and SCAO's
// ambient k_a * ao(x), in the order of jsmoke/_shading.py (base, then + albedo * k_a * ao).
// MRT: linear RGB to attachment 0, view depth to attachment 1.

#include "shadow_taps.glsl"
#include "falloff.glsl"
#include "opacity_taps.glsl"

in vec3 g_world;
in vec3 g_normal;
in float g_scao_x;
in float g_depth;

uniform vec3 u_eye;
uniform float u_near;
uniform float u_far;
uniform vec3 u_light_pos;
uniform vec3 u_light_intensity;
uniform vec3 u_albedo;
uniform float u_specular;
uniform float u_shininess;
uniform vec3 u_rim;
uniform int u_has_shadow;
uniform int u_falloff;          // [light] falloff = inverse_square: I_L F(x) at the mesh point
uniform float u_bias;
uniform float u_scao_ambient;   // k_a
uniform float u_scao_gain;      // k_c
uniform float u_scao_ridge;     // k_r
uniform int u_has_opacity;      // [smoke] shadows = "opacity" (MODEL.md 8.4)
uniform float u_density;

layout(location = 0) out vec4 o_color;
layout(location = 1) out float o_depth;

// _shading.safe_normalize: v / sqrt(|v|^2), 0 where |v| < 1e-12
vec3 safe_normalize(vec3 v) {
    float n2 = dot(v, v);
    return n2 > 1e-24 ? v / sqrt(n2) : vec3(0.0);
}

void main() {
    vec3 n = safe_normalize(g_normal);
    vec3 L = safe_normalize(u_light_pos - g_world);
    vec3 V = safe_normalize(u_eye - g_world);
    vec3 H = safe_normalize(L + V);
    float s = u_has_shadow != 0 ? hard_lit(shadow_taps(g_world), u_bias) : 1.0;
    float ndl = max(dot(n, L), 0.0);
    float ndh = max(dot(n, H), 0.0);
    float spec = u_specular * pow(ndh, u_shininess);
    float rv = clamp(0.7 - dot(n, V), 0.0, 1.0);
    float rv2 = rv * rv;   // x^4 as jnp's integer_pow forms it: (x^2)^2
    float lit = u_falloff != 0 ? s * falloff(g_world, u_light_pos) : s;
    // the smoke's shadow on the direct term, exp(-density O) (MODEL.md 8.4)
    float sm = u_has_opacity != 0 ? exp(-u_density * opacity_at(g_world)) : 1.0;
    vec3 direct = (u_albedo * ndl + spec) * (u_light_intensity * lit) * sm + u_rim * (rv2 * rv2);
    float x = g_scao_x;
    float ao = (1.0 + u_scao_ridge * max(x, 0.0)) / (1.0 + u_scao_gain * max(-x, 0.0));
    o_color = vec4(direct + u_albedo * (u_scao_ambient * ao), 1.0);
    o_depth = g_depth;
    // Nearest wins by linear view depth, as in the JAX rasteriser (which compares the
    // ray-plane depth), rather than by GL's hyperbolic window depth; on equal depth the
    // first drawn (lowest face index) stays, under depth_func '<', as there.
    gl_FragDepth = (g_depth - u_near) / (u_far - u_near);
}
