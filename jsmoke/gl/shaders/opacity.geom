#version 330 core
// A point in, a light-facing square billboard out (MODEL.md 8.4): corners p +- r (R x + U y)
// with R, U the light view's right and up, drawn with the light's clip matrix into the
// opacity layers. The quad lies in the plane of constant light depth z_p through p, so
// perspective-correct interpolation of q gives, at each texel centre, the billboard
// coordinate where the texel's centre ray meets that plane (as the JAX path computes it).

layout(points) in;
layout(triangle_strip, max_vertices = 4) out;

in vec3 v_pos[];
in float v_radius[];
in float v_fade[];

uniform mat4 u_clip;
uniform vec3 u_eye;
uniform vec3 u_right;
uniform vec3 u_up;
uniform vec3 u_forward;
uniform float u_near;
uniform float u_far;

out vec2 g_q;
flat out float g_z;        // the particle's linear light depth z_p
flat out float g_radius;
flat out float g_fade;

void main() {
    vec3 p = v_pos[0];
    float z = dot(p - u_eye, u_forward);
    if (!(z > u_near && z < u_far)) return;   // the JAX path's visibility rule
    float r = v_radius[0];
    for (int k = 0; k < 4; ++k) {
        vec2 q = vec2((k & 1) == 0 ? -1.0 : 1.0, k < 2 ? -1.0 : 1.0);
        vec3 w = p + r * (u_right * q.x + u_up * q.y);
        g_q = q;
        g_z = z;
        g_radius = r;
        g_fade = v_fade[0];
        gl_Position = u_clip * vec4(w, 1.0);
        EmitVertex();
    }
    EndPrimitive();
}
