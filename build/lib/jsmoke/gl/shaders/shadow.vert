#version 330 core
// Shadow pass: occluders seen from the light, storing linear light depth (MODEL.md 1).

in vec3 in_pos;

uniform mat4 u_clip;
uniform vec3 u_eye;
uniform vec3 u_forward;

out float v_depth;

void main() {
    v_depth = dot(in_pos - u_eye, u_forward);
    gl_Position = u_clip * vec4(in_pos, 1.0);
}
