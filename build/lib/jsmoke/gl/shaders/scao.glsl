// SCAO face curvature (MODEL.md 3.1) from the six vertices of a GL_TRIANGLES_ADJACENCY
// primitive, written as jsmoke/_scao.py `face_curvature` is, in float32:
//
//     beta_k = atan2(dot(cross(n_f, n_k), t_k), dot(n_f, n_k)),  H_f = sum l_k beta_k / (4 A_f)
//
// with the same boundary and degeneracy rules: beta_k = 0 where the edge is open (the
// adjacency vertex is the face's own third vertex; the caller decides this from vertex
// indices, exactly as the host does) or the neighbour's area is <= u_area_tol, and H_f = 0
// for a face of area <= u_area_tol (1e-12 times the squared bbox diagonal, from the host).

uniform float u_area_tol;

// l_k * beta_k for edge a -> b with opposite vertex o.
float scao_edge_term(vec3 n_f, vec3 a, vec3 b, vec3 o, bool open_edge) {
    vec3 e = b - a;
    float l = length(e);
    vec3 t = e / (l > 0.0 ? l : 1.0);
    vec3 n_k = cross(a - b, o - b);
    float twice_area_k = length(n_k);
    if (open_edge || !(0.5 * twice_area_k > u_area_tol)) return 0.0;
    n_k = n_k / twice_area_k;
    return l * atan(dot(cross(n_f, n_k), t), dot(n_f, n_k));
}

// corners v0, v1, v2 (winding order), opposite vertices o01, o12, o20; open.xyz: the edges
// (v0,v1), (v1,v2), (v2,v0) have no neighbour.
float scao_face_curvature(vec3 v0, vec3 o01, vec3 v1, vec3 o12, vec3 v2, vec3 o20,
                          bvec3 open_edge) {
    vec3 n_f = cross(v1 - v0, v2 - v0);
    float area = 0.5 * length(n_f);
    if (!(area > u_area_tol)) return 0.0;
    n_f = n_f / (2.0 * area);
    float h = scao_edge_term(n_f, v0, v1, o01, open_edge.x)
        + scao_edge_term(n_f, v1, v2, o12, open_edge.y)
        + scao_edge_term(n_f, v2, v0, o20, open_edge.z);
    return h / (4.0 * area);
}

// The GS's view of it: gl_in order [v0, o01, v1, o12, v2, o20]; `index` the vertices'
// indices (gl_VertexID of an indexed draw), so that "o is the third vertex" is an exact
// integer test, as on the host, not a float comparison of positions.
float scao_curvature_of(vec3 p[6], int index[6]) {
    bvec3 open_edge = bvec3(index[1] == index[4], index[3] == index[0], index[5] == index[2]);
    return scao_face_curvature(p[0], p[1], p[2], p[3], p[4], p[5], open_edge);
}
