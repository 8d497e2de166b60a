// Light falloff (MODEL.md 8.2), as jsmoke/_falloff.py: the lit term's irradiance at x is
// I_L F(x), F(x) = |target - p_L|^2 / max(|x - p_L|^2, 1e-12); the floor keeps a point on
// the light finite.

uniform float u_falloff_d2;    // |target - p_L|^2 of this frame's light position

float falloff(vec3 x, vec3 light_pos) {
    vec3 d = x - light_pos;
    return u_falloff_d2 / max(dot(d, d), 1e-12);
}
