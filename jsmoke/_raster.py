"""Rasterisation of opaque triangles: the camera G-buffer and the shadow map.

Ray-based and perspective-correct, as GL's interpolation is (MODEL.md sections 1 and 4):
each pixel centre's ray `eye + z * d` (d from `pixel_rays` or `texel_rays`, dot(d, forward)
== 1, so the ray parameter *is* the view depth) is intersected with the triangles near it.
A hit counts when near <= z <= far; the nearest z wins; equal z goes to the lowest face
index, so the result does not depend on the order of the work. No back-face culling (the GL
default).

The intersection is written with edge functions: for the edge (p, q) opposite vertex v,
E_v = d . N_pq with N_pq = (p - eye) x (q - p), the normal of the plane through the eye and
the edge. The E are proportional to the volumes of the tetrahedra from the eye to the hit
point and each edge, so E / sum(E) are the barycentrics of the hit point
(perspective-correct); the depth is the ray-plane parameter z = n . (v0 - eye) / (d . n),
n the face normal. N_pq is formed with the edge's ends in one canonical (lexicographic)
order and then signed, so two triangles sharing an edge get bit-for-bit opposite edge
functions there. Rounding still misplaces an edge function by up to a few ulp of the size
of its terms, |d| |p - eye| |q - p|, and near a shared vertex such errors can leave a pixel
centre outside every triangle of the fan. So the inside test has a relative tolerance:
E * sign(d . n) >= -INSIDE_TOL * |d| * max|v - eye| * max|q - p| (per triangle), a few times
that rounding error. It lets a triangle claim centres up to about
INSIDE_TOL * focal_px / cos(incidence) pixels outside it (a few thousandths of a pixel at
512 px); where two faces claim a pixel, the nearest z, then the lowest index, wins.
Barycentrics of such centres are clamped at 0 and renormalised.

Work is bounded by binning: triangles go into screen tiles (tile x tile pixels) by the
bounding box of their projection, clipped at the near plane (exact, not a whole-screen
guess); triangles entirely nearer than `near`, beyond `far`, or covering no pixel centre are
dropped. Each tile gets a fixed-capacity list of `max_per_tile` candidates in increasing
face order (one sort of all (tile, triangle) pairs), and a `lax.scan` over chunks of that
list tests each tile's pixels against its candidates only: memory O(pixels), work
O(pixels * max_per_tile). A `TileBudget` (`tile_budget`) can give the binning sort one slot
per (tile, triangle) pair instead of tiles x max_per_tile (about 10x fewer for a real mesh);
whether it does is the execution layout's choice (`_frame.Layout.raster_pair_slots`).

`rasterize` assumes max_per_tile >= tile_capacity(...) (or a budget from `tile_budget`) for
the same arguments: a tile with more candidates than that keeps only its lowest-indexed
ones, and the image is then wrong there without any error. Size it with `tile_capacity` or
`tile_budget` (host side, outside jit).
"""

from __future__ import annotations

import functools
import operator
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._camera import View, pixel_rays, texel_rays, to_view_space
from ._types import Barycentric, DepthImage, FaceIndex, ShadowMap, Triangles

#: Inside-test tolerance, relative to the size of the terms of the edge functions (see the
#: module docstring): 64 float32 ulp, several times the rounding error of an edge function,
#: so that shared edges and vertices leave no holes.
INSIDE_TOL = 2.0**-18

# Screen bounding boxes are widened by this many pixels before they are binned, so that the
# float rounding of the projection never drops a tile that the ray test would hit.
_BBOX_MARGIN_PX = 1.0 / 64.0

class Fragments(NamedTuple):
    """What the rasteriser saw at each pixel centre.

    face: (H, W) int32, triangle index, -1 where empty.
    bary: (H, W, 3) perspective-correct barycentrics (weights of v0, v1, v2, summing to 1),
        0 where empty.
    depth: (H, W) view depth along the camera's axis (camera) or linear light depth (shadow
        map), world units; `far` where empty.
    """

    face: FaceIndex
    bary: Barycentric
    depth: DepthImage


def _check_args(triangles, width, height, tile):
    if triangles.ndim != 3 or triangles.shape[1:] != (3, 3):
        raise ValueError(f"triangles must be (F, 3, 3), got {triangles.shape}")
    if triangles.shape[0] == 0:
        raise ValueError("no triangles to rasterise (F == 0)")
    for name, v in (("width", width), ("height", height), ("tile", tile)):
        if v < 1:
            raise ValueError(f"{name} must be >= 1, got {v}")


