#version 330 core
// Linear light depth, interpolated perspective-correctly (a varying), into an R32F target;
// the depth buffer keeps the nearest, compared on that same linear depth (see mesh.frag).

in float v_depth;

uniform float u_near;
uniform float u_far;

layout(location = 0) out float o_depth;

void main() {
    o_depth = v_depth;
    gl_FragDepth = (v_depth - u_near) / (u_far - u_near);
}
