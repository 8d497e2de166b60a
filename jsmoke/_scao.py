"""Surface-Curvature Ambient Occlusion (SCAO, thesis 3.4; docs/MODEL.md section 3.1).

The thesis darkens the ambient term where a surface is concave, from each face's curvature
as a geometry shader with triangle adjacency sees it, but gives no formula. This one is ours:

    beta_k = atan2(dot(cross(n_f, n_k), t_k), dot(n_f, n_k))   signed bend across edge k
    H_f    = sum_k l_k * beta_k / (4 * A_f)                      mean curvature, 1/length
    x_f    = lambda * H_f                                        lambda = 2% of bbox diagonal
    ao     = (1 + k_r * max(x, 0)) / (1 + k_c * max(-x, 0))      ambient term = k_a * ao

With outward normals and counter-clockwise winding a convex ridge has beta > 0, a valley
beta < 0; on a sphere of radius R, H_f ~ 1/R.

Boundary correction (differs from MODEL.md as written): the adjacency buffer stores, at an
edge with no neighbour, the face's own third vertex c as `o` (GL_TRIANGLES_ADJACENCY
custom). MODEL.md calls that "bend 0", but n_k = normalize(cross(a - b, c - b)) is then
exactly -n_f and the formula gives beta = pi: every open edge would look like a sharp
ridge. So beta_k = 0 wherever `o` is the face's own third vertex, and wherever the
neighbour has zero area (its normal is undefined). Degenerate faces get H_f = 0.

Everything but `ambient_occlusion` runs once per mesh on the host in float64 numpy;
`ambient_occlusion` is the differentiable part, in jax.numpy.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._setup import area_tolerance, bbox_diagonal

_SCALE_FRACTION = 0.02


def triangle_adjacency(faces: Int[np.ndarray, "F 3"]) -> Int[np.ndarray, "F 6"]:
    """GL_TRIANGLES_ADJACENCY index buffer, int32 [F, 6]: `[v0, o01, v1, o12, v2, o20]`.

    `o_ab` is the vertex, not on edge (a, b), of the face across that edge. At a boundary
    edge (no other face) `o_ab` is the face's own third vertex.

    Non-manifold edges (more than two faces): among the *other* faces holding edge (a, b),
    take those that traverse it as b -> a (consistently oriented with this face) if any,
    else those that traverse it as a -> b; of these, the one of lowest face index. The
    choice depends only on the face order, never on sort stability.
    """
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be [F, 3], got shape {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be integer indices, got {faces.dtype}")
    n_faces = len(faces)
    if n_faces == 0:
        return np.zeros((0, 6), np.int32)
    if faces.min() < 0 or faces.max() >= 2**31:
        raise ValueError("vertex indices must lie in [0, 2**31)")
    faces = faces.astype(np.int64)

    # Half-edge h = 3 f + k runs from corner k to corner k + 1 of face f.
    start = faces.ravel()
    end = np.roll(faces, -1, axis=1).ravel()
    third = np.roll(faces, -2, axis=1).ravel()
    face = np.repeat(np.arange(n_faces), 3)

    # One int64 key per directed edge; its low bit is the direction, so key ^ 1 is the
    # same edge traversed the other way.
    n_vertices = int(faces.max()) + 1
    lo, hi = np.minimum(start, end), np.maximum(start, end)
    key = (lo * n_vertices + hi) * 2 + (start > end)

    order = np.lexsort((face, key))
    sorted_key, sorted_face = key[order], face[order]
    n = len(order)
    # Within a key, half-edges sorted by face: the lowest-index face other than f is the
    # key's first entry, or, if that is f itself, the first entry of the next (key, face) run.
    new_run = np.ones(n, bool)
    new_run[1:] = (sorted_key[1:] != sorted_key[:-1]) | (sorted_face[1:] != sorted_face[:-1])
    run_start = np.flatnonzero(new_run)
    next_run_start = np.append(run_start[1:], n)[np.cumsum(new_run) - 1]

    def lowest_other_face(target: np.ndarray) -> np.ndarray:
        first = np.searchsorted(sorted_key, target)
        first_c = np.minimum(first, n - 1)
        found = (first < n) & (sorted_key[first_c] == target)
        is_self = sorted_face[first_c] == face
        second = next_run_start[first_c]
        second_c = np.minimum(second, n - 1)
        found_second = (second < n) & (sorted_key[second_c] == target)
        return np.where(
            found & ~is_self,
            order[first_c],
            np.where(found & is_self & found_second, order[second_c], -1),
        )

    opposite_way = lowest_other_face(key ^ 1)
    same_way = lowest_other_face(key)
    neighbour = np.where(opposite_way >= 0, opposite_way, same_way)
    o = np.where(neighbour >= 0, third[neighbour], third).reshape(n_faces, 3)
    return np.stack([faces, o], axis=2).reshape(n_faces, 6).astype(np.int32)


def face_curvature(
    vertices: Float[np.ndarray, "V 3"], adjacency: Int[np.ndarray, "F 6"]
) -> Float[np.ndarray, " F"]:
    """Mean-curvature estimate H_f per face, float64 [F], in 1 / (scene length).

    H_f = sum_k l_k beta_k / (4 A_f) over the face's three edges (see the module docstring).
    beta_k = 0 at boundary edges (`o` is the face's own third vertex) and across
    zero-area neighbours; faces with area <= 1e-12 * (bbox diagonal)^2 get 0. Never NaN.
    """
    v = np.asarray(vertices, np.float64)
    adjacency = np.asarray(adjacency)
    corner_idx = adjacency[:, 0::2]
    opposite_idx = adjacency[:, 1::2]
    # Edge k runs a -> b; c is the corner off it, the value `o` takes at a boundary.
    third_idx = np.roll(corner_idx, -2, axis=1)
    a = v[corner_idx]
    b = np.roll(a, -1, axis=1)
    o = v[opposite_idx]
    area_tol = area_tolerance(v)

    n_f = np.cross(a[:, 1] - a[:, 0], a[:, 2] - a[:, 0])
    area = 0.5 * np.linalg.norm(n_f, axis=-1)
    face_ok = area > area_tol
    # Guarded denominators instead of np.errstate: no warning even under filterwarnings=error.
    n_f = n_f / np.where(face_ok, 2.0 * area, 1.0)[:, None]

    edge = b - a
    length = np.linalg.norm(edge, axis=-1)
    t = edge / np.where(length > 0, length, 1.0)[..., None]

    n_k = np.cross(a - b, o - b)
    twice_area_k = np.linalg.norm(n_k, axis=-1)
    bend_ok = (opposite_idx != third_idx) & (0.5 * twice_area_k > area_tol) & face_ok[:, None]
    n_k = n_k / np.where(bend_ok, twice_area_k, 1.0)[..., None]

    n_f = n_f[:, None, :]
    beta = np.arctan2(np.sum(np.cross(n_f, n_k) * t, axis=-1), np.sum(n_f * n_k, axis=-1))
    beta = np.where(bend_ok, beta, 0.0)
    h = np.sum(length * beta, axis=-1) / (4.0 * np.where(face_ok, area, 1.0))
    return np.where(face_ok, h, 0.0)


def scao_scale(vertices: Float[np.ndarray, "V 3"]) -> float:
    """lambda, the length that makes x = lambda * H dimensionless: 2% of the bbox diagonal."""
    return _SCALE_FRACTION * bbox_diagonal(vertices)


def vertex_curvature(
    x_face: Float[np.ndarray, " F"],
    faces: Int[np.ndarray, "F 3"],
    vertices: Float[np.ndarray, "V 3"],
) -> Float[np.ndarray, " V"]:
    """Area-weighted mean of a per-face value over the faces around each vertex, [V].

    Vertices with no face of positive area around them get 0. Used by `smooth` mode, which
    interpolates these across each face.
    """
    v = np.asarray(vertices, np.float64)
    faces = np.asarray(faces)
    x_face = np.asarray(x_face, np.float64)
    p = v[faces]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=-1)
    idx = faces.ravel()
    weight = np.bincount(idx, weights=np.repeat(area, 3), minlength=len(v))
    total = np.bincount(idx, weights=np.repeat(area * x_face, 3), minlength=len(v))
    return np.where(weight > 0, total / np.where(weight > 0, weight, 1.0), 0.0)


def ambient_occlusion(
    x: Float[ArrayLike, "*shape"], k_c: Float[ArrayLike, ""], k_r: Float[ArrayLike, ""]
) -> Float[Array, "*shape"]:
    """SCAO factor (1 + k_r max(x, 0)) / (1 + k_c max(-x, 0)), same shape as `x`.

    x = lambda * H (dimensionless; > 0 on ridges, < 0 in valleys). k_c (concavity gain) and
    k_r (ridge gain) are >= 0, so the denominator is >= 1. The ambient term is k_a times this.
    Smooth in k_c and k_r; the kink at x = 0 is fixed geometry, not a fitted parameter.
    """
    x = jnp.asarray(x)
    return (1.0 + k_r * jnp.maximum(x, 0.0)) / (1.0 + k_c * jnp.maximum(-x, 0.0))


def mesh_scao(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], mode: str
) -> Float[np.ndarray, "F 3"]:
    """x = lambda * H at each face corner, float64 [F, 3], for the renderer to interpolate.

    mode "flat": x_f on all three corners (what the thesis's geometry shader emits).
    mode "smooth": the area-weighted vertex average of x_f at each corner.
    """
    if mode not in ("flat", "smooth"):
        raise ValueError(f"mode must be 'flat' or 'smooth', got {mode!r}")
    v = np.asarray(vertices, np.float64)
    faces = np.asarray(faces)
    x_face = scao_scale(v) * face_curvature(v, triangle_adjacency(faces))
    if mode == "flat":
        return np.repeat(x_face[:, None], 3, axis=1)
    return vertex_curvature(x_face, faces, v)[faces]
