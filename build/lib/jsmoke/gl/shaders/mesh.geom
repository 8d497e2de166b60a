#version 330 core
// One GL_TRIANGLES_ADJACENCY primitive in, its triangle out, with SCAO's curvature x = lambda H
// computed here from the six vertices (flat mode: the thesis's geometry shader, and the GL
// path's independent check of jsmoke/_scao.py) or read from the host (smooth mode, which
// needs vertex averages a GS cannot see). Corner normals come from the host too (the crease
// rule needs the faces around each vertex), through a buffer texture indexed by
// (first face of the part + gl_PrimitiveIDIn) * 3 + corner.

#include "scao.glsl"

layout(triangles_adjacency) in;
layout(triangle_strip, max_vertices = 3) out;

in vec3 v_world[];
flat in int v_index[];

uniform mat4 u_clip;            // projection * view (gluPerspective * gluLookAt)
uniform vec3 u_eye;
uniform vec3 u_forward;
uniform samplerBuffer u_corners;   // RGBA32F per corner: unit normal, host x = lambda H
uniform int u_face_offset;
uniform int u_scao_mode;        // 0: scao = false (x = 0); 1: flat (this GS); 2: smooth (host)
uniform float u_scao_scale;     // lambda

out vec3 g_world;
out vec3 g_normal;
out float g_scao_x;
out float g_depth;

void main() {
    float x_face = 0.0;
    if (u_scao_mode == 1) {
        vec3 p[6];
        int idx[6];
        for (int i = 0; i < 6; ++i) {
            p[i] = v_world[i];
            idx[i] = v_index[i];
        }
        x_face = u_scao_scale * scao_curvature_of(p, idx);
    }
    int base = (u_face_offset + gl_PrimitiveIDIn) * 3;
    for (int k = 0; k < 3; ++k) {
        vec4 corner = texelFetch(u_corners, base + k);
        vec3 w = v_world[2 * k];
        g_world = w;
        g_normal = corner.xyz;
        g_scao_x = u_scao_mode == 2 ? corner.w : x_face;
        // view depth as a varying: interpolated perspective-correctly it is the ray-plane
        // depth of the JAX rasteriser
        g_depth = dot(w - u_eye, u_forward);
        gl_Position = u_clip * vec4(w, 1.0);
        EmitVertex();
    }
    EndPrimitive();
}