def _tile_grid(width: int, height: int, tile: int) -> tuple[int, int]:
    return -(-width // tile), -(-height // tile)


def _tile_ranges(view: View, tri, width: int, height: int, bottom_up: bool, tile: int):
    """Inclusive tile ranges (tx0, tx1, ty0, ty1), int32 (F,), and `live` (F,) bool.

    The box is that of the triangle clipped at the near plane (its vertices in front plus
    the points where its edges cross the plane), in pixel units, narrowed to the pixel
    centres it can contain.
    """
    x, y, z = to_view_space(view, tri)  # (F, 3) each
    dt = x.dtype
    # A near <= 0 would put the clip plane through the eye; projection needs z > 0.
    zc = jnp.maximum(view.near, view.far * 1e-7)
    x1, y1, z1 = (jnp.roll(v, -1, axis=1) for v in (x, y, z))  # edge k -> k+1
    front = z >= zc
    crosses = (z - zc) * (z1 - zc) < 0
    t = (zc - z) / jnp.where(crosses, z1 - z, jnp.ones_like(z))
    px = jnp.concatenate([x, x + t * (x1 - x)], axis=1)  # (F, 6)
    py = jnp.concatenate([y, y + t * (y1 - y)], axis=1)
    pz = jnp.concatenate([z, jnp.broadcast_to(zc, z.shape)], axis=1)
    ok = jnp.concatenate([front, crosses], axis=1)
    pz = jnp.where(ok, pz, jnp.ones_like(pz))
    ndc_x = px / (pz * (view.tan_half_fov * view.aspect))
    ndc_y = py / (pz * view.tan_half_fov)
    col = (ndc_x + 1.0) * (0.5 * width)  # pixel units, pixel j's centre at j + 0.5
    row = ((ndc_y + 1.0) if bottom_up else (1.0 - ndc_y)) * (0.5 * height)
    inf = jnp.asarray(jnp.inf, dt)

    def centre_range(p, n):
        lo = jnp.min(jnp.where(ok, p, inf), axis=1)
        hi = jnp.max(jnp.where(ok, p, -inf), axis=1)
        good = jnp.isfinite(lo) & jnp.isfinite(hi)
        # clip before the int cast so that far-off projections cannot overflow int32
        lo = jnp.clip(lo - 0.5 - _BBOX_MARGIN_PX, -1.0, n + 1.0)
        hi = jnp.clip(hi - 0.5 + _BBOX_MARGIN_PX, -1.0, n + 1.0)
        i0 = jnp.maximum(jnp.ceil(lo).astype(jnp.int32), 0)
        i1 = jnp.minimum(jnp.floor(hi).astype(jnp.int32), n - 1)
        return i0, i1, good & (i0 <= i1)

    j0, j1, okx = centre_range(col, width)
    i0, i1, oky = centre_range(row, height)
    live = okx & oky & jnp.any(front | crosses, axis=1) & (jnp.min(z, axis=1) <= view.far)
    return j0 // tile, j1 // tile, i0 // tile, i1 // tile, live


@functools.partial(jax.jit, static_argnames=("width", "height", "bottom_up", "tile"))
def _tile_counts(view, tri, width, height, bottom_up, tile):
    """(NT,) int32: the number of (near-clipped) triangle boxes meeting each tile."""
    ntx, nty = _tile_grid(width, height, tile)
    tx0, tx1, ty0, ty1, live = _tile_ranges(view, tri, width, height, bottom_up, tile)
    one = live.astype(jnp.int32)
    # 2-D difference array: +1 at each box's corner, -1 past its ends, then prefix sums.
    diff = jnp.zeros((nty + 1, ntx + 1), jnp.int32)
    diff = diff.at[ty0, tx0].add(one).at[ty0, tx1 + 1].add(-one)
    diff = diff.at[ty1 + 1, tx0].add(-one).at[ty1 + 1, tx1 + 1].add(one)
    return jnp.cumsum(jnp.cumsum(diff, axis=0), axis=1)[:nty, :ntx].reshape(-1)


def tile_capacity(view: View, triangles: Triangles, width: int, height: int, *,
                  bottom_up: bool = False, tile: int = 16) -> int:
    """The `max_per_tile` that `rasterize` needs for these arguments: the most triangles
    whose (near-clipped) screen box meets any one tile, rounded up to a multiple of 8
    (and at least 8). Host-side: it reads the count back from the device."""
    m = int(tile_counts(view, triangles, width, height, bottom_up=bottom_up, tile=tile)[0])
    return max(8, -(-m // 8) * 8)


def tile_counts(view: View, triangles: Triangles, width: int, height: int, *,
                bottom_up: bool = False, tile: int = 16) -> np.ndarray:
    """Candidates per tile, sorted in decreasing order (host side), for `tile_budget`."""
    tri = jnp.asarray(triangles, jnp.result_type(view.eye))
    width, height, tile = (operator.index(v) for v in (width, height, tile))
    _check_args(tri, width, height, tile)
    c = np.asarray(jax.device_get(_tile_counts(view, tri, width, height, bottom_up, tile)))
    return np.sort(c)[::-1]


class TileBudget(NamedTuple):
    """The static work budget of `rasterize`: every tile tests `capacity` candidates; pairs:
    slots for all (tile, triangle) pairs of the binning sort (>= their total; None: tiles x
    capacity)."""
    capacity: int
    pairs: int | None


def tile_budget(*counts: np.ndarray, pairs: bool = False) -> TileBudget:
    """The `TileBudget` for one or more `tile_counts` (e.g. one per frame or view, for one
    compiled raster that serves them all): the largest count, and with `pairs` one binning
    slot per (tile, triangle) pair (rounded up to 1024) instead of tiles x capacity."""
    top = max(int(c.max()) if len(c) else 0 for c in counts)
    capacity = max(8, -(-top // 8) * 8)   # as tile_capacity: multiples of 8 share compiles
    slots = None
    if pairs:
        total = max(int(_envelope(counts).sum()), 1)
        slots = -(-total // 1024) * 1024
    return TileBudget(capacity, slots)


def _envelope(counts) -> np.ndarray:
    """Elementwise maximum of sorted (decreasing) count vectors: rank by rank, no tile of
    any input is fuller than the envelope, and no input has more pairs in all."""
    env = np.zeros(max(len(c) for c in counts), np.int64)
    for c in counts:
        env[:len(c)] = np.maximum(env[:len(c)], c)
    return env


def _edge_normal(p, q, eye):
    """(p - eye) x (q - p) for (F, 3) world edge ends, formed in a canonical order of the two
    ends so that the reversed edge gives exactly the negated vector."""
    gt = (p[:, 0] > q[:, 0]) | ((p[:, 0] == q[:, 0]) & (
        (p[:, 1] > q[:, 1]) | ((p[:, 1] == q[:, 1]) & (p[:, 2] > q[:, 2]))))
    sw = gt[:, None]
    lo, hi = jnp.where(sw, q, p), jnp.where(sw, p, q)
    n = jnp.cross(lo - eye[None, :], hi - lo)
    return jnp.where(sw, -n, n)


def _bin(tx0, tx1, ty0, ty1, live, ntx: int, nty: int, k: int, pairs: int | None = None):
    """(NT, k) int32 candidate lists, tile-major, each in increasing face order; F marks an
    empty slot.

    Every (tile, triangle) pair of the boxes is enumerated into `pairs` slots (default
    NT * k, enough when no tile holds more than k; `TileBudget.pairs`, the total over tiles,
    is ~10x fewer for a real mesh), triangle-major, then sorted by (tile, face)."""
    f_count = tx0.shape[0]
    nt = ntx * nty
    n = nt * k if pairs is None else max(int(pairs), 1)
    wx = tx1 - tx0 + 1
    n_pairs = jnp.where(live, wx * (ty1 - ty0 + 1), 0)
    ends = jnp.cumsum(n_pairs)
    starts = ends - n_pairs
    # The triangle owning each slot: the last one with pairs whose run starts at or before
    # it (a scatter of run starts, then a running max; cheaper than a search per slot).
    fidx = jnp.arange(f_count, dtype=jnp.int32)
    owner = jnp.full((n,), -1, jnp.int32).at[starts].max(
        jnp.where(n_pairs > 0, fidx, -1), mode="drop")
    owner = jnp.clip(lax.cummax(owner), 0, f_count - 1)
    slot = jnp.arange(n, dtype=jnp.int32)
    used = slot < ends[-1]
    local = slot - starts[owner]
    w = jnp.maximum(wx[owner], 1)
    key = jnp.where(used, (ty0[owner] + local // w) * ntx + tx0[owner] + local % w, nt)
    face = jnp.where(used, owner, f_count)
    if (nt + 1) * (f_count + 1) < 2**31:  # one int32 sort key: (tile, face)
        both = jnp.sort(key * (f_count + 1) + face)
        key, face = both // (f_count + 1), both % (f_count + 1)
    else:  # slots are in face order already, so a stable sort by tile keeps it
        key, face = lax.sort((key, face), num_keys=1, is_stable=True)
    first = jnp.searchsorted(key, jnp.arange(nt + 1, dtype=key.dtype), side="left")
    first = first.astype(jnp.int32)
    count = first[1:] - first[:-1]
    j = jnp.arange(k, dtype=jnp.int32)[None, :]
    pos = jnp.minimum(first[:-1, None] + j, n - 1)
    return jnp.where(j < count[:, None], face[pos], f_count)


def rasterize(view: View, triangles: Triangles, width: int, height: int, *,
              max_per_tile, bottom_up: bool = False, tile: int = 16,
              chunk: int = 8) -> Fragments:
    """Rasterise opaque triangles (F, 3, 3) (world units, vertices v0, v1, v2) into a
    height x width image of `Fragments`.

    Rows follow `pixel_rays` (row 0 the top of the image), or with `bottom_up=True` follow
    `texel_rays` (row 0 at t = 0, GL texture order; then width == height). The static
    arguments are width, height, max_per_tile, bottom_up and tile; `view` and `triangles`
    are data. Assumes max_per_tile >= tile_capacity(view, triangles, width, height,
    bottom_up=bottom_up, tile=tile); an overflowing tile silently loses its
    highest-indexed candidates. Sizes need not be multiples of `tile`.

    max_per_tile: an int (every tile tests that many candidates) or a `TileBudget` from
    `tile_budget` (its capacity, and as many binning slots as there are pairs). chunk:
    candidates tested per scan step (`_frame.Layout.raster_chunk`).
    """
    pairs = None
    if isinstance(max_per_tile, TileBudget):
        pairs = None if max_per_tile.pairs is None else operator.index(max_per_tile.pairs)
        max_per_tile = max_per_tile.capacity
    dt = jnp.result_type(view.eye)
    tri = jnp.asarray(triangles, dt)
    width, height, tile, max_per_tile = (
        operator.index(v) for v in (width, height, tile, max_per_tile))
    _check_args(tri, width, height, tile)
    if max_per_tile < 1:
        raise ValueError(f"max_per_tile must be >= 1, got {max_per_tile}")
    if bottom_up and width != height:
        raise ValueError(f"a bottom-up (shadow map) raster is square, got {width}x{height}")
    f_count = tri.shape[0]
    ntx, nty = _tile_grid(width, height, tile)
    nt, npx = ntx * nty, tile * tile
    chunk = min(operator.index(chunk), max_per_tile)
    k = -(-max_per_tile // chunk) * chunk

    # Per-pixel rays, padded to whole tiles and laid out (tile, pixel in tile).
    rays = texel_rays(view, width) if bottom_up else pixel_rays(view, width, height)
    rays = jnp.pad(rays, ((0, nty * tile - height), (0, ntx * tile - width), (0, 0)),
                   mode="edge")
    rays = rays.reshape(nty, tile, ntx, tile, 3).transpose(0, 2, 1, 3, 4).reshape(nt, npx, 3)
    d = (rays[:, :, 0], rays[:, :, 1], rays[:, :, 2])  # (NT, P) each
    dnorm = jnp.linalg.norm(rays, axis=2)

    # Per-triangle coefficients: the three edge normals (inside test, barycentrics), the
    # face normal n and n . (v0 - eye) (depth: better conditioned than the sum of the edge
    # functions), and the inside tolerance without its |d|. A zero row at index F stands
    # for an empty slot (d . n == 0: never a hit).
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    eye = view.eye
    n0, n1, n2 = _edge_normal(v1, v2, eye), _edge_normal(v2, v0, eye), _edge_normal(v0, v1, eye)
    n = jnp.cross(v1 - v0, v2 - v0)
    vol = jnp.sum((v0 - eye[None, :]) * n, axis=1, keepdims=True)
    reach = jnp.max(jnp.linalg.norm(tri - eye[None, None, :], axis=2), axis=1)
    edge = jnp.max(jnp.linalg.norm(tri - jnp.roll(tri, 1, axis=1), axis=2), axis=1)
    tol = (INSIDE_TOL * reach * edge)[:, None]
    coef = jnp.concatenate([n0, n1, n2, n, vol, tol], axis=1)
    coef = jnp.concatenate([coef, jnp.zeros((1, 14), dt)], axis=0)  # (F + 1, 14)

    def dots(d, kc):  # d . n0, d . n1, d . n2, d . n, for kc of d's rank + 1
        return [d[0] * kc[..., 3 * i] + d[1] * kc[..., 3 * i + 1] + d[2] * kc[..., 3 * i + 2]
                for i in range(4)]

    tx0, tx1, ty0, ty1, live = _tile_ranges(view, tri, width, height, bottom_up, tile)
    cand = _bin(tx0, tx1, ty0, ty1, live, ntx, nty, k, pairs)  # (NT, K)
    inf = jnp.asarray(jnp.inf, dt)
    no_face = jnp.asarray(f_count, jnp.int32)

    def nearest(d, dnorm, cand):
        """(best_z, best_f) [T, P] of T tiles' rays d (3 x [T, P]) against cand [T, K]."""
        t, kk = cand.shape
        ch = min(chunk, kk)
        kk = -(-kk // ch) * ch
        cand = jnp.pad(cand, ((0, 0), (0, kk - cand.shape[1])), constant_values=f_count)
        cand = cand.reshape(t, kk // ch, ch).transpose(1, 2, 0)  # (K / C, C, T)
        init = (jnp.full((t, npx), inf), jnp.full((t, npx), no_face))
        step = functools.partial(_step, d, dnorm, ch)
        return lax.scan(step, init, cand)[0]

    def _step(d, dnorm, chunk, carry, cidx):  # cidx: (C, T) face indices
        kc = coef[cidx][:, :, None, :]  # (C, T, 1, 14)
        # One candidate at a time, elementwise over (NT, P): XLA fuses the chunk into one
        # loop over pixels that keeps the running nearest hit in registers (a reduction
        # over a candidate axis is several times slower on CPU). Each tile's candidates
        # come in increasing face order, so a strict `<` keeps the lowest face on ties.
        best_z, best_f = carry
        for j in range(chunk):
            kj = kc[j]
            e0, e1, e2, s = dots(d, kj)  # (T, P)
            sg = jnp.sign(s)
            # s == 0 (edge-on, or an empty slot) gives z = inf or nan: fails the depth test
            inside = jnp.minimum(jnp.minimum(e0 * sg, e1 * sg), e2 * sg) >= -dnorm * kj[..., 13]
            z = kj[..., 12] / s
            take = inside & (z >= view.near) & (z <= view.far) & (z < best_z)
            best_z = jnp.where(take, z, best_z)
            best_f = jnp.where(take, cidx[j][:, None], best_f)
        return (best_z, best_f), None

    best_z, best_f = nearest(d, dnorm, cand)

    # Barycentrics of the winner only, from the same edge functions.
    e0, e1, e2, s = dots(d, coef[best_f])  # (NT, P)
    e = jnp.stack([e0, e1, e2], axis=-1) * jnp.sign(s)[..., None]
    e = jnp.maximum(e, 0.0)  # tolerance-accepted centres: clamp, then renormalise
    empty = best_f == f_count
    tot = jnp.sum(e, axis=-1, keepdims=True)
    bary = jnp.where(empty[..., None], 0.0, e / jnp.where(empty[..., None], 1.0, tot))
    face = jnp.where(empty, -1, best_f)
    depth = jnp.where(empty, view.far, best_z)

    def untile(v):
        v = v.reshape((nty, ntx, tile, tile) + v.shape[2:])
        v = jnp.swapaxes(v, 1, 2).reshape((nty * tile, ntx * tile) + v.shape[4:])
        return v[:height, :width]

    return Fragments(untile(face), untile(bary.astype(dt)), untile(depth.astype(dt)))


rasterize_jit = jax.jit(
    rasterize, static_argnames=("width", "height", "max_per_tile", "bottom_up", "tile", "chunk"))


def shadow_map(light_view: View, triangles: Triangles, size: int, *, max_per_tile,
               tile: int = 16, chunk: int = 8) -> ShadowMap:
    """(S, S) linear light depth (world units along the light's axis) of the nearest
    occluder, `far` where empty; row 0 at t = 0 (GL texture order). Size `max_per_tile`
    with tile_capacity(light_view, triangles, size, size, bottom_up=True, tile=tile)."""
    return rasterize(light_view, triangles, size, size, max_per_tile=max_per_tile,
                     bottom_up=True, tile=tile, chunk=chunk).depth


shadow_map_jit = jax.jit(shadow_map, static_argnames=("size", "max_per_tile", "tile", "chunk"))
