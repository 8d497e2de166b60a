#version 330 core
// SCAO debug: one point per adjacency primitive carrying H_f, captured by transform
// feedback, so that the shader's curvature can be compared with jsmoke/_scao.py face by
// face. It calls the very function mesh.geom uses.

#include "scao.glsl"

layout(triangles_adjacency) in;
layout(points, max_vertices = 1) out;

in vec3 v_world[];
flat in int v_index[];

out float t_curvature;

void main() {
    vec3 p[6];
    int idx[6];
    for (int i = 0; i < 6; ++i) {
        p[i] = v_world[i];
        idx[i] = v_index[i];
    }
    t_curvature = scao_curvature_of(p, idx);
    EmitVertex();
    EndPrimitive();
}
