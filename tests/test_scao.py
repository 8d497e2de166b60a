"""SCAO: triangle adjacency, per-face curvature, the AO factor (docs/MODEL.md 3.1)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jsmoke._scao import (
    ambient_occlusion,
    face_curvature,
    mesh_scao,
    scao_scale,
    triangle_adjacency,
    vertex_curvature,
)

# Mean of H_f over an icosphere (subdivisions=3) is within 0.6% of 1/R; 3% leaves room.
SPHERE_MEAN_RTOL = 0.03
# Per face the estimate spreads from 0.896/R to 1.086/R at subdivisions 3 (and does not
# shrink with refinement: 0.890..1.082 at 4), from the icosphere's uneven faces near its
# 12 valence-5 vertices, so 10% is just too tight.
SPHERE_FACE_RTOL = 0.12


def curvature(vertices, faces):
    return face_curvature(vertices, triangle_adjacency(faces))


def grid_plane(n=4, size=1.0):
    """n x n quads in z = 0, two CCW triangles each (normal +z)."""
    g = np.linspace(0.0, size, n + 1)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    vertices = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    v00 = (i * (n + 1) + j).ravel()
    v10, v01, v11 = v00 + n + 1, v00 + 1, v00 + n + 2
    faces = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return vertices, faces


@pytest.fixture(autouse=True)
def strict_numpy():
    # Degenerate input must be handled by guards, not by silenced warnings.
    with np.errstate(all="raise"):
        yield


# --- adjacency -------------------------------------------------------------------------


def test_adjacency_tetrahedron():
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    # Across every edge of a tetrahedron's face lies the one vertex the face lacks.
    expected = np.array([
        [0, 3, 2, 3, 1, 3],
        [0, 2, 1, 2, 3, 2],
        [0, 1, 3, 1, 2, 1],
        [1, 0, 2, 0, 3, 0],
    ])
    adj = triangle_adjacency(faces)
    assert adj.dtype == np.int32
    np.testing.assert_array_equal(adj, expected)


def test_adjacency_open_quad():
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    # Boundary edges carry the face's own third vertex; the diagonal sees the other face.
    expected = np.array([
        [0, 2, 1, 0, 2, 3],
        [0, 1, 2, 0, 3, 2],
    ])
    np.testing.assert_array_equal(triangle_adjacency(faces), expected)


def test_adjacency_matches_trimesh_on_sphere():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    adj = triangle_adjacency(mesh.faces)
    ours = {}
    for f, row in enumerate(adj):
        for k in range(3):
            a, b = row[2 * k], row[(2 * k + 2) % 6]
            ours[f, frozenset((a, b))] = row[2 * k + 1]
    pairs, edges, unshared = (mesh.face_adjacency, mesh.face_adjacency_edges,
                              mesh.face_adjacency_unshared)
    assert len(pairs) == 3 * len(mesh.faces) // 2
    for (f, g), e, (uf, ug) in zip(pairs, edges, unshared):
        assert ours[f, frozenset(e)] == ug
        assert ours[g, frozenset(e)] == uf


def test_adjacency_empty():
    assert triangle_adjacency(np.zeros((0, 3), int)).shape == (0, 6)


def test_adjacency_rejects_bad_shape():
    with pytest.raises(ValueError):
        triangle_adjacency(np.zeros((4, 4), int))


# --- curvature: analytic shapes --------------------------------------------------------


@pytest.mark.parametrize("radius", [0.5, 2.0])
def test_sphere_curvature(radius):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    h = curvature(mesh.vertices, mesh.faces)
    assert np.all(np.isfinite(h))
    np.testing.assert_allclose(h.mean(), 1.0 / radius, rtol=SPHERE_MEAN_RTOL)
    np.testing.assert_allclose(h, 1.0 / radius, rtol=SPHERE_FACE_RTOL)


@pytest.mark.parametrize("radius", [0.5, 2.0])
def test_inverted_sphere_is_concave(radius):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    h = curvature(mesh.vertices, mesh.faces[:, ::-1])
    np.testing.assert_allclose(h.mean(), -1.0 / radius, rtol=SPHERE_MEAN_RTOL)
    np.testing.assert_allclose(h, -1.0 / radius, rtol=SPHERE_FACE_RTOL)


def test_cube_edges_are_ridges():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    assert len(box.vertices) == 8  # merged: cube edges have neighbours
    h = curvature(box.vertices, box.faces)
    # Each triangle: two unit legs on cube edges (bend +pi/2), the diagonal flat, area 1/2.
    np.testing.assert_allclose(h, np.pi / 2, rtol=1e-12)


def test_flat_plane_is_zero_including_boundary():
    vertices, faces = grid_plane(n=4)
    adj = triangle_adjacency(faces)
    h = face_curvature(vertices, adj)
    # Without the boundary correction, o = own third vertex gives beta = pi on open edges.
    third = np.roll(faces, -2, axis=1)
    on_boundary = adj[:, 1::2] == third
    assert on_boundary.sum() == 16  # 4 sides x 4 quads, one triangle edge each
    np.testing.assert_array_equal(h, 0.0)


def test_tilted_plane_is_zero():
    vertices, faces = grid_plane(n=4)
    rot = trimesh.transformations.rotation_matrix(0.7, [1.0, 2.0, 3.0])[:3, :3]
    h = curvature(vertices @ rot.T + 5.0, faces)
    np.testing.assert_allclose(h, 0.0, atol=1e-12)


def test_single_triangle_is_zero():
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    adj = triangle_adjacency(np.array([[0, 1, 2]]))
    np.testing.assert_array_equal(adj, [[0, 2, 1, 0, 2, 1]])
    np.testing.assert_array_equal(face_curvature(vertices, adj), [0.0])


def test_unmerged_sphere_is_all_boundary():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    vertices = mesh.vertices[mesh.faces].reshape(-1, 3)
    faces = np.arange(len(vertices)).reshape(-1, 3)
    np.testing.assert_array_equal(curvature(vertices, faces), 0.0)


# --- degenerate and non-manifold input -------------------------------------------------


@pytest.mark.parametrize("extra", [[0, 0, 1], [0, 1, 1], [5, 5, 5]])
def test_zero_area_face_repeated_vertex(extra):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    faces = np.concatenate([mesh.faces, [extra]])
    h = curvature(mesh.vertices, faces)
    assert np.all(np.isfinite(h))
    assert h[-1] == 0.0
    # The extra face makes edge (0, 1) non-manifold; the sphere's own faces prefer each
    # other (opposite direction, lower index), so nothing else changes.
    np.testing.assert_array_equal(h[:-1], curvature(mesh.vertices, mesh.faces))
    x = mesh_scao(mesh.vertices, faces, "smooth")
    assert np.all(np.isfinite(x))


def test_zero_area_face_collinear():
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    # Face 0 is a sliver with three distinct collinear vertices; face 1 borders it.
    faces = np.array([[0, 1, 2], [2, 1, 3]])
    h = curvature(vertices, faces)
    np.testing.assert_array_equal(h, [0.0, 0.0])
    for mode in ("flat", "smooth"):
        assert np.all(np.isfinite(mesh_scao(vertices, faces, mode)))


# A flat face A, its flat continuation B, and a vertical fin C, all on edge (0, 1).
FIN_VERTICES = np.array([
    [0.0, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [0.5, 1.0, 0.0],   # A's apex (A normal +z)
    [0.5, -1.0, 0.0],  # B's apex (B normal +z)
    [0.5, 0.0, 1.0],   # C's apex (C normal +y, facing A: a valley against A)
])
FACE_A, FACE_B, FACE_C = [0, 1, 2], [1, 0, 3], [1, 0, 4]


def test_non_manifold_prefers_opposite_direction_then_lowest_index():
    faces = np.array([FACE_A, FACE_B, FACE_C])
    adj = triangle_adjacency(faces)
    # A (0 -> 1) sees B and C (both 1 -> 0) and takes the lower index, B: o01 = 3.
    # B and C (1 -> 0) skip each other (same direction) for A: o = 2.
    np.testing.assert_array_equal(adj[:, 1], [3, 2, 2])
    h = face_curvature(FIN_VERTICES, adj)
    # A-B flat; C meets A at a right-angle valley: l = 1, beta = -pi/2, area 1/2.
    np.testing.assert_allclose(h, [0.0, 0.0, -np.pi / 4], atol=1e-15)
    np.testing.assert_array_equal(triangle_adjacency(faces), adj)
    np.testing.assert_array_equal(face_curvature(FIN_VERTICES, adj), h)


def test_non_manifold_choice_follows_face_order():
    faces = np.array([FACE_A, FACE_C, FACE_B])
    adj = triangle_adjacency(faces)
    # Now C has the lower index, so A takes C (o01 = 4) and bends -pi/2 against it;
    # C and B still take A.
    np.testing.assert_array_equal(adj[:, 1], [4, 2, 2])
    np.testing.assert_allclose(face_curvature(FIN_VERTICES, adj), [-np.pi / 4, -np.pi / 4, 0],
                               atol=1e-15)


def test_non_manifold_same_direction_fallback():
    # All three traverse 0 -> 1: no opposite face, so each takes the lowest other index.
    faces = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]])
    adj = triangle_adjacency(faces)
    np.testing.assert_array_equal(adj[:, 1], [3, 2, 2])
    h = face_curvature(FIN_VERTICES, adj)
    assert np.all(np.isfinite(h))
    np.testing.assert_array_equal(face_curvature(FIN_VERTICES, triangle_adjacency(faces)), h)


# --- scale, vertex average, modes ------------------------------------------------------


def test_scao_scale():
    box = trimesh.creation.box(extents=(1.0, 2.0, 2.0))
    assert scao_scale(box.vertices) == pytest.approx(0.02 * 3.0, rel=1e-12)


def test_vertex_curvature_area_weighted():
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -2.0, 0.0],
                         [9.0, 9.0, 9.0]])
    faces = np.array([[0, 1, 2], [0, 3, 1]])  # areas 1/2 and 1; vertex 4 is unused
    xv = vertex_curvature(np.array([3.0, 6.0]), faces, vertices)
    np.testing.assert_allclose(xv, [5.0, 5.0, 3.0, 6.0, 0.0])


@pytest.mark.parametrize("radius", [0.5, 2.0])
def test_mesh_scao_sphere_flat_and_smooth(radius):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    lam = scao_scale(mesh.vertices)
    expected = lam / radius  # 0.04 sqrt(3): lambda scales with the mesh, so x does not
    assert expected == pytest.approx(0.04 * np.sqrt(3), rel=1e-3)
    flat = mesh_scao(mesh.vertices, mesh.faces, "flat")
    smooth = mesh_scao(mesh.vertices, mesh.faces, "smooth")
    assert flat.shape == smooth.shape == (len(mesh.faces), 3)
    np.testing.assert_array_equal(flat, flat[:, :1].repeat(3, axis=1))
    np.testing.assert_allclose(flat.mean(), expected, rtol=SPHERE_MEAN_RTOL)
    np.testing.assert_allclose(smooth.mean(), expected, rtol=SPHERE_MEAN_RTOL)
    # Averaging to vertices removes most of the per-face spread.
    np.testing.assert_allclose(smooth, expected, rtol=0.03)


def test_mesh_scao_rejects_unknown_mode():
    box = trimesh.creation.box()
    with pytest.raises(ValueError, match="mode"):
        mesh_scao(box.vertices, box.faces, "phong")


# --- ambient occlusion factor ----------------------------------------------------------


def test_ambient_occlusion_values():
    x = jnp.array([-1.0, 0.0, 1.0])
    ao = ambient_occlusion(x, 2.0, 0.5)
    np.testing.assert_allclose(ao, [1.0 / 3.0, 1.0, 1.5], rtol=1e-6)
    grid = ambient_occlusion(jnp.zeros((2, 3, 4)) - 0.5, 1.0, 0.0)
    assert grid.shape == (2, 3, 4)
    np.testing.assert_allclose(grid, 1.0 / 1.5, rtol=1e-6)


def test_ambient_occlusion_gradients():
    # d/dk_c of 1/(1 + k_c) at k_c = 2 is -1/9; d/dk_r of 1 + k_r is 1.
    dk_c = jax.grad(lambda k: ambient_occlusion(jnp.array(-1.0), k, 0.5))(2.0)
    dk_r = jax.grad(lambda k: ambient_occlusion(jnp.array(1.0), 2.0, k))(0.5)
    np.testing.assert_allclose([dk_c, dk_r], [-1.0 / 9.0, 1.0], rtol=1e-6)
    # Where the other branch is active, the gain has no effect.
    dk_c_ridge = jax.grad(lambda k: ambient_occlusion(jnp.array(1.0), k, 0.5))(2.0)
    assert dk_c_ridge == 0.0


def test_non_manifold_skips_own_face():
    # Face 0 = (0, 1, 0) holds edge {0, 1} both ways; its own half-edges are not neighbours,
    # even where face 0 sorts first among them.
    adj = triangle_adjacency(np.array([[0, 1, 0], [1, 0, 2]]))
    np.testing.assert_array_equal(adj, [[0, 2, 1, 2, 0, 1], [1, 0, 0, 1, 2, 0]])
