#version 330 core
// Particle pass, per particle: age from the integer counter, billboard radius and life
// fade (MODEL.md 2), and in center mode the external shadow and the light's falloff at the
// particle's centre, computed once for all its fragments.

#include "shadow_taps.glsl"
#include "falloff.glsl"
#include "opacity_taps.glsl"

in vec3 in_pos;
in int in_phase;

uniform int u_step;
uniform int u_life_steps;
uniform float u_dt;
uniform float u_radius0;
uniform float u_growth;
uniform float u_fade_in;
uniform float u_fade_out;
uniform float u_lifetime;
uniform int u_lit_mode;         // 0: nothing casts a shadow (lit = 1); 1: pixel; 2: center;
                                // 3: blend (in the FS)
uniform float u_bias;
uniform float u_softness;
uniform int u_falloff_mode;     // 0: off (F = 1); 1: F at the fragment's w; 2: at the centre;
                                // 3: at w_beta (in the FS)
uniform int u_opacity_mode;     // MODEL.md 8.4: 0 off; 1 pixel (in the FS); 2 center (here);
                                // 3 blend (in the FS)
uniform float u_density;

out vec3 v_pos;
out float v_radius;
out float v_fade;
out float v_lit;
out float v_falloff;

void main() {
    float a = float((in_phase + u_step) % u_life_steps) * u_dt;
    v_pos = in_pos;
    v_radius = u_radius0 + u_growth * a;
    v_fade = clamp(a / u_fade_in, 0.0, 1.0) * clamp((u_lifetime - a) / u_fade_out, 0.0, 1.0);
    v_lit = u_lit_mode == 2 ? soft_lit(shadow_taps(in_pos), u_bias, u_softness) : 1.0;
    v_falloff = u_falloff_mode == 2 ? falloff(in_pos, u_light_eye) : 1.0;
    if (u_opacity_mode == 2) v_lit *= exp(-u_density * opacity_at(in_pos));
}
