#version 330 core
// Opacity pass (MODEL.md 8.4), per particle: age from the integer counter, billboard
// radius and life fade (MODEL.md 2), formed as splat.vert forms them.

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

out vec3 v_pos;
out float v_radius;
out float v_fade;

void main() {
    float a = float((in_phase + u_step) % u_life_steps) * u_dt;
    v_pos = in_pos;
    v_radius = u_radius0 + u_growth * a;
    v_fade = clamp(a / u_fade_in, 0.0, 1.0) * clamp((u_lifetime - a) / u_fade_out, 0.0, 1.0);
}
