#version 330 core
// One step of the particle update (MODEL.md 2), run by transform feedback as the thesis
// does: the same operations, in the same order, as jsmoke/_particles.py `step`. Resets
// come from the integer counter, so both back ends reset the same particle on the same
// step. in_xi is row n-1 of the host's noise (_particles.draw_noise) for step n.

in vec3 in_pos;
in vec3 in_vel;
in vec3 in_xi;
in vec3 in_slot;
in int in_phase;

uniform int u_step;             // n: the step this update produces (1 for the first)
uniform int u_life_steps;       // L = round(T / dt)
uniform float u_dt;
uniform float u_rise_speed;
uniform float u_buoyancy;
uniform float u_drag;
uniform float u_jitter_sqrt_dt; // j * sqrt(dt), formed once in float32 as jnp forms it
uniform float u_spawn_jitter;

out vec3 out_pos;
out vec3 out_vel;

void main() {
    const vec3 up = vec3(0.0, 1.0, 0.0);
    vec3 v = in_vel + (u_buoyancy * up - u_drag * (in_vel - u_rise_speed * up)) * u_dt
        + u_jitter_sqrt_dt * in_xi;
    vec3 p = in_pos + v * u_dt;
    bool reset = (in_phase + u_step) % u_life_steps == 0;
    vec3 spawn = in_slot + u_spawn_jitter * in_xi * vec3(1.0, 0.0, 1.0);
    out_pos = reset ? spawn : p;
    out_vel = reset ? u_rise_speed * up : v;
}
