#version 330 core
// A point in, a camera-facing square billboard out: corners p +- r (R x + U y), x, y in
// [-1, 1], with R, U the camera's right and up (MODEL.md 4). The quad lies in the plane of
// constant view depth z through p, so the fragment's view depth is z everywhere on it.

layout(points) in;
layout(triangle_strip, max_vertices = 4) out;

in vec3 v_pos[];
in float v_radius[];
in float v_fade[];
in float v_lit[];
in float v_falloff[];

uniform mat4 u_clip;
uniform vec3 u_eye;
uniform vec3 u_right;
uniform vec3 u_up;
uniform vec3 u_forward;
uniform float u_near;
uniform float u_far;

out vec2 g_q;                   // billboard coordinate, interpolated perspective-correctly
out vec3 g_world;               // the fragment's world point w on the billboard
flat out float g_depth;         // z_f
flat out float g_fade;
flat out float g_lit;
flat out float g_falloff;       // F at the centre (center mode), else 1
flat out vec3 g_centre;         // the particle's centre c (blend mode's w_beta mixes it in)

void main() {
    vec3 p = v_pos[0];
    float z = dot(p - u_eye, u_forward);
    // The JAX path's visibility rule, exactly: GL's clipping would drop these quads too, up
    // to the rounding of each corner's clip z.
    if (!(z > u_near && z < u_far)) return;
    float r = v_radius[0];
    for (int k = 0; k < 4; ++k) {
        vec2 q = vec2((k & 1) == 0 ? -1.0 : 1.0, k < 2 ? -1.0 : 1.0);
        vec3 w = p + r * (u_right * q.x + u_up * q.y);
        g_q = q;
        g_world = w;
        g_depth = z;
        g_fade = v_fade[0];
        g_lit = v_lit[0];
        g_falloff = v_falloff[0];
        g_centre = p;
        gl_Position = u_clip * vec4(w, 1.0);
        EmitVertex();
    }
    EndPrimitive();
}
