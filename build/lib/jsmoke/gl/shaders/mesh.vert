#version 330 core
// Mesh pass, SCAO debug and shadow-free stages share this: world positions pass through to
// the geometry shader, with the vertex's index (gl_VertexID of an indexed draw is the
// index value) for the exact boundary test of SCAO.

in vec3 in_pos;

out vec3 v_world;
flat out int v_index;

void main() {
    v_world = in_pos;
    v_index = gl_VertexID;
}
