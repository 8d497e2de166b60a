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
per (tile, triangle) pair instead of tiles x max_per_tile (about 10x fewer for a real mesh),
and can scan the tiles in groups, fullest first, each group for as many candidates as its
fullest tile holds (a loop with a trip count of its own, one compiled body): work close to
O(pixels * the mean count) where candidate counts are uneven (a mesh's silhouette tiles hold
~9x the average). Whether it does either is the execution layout's choice
(`_frame.Layout.raster_pair_slots`, `raster_group`).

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
from ._stored_jit import stored_jit
from ._types import Barycentric, DepthImage, FaceIndex, ShadowMap, Triangles

#: GL's sub-pixel precision: window coordinates are snapped to 1/SUBPIXEL of a pixel (Mesa's
#: llvmpipe: 8 bits, FIXED_ORDER; GL requires at least 4 and GPUs use 8 as well).
SUBPIXEL = 256

#: Snapped coordinates beyond this many pixels from the viewport's origin fall back to the ray
#: test: GL clips such triangles (guard band), which moves their snapped vertices, and float32
#: edge functions of fixed-point values this large are no longer exact.
_SNAP_RANGE_PX = 4096.0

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


def tile_grid(width: int, height: int, tile: int) -> tuple[int, int]:
    """(tiles across, tiles down) of a width x height image in tile x tile tiles, the last
    row and column partial where a side is not a whole number of tiles."""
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


@stored_jit(static_argnames=("width", "height", "bottom_up", "tile"), one_shot=True, keep=True)
def _tile_counts(view, tri, width, height, bottom_up, tile):
    """(NT,) int32: the number of (near-clipped) triangle boxes meeting each tile."""
    ntx, nty = tile_grid(width, height, tile)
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


#: How far (pixels) `host_tile_counts` widens each box beyond the program's: many times the
#: float32 rounding of a projected vertex (~1e-4 px at 512 px).
_HOST_MARGIN_PX = 1.0 / 64.0


def host_tile_counts(view: View, triangles: Triangles, width: int, height: int, *,
                     bottom_up: bool = False, tile: int = 16) -> np.ndarray:
    """An estimate of `tile_counts` on the host, in float64 NumPy and without a compiled
    program (a first run's tile-count program costs ~0.5 s on a 2-core CPU): each box as
    `_tile_ranges` forms it, widened by _HOST_MARGIN_PX and kept where the program's test
    could pass. Not a bound in every case (near-degenerate crossings of the near plane
    round apart): `rasterize_many(check=True)` says whether a budget made from it held."""
    f8 = lambda a: np.asarray(a, np.float64)
    eye, right, up, fwd = (f8(getattr(view, a)) for a in ("eye", "right", "up", "forward"))
    tan, aspect, near, far = (float(getattr(view, a)) for a in
                              ("tan_half_fov", "aspect", "near", "far"))
    zc = max(near, far * 1e-7)
    eps = 1e-6 * max(zc, 1.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        d = f8(triangles) - eye
        x, y, z = d @ right, d @ up, d @ fwd                  # (F, 3) each
        x1, y1, z1 = (np.roll(v, -1, axis=1) for v in (x, y, z))
        front = z >= zc - eps
        crosses = (z - zc) * (z1 - zc) <= 0
        t = np.where(crosses, (zc - z) / np.where(z1 != z, z1 - z, 1.0), 0.0)
        px = np.concatenate([x, x + t * (x1 - x)], axis=1)
        py = np.concatenate([y, y + t * (y1 - y)], axis=1)
        pz = np.concatenate([z, np.broadcast_to(zc, z.shape)], axis=1)
        ok = np.concatenate([front, crosses], axis=1)
        pz = np.where(ok & (pz > 0), pz, 1.0)
        col = (px / (pz * (tan * aspect)) + 1.0) * (0.5 * width)
        ndc_y = py / (pz * tan)
        row = ((ndc_y + 1.0) if bottom_up else (1.0 - ndc_y)) * (0.5 * height)

    def centre_range(p, n):
        lo = np.min(np.where(ok, p, np.inf), axis=1)
        hi = np.max(np.where(ok, p, -np.inf), axis=1)
        good = np.isfinite(lo) & np.isfinite(hi)
        m = _BBOX_MARGIN_PX + _HOST_MARGIN_PX
        lo = np.clip(np.where(good, lo, 0.0) - 0.5 - m, -1.0, n + 1.0)
        hi = np.clip(np.where(good, hi, 0.0) - 0.5 + m, -1.0, n + 1.0)
        i0 = np.maximum(np.ceil(lo).astype(np.int64), 0)
        i1 = np.minimum(np.floor(hi).astype(np.int64), n - 1)
        return i0, i1, good & (i0 <= i1)

    j0, j1, okx = centre_range(col, width)
    i0, i1, oky = centre_range(row, height)
    live = okx & oky & np.any(ok, axis=1) & (np.min(z, axis=1) <= far + eps)
    ntx, nty = tile_grid(width, height, tile)
    # 2-D difference array (as `_tile_counts`), its corners counted by one bincount
    tx0, tx1, ty0, ty1 = (a[live] // tile for a in (j0, j1, i0, i1))
    w = ntx + 1
    at = np.concatenate([ty0 * w + tx0, (ty1 + 1) * w + tx1 + 1,
                         ty0 * w + tx1 + 1, (ty1 + 1) * w + tx0])
    sign = np.repeat([1, 1, -1, -1], len(tx0))
    diff = np.bincount(at, weights=sign, minlength=(nty + 1) * w).reshape(nty + 1, w)
    counts = np.cumsum(np.cumsum(diff.astype(np.int64), axis=0), axis=1)[:nty, :ntx].reshape(-1)
    return np.sort(counts)[::-1]


class TileBudget(NamedTuple):
    """The static work budget of `rasterize`: every tile holds up to `capacity` candidates;
    pairs: slots for all (tile, triangle) pairs of the binning sort (>= their total; None:
    tiles x capacity); group: None (every tile tests `capacity` candidates, one scan), or
    tiles sorted by their count and scanned `group` at a time, each group for as many
    candidates as its fullest tile holds."""
    capacity: int
    pairs: int | None
    group: int | None = None


def tile_budget(*counts: np.ndarray, pairs: bool = False, group: int | None = None
                ) -> TileBudget:
    """The `TileBudget` for one or more `tile_counts` (e.g. one per frame or view, for one
    compiled raster that serves them all): the largest count, with `pairs` one binning
    slot per (tile, triangle) pair (rounded up to 1024) instead of tiles x capacity, and
    with `group` the grouped scan (`TileBudget`).

    The grouped scan does the work of the counts (rounded up per group) instead of tiles x
    capacity, for a loop a group at the same compile time: on a CPU it takes the orbit
    scene's 512^2 shadow map from 306 to 17 ms; a GPU, bound by the scan's steps and
    launches, keeps one uniform scan (docs/bench/HISTORY.md)."""
    top = max(int(c.max()) if len(c) else 0 for c in counts)
    capacity = max(8, -(-top // 8) * 8)   # as tile_capacity: multiples of 8 share compiles
    slots = None
    if pairs:
        total = max(int(_envelope(counts).sum()), 1)
        slots = -(-total // 1024) * 1024
    if group is not None and operator.index(group) < 1:
        raise ValueError(f"group must be >= 1, got {group}")
    return TileBudget(capacity, slots, group)


def _envelope(counts) -> np.ndarray:
    """Elementwise maximum of sorted (decreasing) count vectors: rank by rank, no tile of
    any input is fuller than the envelope, and no input has more pairs in all."""
    env = np.zeros(max(len(c) for c in counts), np.int64)
    for c in counts:
        env[:len(c)] = np.maximum(env[:len(c)], c)
    return env


def _snapped_edges(view: View, tri, width: int, height: int):
    """GL's coverage rule, per triangle: (F, 10) coefficients and `snap` (F,) bool.

    GL rasterises in window coordinates snapped to 1/SUBPIXEL px (round to nearest even,
    after moving pixel centres to integers: X = rint((x_win - 1/2) * SUBPIXEL)), with exact
    edge functions and a tie rule for centres that lie exactly on an edge, so that two
    triangles sharing it never both cover them. llvmpipe's rule, measured (tests/test_raster.py
    draws edges through pixel centres): in GL's window coordinates (y up) a centre on an edge
    is covered when the triangle lies to the right of the edge (a left edge) or, for a
    horizontal edge, above it (a bottom edge). Per edge (a -> b) of the triangle oriented
    counter-clockwise (sign s of its snapped area), E(P) = s [(Xb - Xa)(Py - Ya) -
    (Yb - Ya)(Px - Xa)] and the centre is inside when, for all three edges, E > 0 or E == 0
    on an edge the rule owns. E is evaluated exactly, in integers (`_edge_at_origin`): a
    float32 E is rounding noise at a tie between two large products, and two triangles
    sharing an edge would then both drop (or both claim) the centres on it. A zero-area
    triangle (s = 0) covers nothing, as in GL.

    Coefficients per edge k (opposite vertex k, a = v[k+1], b = v[k+2]): Xa, Ya, s (Xb - Xa),
    s (Yb - Ya) in 1/SUBPIXEL px (integers, exact in float32), then the three owned flags
    (1 or 0). `snap` is false where GL would clip (a
    vertex nearer than `near`) or the coordinates leave _SNAP_RANGE_PX; those keep the ray
    test. The window coordinates are formed as GL's are (x_clip / w then the viewport
    transform), in float32 like GL, though not necessarily with the same rounding: a vertex
    within an ulp of a snapping boundary may land on the other side of it (rare, and it moves
    an edge by 1/SUBPIXEL px only). And GL clips a triangle that leaves the viewport
    (llvmpipe does, at its edges; measured), so the ends of its edges there are new,
    snapped, vertices on the viewport's border, while here the edges run to the original
    ones: the lines agree to within 1/(2 SUBPIXEL) px, and a centre exactly on such an
    edge may be decided the other way. On the bundled and test scenes every camera pixel
    and shadow-map texel is covered alike (benchmarks/parity.py).
    """
    x, y, z = to_view_space(view, tri)  # (F, 3) each
    dt = x.dtype
    zc = jnp.maximum(view.near, view.far * 1e-7)
    zs = jnp.where(z > 0, z, jnp.ones_like(z))
    wx = (x / (zs * (view.tan_half_fov * view.aspect)) + 1.0) * (0.5 * width)
    wy = (y / (zs * view.tan_half_fov) + 1.0) * (0.5 * height)   # window y: up, GL's
    fx = jnp.round((wx - 0.5) * SUBPIXEL)   # round half to even, as SSE's cvtps2dq
    fy = jnp.round((wy - 0.5) * SUBPIXEL)
    lim = _SNAP_RANGE_PX * SUBPIXEL
    snap = (jnp.all(z >= zc, axis=1) & jnp.all(jnp.abs(fx) < lim, axis=1)
            & jnp.all(jnp.abs(fy) < lim, axis=1))
    fx = jnp.where(snap[:, None], fx, 0.0)
    fy = jnp.where(snap[:, None], fy, 0.0)
    ax, ay = jnp.roll(fx, -1, axis=1), jnp.roll(fy, -1, axis=1)   # a = v[k+1]
    bx, by = jnp.roll(fx, -2, axis=1), jnp.roll(fy, -2, axis=1)   # b = v[k+2]
    area = ((bx[:, 0] - ax[:, 0]) * (fy[:, 0] - ay[:, 0])
            - (by[:, 0] - ay[:, 0]) * (fx[:, 0] - ax[:, 0]))
    sg = jnp.sign(area)[:, None]
    ex, ey = sg * (bx - ax), sg * (by - ay)
    # the gradient of E over (Px, Py) is (-ey, ex): the triangle is right of the edge when
    # -ey > 0, above a horizontal one when ex > 0
    owned = (-ey > 0) | ((ey == 0) & (ex > 0))
    o = owned.astype(dt)
    coef = jnp.concatenate([jnp.stack([ax, ay, ex, ey], axis=2).reshape(-1, 12), o], axis=1)
    return coef.astype(dt), snap


# Columns of the per-triangle coefficients in `rasterize`: 3 edge normals, the face normal,
# n . (v0 - eye), the tolerance (14), the snapped edges (15) and the snap flag.
_NCOEF = 30


def _split(a):
    """int32 a (|a| < 2^21) as (hi, lo): a = hi * 2^11 + lo, 0 <= lo < 2^11."""
    return a >> 11, a & 2047


def _edge_at_origin(ex, ey, dx, dy, owned):
    """Per (tile, candidate) and edge: the exact integer E(O) = ex dy - ey dx at the tile's
    origin pixel O (dx = Ox - Xa, dy = Oy - Ya; all int32 of magnitude < 2^21, so E(O) has up
    to 43 bits) as the int32 `q` that `_snapped_inside` adds its per-pixel step to:
    E(O) = 256 Q + R with 0 <= R < 256, q = clamp(Q, +-2^29) + [R > 0 or owned].

    Why: inside the tile E(P) = E(O) + 256 (ex v - ey u) for the pixel offsets (u, v), so
    E(P) > 0, or E(P) == 0 on an owned edge, is exactly q + ex v - ey u > 0; and a |Q|
    beyond the per-pixel steps (|ex v - ey u| < 2^27 for tiles up to 32 px) decides the
    whole tile, so Q may be clamped. The products are formed from 11-bit limbs, exact in
    int32."""
    eh, el = _split(ex)
    fh, fl = _split(ey)
    yh, yl = _split(dy)
    xh, xl = _split(dx)
    hi = eh * yh - fh * xh                           # x 2^22, |.| < 2^21
    mid = eh * yl + el * yh - fh * xl - fl * xh      # x 2^11, |.| < 2^24
    lo = el * yl - fl * xl                           # x 1,    |.| < 2^22
    lo_q, r = lo >> 8, lo & 255                      # lo = 256 lo_q + r
    # Q = hi 2^14 + mid 2^3 + lo_q; decide the clamp in float first (no int32 overflow)
    approx = hi.astype(jnp.float32) * 16384.0 + mid.astype(jnp.float32) * 8.0
    big = jnp.abs(approx) >= 2.0**28
    small = jnp.clip(hi, -(2**15), 2**15) * 16384 + mid * 8 + lo_q
    lim = 2**29
    q = jnp.where(big, jnp.where(approx > 0, lim, -lim), jnp.clip(small, -lim, lim))
    return q + ((r > 0) | owned).astype(jnp.int32)


def _snapped_setup(origin, kc):
    """Per (candidate, tile) and edge, what `_snapped_inside` steps over the tile's pixels:
    (q, ex, ey), int32 [C, T, 1, 3] each. origin: (Ox, Oy) [T, 1] int32, each tile's first
    pixel in snapped window coordinates; kc [C, T, 1, _NCOEF] the candidates' coefficients
    (columns 14 on: `_snapped_edges`). Done for a whole scan chunk at once, outside the
    per-candidate loop, so that the compiled step stays small."""
    ox, oy = (o[None, :, :, None] for o in origin)
    e = kc[..., 14:26].reshape(kc.shape[:-1] + (3, 4)).astype(jnp.int32)
    ax, ay, ex, ey = (e[..., i] for i in range(4))
    q = _edge_at_origin(ex, ey, ox - ax, oy - ay, kc[..., 26:29] > 0)
    return q, ex, ey


def _snapped_inside(offset, q, ex, ey):
    """GL's coverage (`_snapped_edges`) of the pixel centres of T tiles by one candidate per
    tile: [T, P] bool. offset: (u, v) [1, P] int32, each pixel's offset in pixels from its
    tile's first one (window y up); q, ex, ey [T, 1, 3] from `_snapped_setup`."""
    u, v = offset
    inside = None
    for k in range(3):
        ins = q[..., k] + ex[..., k] * v - ey[..., k] * u > 0   # [T, P]
        inside = ins if inside is None else inside & ins
    return inside


def _edge_normal(p, q, eye):
    """(p - eye) x (q - p) for (F, 3) world edge ends, formed in a canonical order of the two
    ends so that the reversed edge gives exactly the negated vector."""
    gt = (p[:, 0] > q[:, 0]) | ((p[:, 0] == q[:, 0]) & (
        (p[:, 1] > q[:, 1]) | ((p[:, 1] == q[:, 1]) & (p[:, 2] > q[:, 2]))))
    sw = gt[:, None]
    lo, hi = jnp.where(sw, q, p), jnp.where(sw, p, q)
    n = jnp.cross(lo - eye[None, :], hi - lo)
    return jnp.where(sw, -n, n)


def slot_owners(counts, slots: int):
    """Runs of counts [N] (int32, >= 0) laid end to end into `slots` slots: for each slot
    the run that owns it (int32 [slots]; past the last run, clipped into 0..N-1), its offset
    in that run, and whether it is used (inside the runs' total). The owner is the last run
    that starts at or before the slot: a scatter of run starts, then a running max
    (cheaper than a search per slot)."""
    n = counts.shape[0]
    ends = jnp.cumsum(counts)
    starts = ends - counts
    idx = jnp.arange(n, dtype=jnp.int32)
    owner = jnp.full((slots,), -1, jnp.int32).at[starts].max(
        jnp.where(counts > 0, idx, -1), mode="drop")
    owner = jnp.clip(lax.cummax(owner), 0, max(n - 1, 0))
    slot = jnp.arange(slots, dtype=jnp.int32)
    return owner, slot - starts[owner], slot < ends[-1]


def sorted_box_pairs(tx0, tx1, ty0, ty1, live, ntx: int, nty: int, slots: int,
                     one_key: bool | None = None, keep=None, grids=None):
    """(tile [slots], item [slots]) int32: every (tile, item) pair of N items' inclusive
    tile boxes (tx0..tx1, ty0..ty1, int32 [N], where live [N]), sorted by tile and then
    item; unused slots (tile NT, item N) at the end, pairs past `slots` dropped. The pairs
    are enumerated item-major into the slots, then sorted: by one uint32 key tile * (N + 1)
    + item where it fits 32 bits (one_key None; a CPU sorts one array ~3x faster than a
    key and a value), else by a stable sort on the tile carrying the item. keep, if given,
    (item, tile x, tile y) int32 [slots] -> bool [slots], drops the pairs it is False for
    (they sort with the unused slots): a box's tiles that its item cannot reach. grids, if
    given, (first, across) int32 [N]: item i's box is in a grid of its own, across[i] tiles
    wide, whose tiles are first[i] on in one sequence of ntx * nty tiles for all the grids
    (several images binned by one sort; pass ntx the total and nty 1)."""
    n_items = tx0.shape[0]
    nt = ntx * nty
    wx = tx1 - tx0 + 1
    # each slot's item and its pair's place in the item's box (row-major)
    owner, local, used = slot_owners(jnp.where(live, wx * (ty1 - ty0 + 1), 0), slots)
    w = jnp.maximum(wx[owner], 1)
    tx, ty = tx0[owner] + local % w, ty0[owner] + local // w
    if keep is not None:
        used = used & keep(owner, tx, ty)
    if grids is None:
        tile_of = ty * ntx + tx
    else:
        first, across = grids
        tile_of = first[owner] + ty * across[owner] + tx
    key = jnp.where(used, tile_of, nt)
    item = jnp.where(used, owner, n_items)
    if one_key is None:
        one_key = (nt + 1) * (n_items + 1) < 2**32
    if one_key:
        u = jnp.uint32(n_items + 1)
        both = jnp.sort(key.astype(jnp.uint32) * u + item.astype(jnp.uint32))
        return (both // u).astype(jnp.int32), (both % u).astype(jnp.int32)
    # slots are in item order already, so a stable sort by tile keeps it
    return lax.sort((key, item), num_keys=1, is_stable=True)


def first_of_keys(key, n: int):
    """first int32 [n + 1]: first[t] the index of the first of the sorted keys key [P] that
    is >= t (searchsorted of 0..n, from the left), so that key t holds first[t]:first[t + 1].
    On a GPU the binary search is unrolled: as a loop, each of its ~20 steps has launches
    and copies of its own (an H100's 512^2 loop frame, whose binnings search twice, one
    process each on one machine: 344 -> 176 device events a frame, 4.68 -> 4.19 ms back to
    back). A CPU keeps the loop, its programs as before. The choice follows the default
    backend at trace time, where JAX places the programs."""
    method = "scan_unrolled" if jax.default_backend() == "gpu" else "scan"
    return jnp.searchsorted(key, jnp.arange(n + 1, dtype=key.dtype), side="left",
                            method=method).astype(jnp.int32)


def _bin(tx0, tx1, ty0, ty1, live, ntx: int, nty: int, k: int, pairs: int | None = None,
         grids=None, with_check: bool = False):
    """(NT, k) int32 candidate lists, tile-major, each in increasing face order; F marks an
    empty slot.

    Every (tile, triangle) pair of the boxes is enumerated into `pairs` slots (default
    NT * k, enough when no tile holds more than k; `TileBudget.pairs`, the total over tiles,
    is ~10x fewer for a real mesh), triangle-major, then sorted by (tile, face)
    (`sorted_box_pairs`; grids: its grids, for the triangles of several images at once).
    with_check: (cand, held), held a bool [] that is False where pairs or candidates were
    cut (more pairs than slots, or a tile of more than k)."""
    f_count = tx0.shape[0]
    nt = ntx * nty
    n = nt * k if pairs is None else max(int(pairs), 1)
    key, face = sorted_box_pairs(tx0, tx1, ty0, ty1, live, ntx, nty, n, grids=grids)
    first = first_of_keys(key, nt)
    count = first[1:] - first[:-1]
    j = jnp.arange(k, dtype=jnp.int32)[None, :]
    pos = jnp.minimum(first[:-1, None] + j, n - 1)
    cand = jnp.where(j < count[:, None], face[pos], f_count)
    if not with_check:
        return cand
    # whether nothing was cut: every pair had a slot and no tile more than k candidates
    wx, wy = tx1 - tx0 + 1, ty1 - ty0 + 1
    pairs_needed = jnp.sum(jnp.where(live, wx * wy, 0))
    return cand, (pairs_needed <= n) & (jnp.max(count) <= k)


class RasterTarget(NamedTuple):
    """One image of `rasterize_many` (static): its size, its row order (`rasterize`'s
    bottom_up) and its work budget (`rasterize`'s max_per_tile: an int or a `TileBudget`)."""
    width: int
    height: int
    bottom_up: bool
    budget: TileBudget | int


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
    `tile_budget` (its capacity, as many binning slots as there are pairs, and the grouped
    scan if it has a group: the same image, less work). chunk:
    candidates tested per scan step (`_frame.Layout.raster_chunk`).
    """
    return rasterize_many((view,), (triangles,),
                          (RasterTarget(width, height, bottom_up, max_per_tile),),
                          tile=tile, chunk=chunk)[0]


def rasterize_many(views: tuple, triangles: tuple, targets: tuple, *, tile: int = 16,
                   chunk: int = 8, check: bool = False) -> tuple:
    """`rasterize` of several images at once: views[i] and triangles[i] (F_i, 3, 3) into
    the image targets[i] (`RasterTarget`), one `Fragments` each (faces index triangles[i]).

    One program for all: the images' tiles are binned by one sort and scanned by one loop
    body, so that a camera's G-buffer and a shadow map compile the rasteriser once, not once
    per image size (a CPU's cold `jsmoke render` compiled it twice, ~1.2 s each). The
    images' results are those of `rasterize` one image at a time (the same arithmetic per
    pixel and candidate; two programs may round a depth 1 ulp apart). Their budgets must
    agree on the grouped scan (`TileBudget.group`), which sorts the tiles of all the images
    together; every tile's candidate list is as
    long as the largest capacity (the ungrouped scan, a GPU's, tests that many for every
    tile, so that it suits images of like counts). check: return (fragments, held),
    held a bool [] that is False where a budget was too small (a tile's candidates or the
    binning's pairs were cut, and the images may be wrong): for budgets from an estimate
    (`host_tile_counts`)."""
    n = len(views)
    if n < 1 or len(triangles) != n or len(targets) != n:
        raise ValueError(f"rasterize_many: {n} views, {len(triangles)} triangle sets and "
                         f"{len(targets)} targets (one each, at least one)")
    caps, pair_slots, groups = [], [], set()
    for t in targets:
        b = t.budget
        if isinstance(b, TileBudget):
            caps.append(operator.index(b.capacity))
            pair_slots.append(None if b.pairs is None else operator.index(b.pairs))
            groups.add(None if b.group is None else operator.index(b.group))
        else:
            caps.append(operator.index(b))
            pair_slots.append(None)
            groups.add(None)
    if len(groups) != 1:
        raise ValueError(f"rasterize_many: the targets' budgets group differently: {groups}")
    group = groups.pop()
    dt = jnp.result_type(views[0].eye)
    tris = [jnp.asarray(t, dt) for t in triangles]
    sizes = [(operator.index(t.width), operator.index(t.height), bool(t.bottom_up))
             for t in targets]
    tile = operator.index(tile)
    for tri, (width, height, bottom_up), cap in zip(tris, sizes, caps):
        _check_args(tri, width, height, tile)
        if cap < 1:
            raise ValueError(f"max_per_tile must be >= 1, got {cap}")
        if bottom_up and width != height:
            raise ValueError(f"a bottom-up (shadow map) raster is square, got {width}x{height}")
    if tile > 32:
        raise ValueError(f"tile must be <= 32 (the snapped edge test's range), got {tile}")
    npx = tile * tile
    chunk = min(operator.index(chunk), max(caps))
    per_k = [-(-cap // chunk) * chunk for cap in caps]
    k = max(per_k)
    grids = [tile_grid(w, h, tile) for w, h, _ in sizes]
    nts = [ntx * nty for ntx, nty in grids]
    nt = sum(nts)
    tile_at = np.cumsum([0] + nts)          # image i's tiles: tile_at[i] .. tile_at[i + 1]
    f_counts = [tri.shape[0] for tri in tris]
    face_at = np.cumsum([0] + f_counts)     # its triangles in the joint list: face_at[i] on
    f_count = int(face_at[-1])              # the empty slot: a zero row (d . n == 0)

    def tiled(view, width, height, bottom_up, ntx, nty):
        """Per-pixel rays (NT, P, 3), padded to whole tiles, and each tile's first pixel in
        GL's snapped window coordinates (1/SUBPIXEL px, pixel centres at integers, y up):
        what the snapped edge functions are stepped over (_snapped_inside)."""
        rays = texel_rays(view, width) if bottom_up else pixel_rays(view, width, height)
        rays = jnp.pad(rays, ((0, nty * tile - height), (0, ntx * tile - width), (0, 0)),
                       mode="edge")
        rays = rays.reshape(nty, tile, ntx, tile, 3).transpose(0, 2, 1, 3, 4)
        tcol = jnp.arange(ntx, dtype=jnp.int32) * tile
        trow = jnp.arange(nty, dtype=jnp.int32) * tile
        trow = trow if bottom_up else (height - 1) - trow
        origin = (jnp.broadcast_to(tcol[None, :], (nty, ntx)).reshape(-1, 1) * SUBPIXEL,
                  jnp.broadcast_to(trow[:, None], (nty, ntx)).reshape(-1, 1) * SUBPIXEL)
        return rays.reshape(ntx * nty, npx, 3), origin

    def coefficients(view, tri, width, height):
        """Per-triangle coefficients (F, _NCOEF): the three edge normals (inside test,
        barycentrics), the face normal n and n . (v0 - eye) (depth: better conditioned than
        the sum of the edge functions), the inside tolerance without its |d|, and the
        snapped edges."""
        v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
        eye = view.eye
        n0, n1, n2 = (_edge_normal(v1, v2, eye), _edge_normal(v2, v0, eye),
                      _edge_normal(v0, v1, eye))
        nrm = jnp.cross(v1 - v0, v2 - v0)
        vol = jnp.sum((v0 - eye[None, :]) * nrm, axis=1, keepdims=True)
        reach = jnp.max(jnp.linalg.norm(tri - eye[None, None, :], axis=2), axis=1)
        edge = jnp.max(jnp.linalg.norm(tri - jnp.roll(tri, 1, axis=1), axis=2), axis=1)
        tol = (INSIDE_TOL * reach * edge)[:, None]
        snapped, snap = _snapped_edges(view, tri, width, height)
        return jnp.concatenate([n0, n1, n2, nrm, vol, tol, snapped,
                                snap[:, None].astype(dt)], axis=1)

    parts = [tiled(v, w, h, bu, ntx, nty)
             for v, (w, h, bu), (ntx, nty) in zip(views, sizes, grids)]
    rays = jnp.concatenate([p[0] for p in parts]) if n > 1 else parts[0][0]
    origin = tuple(jnp.concatenate([p[1][i] for p in parts]) for i in range(2)) if n > 1 \
        else parts[0][1]
    d = (rays[:, :, 0], rays[:, :, 1], rays[:, :, 2])  # (NT, P) each
    dnorm = jnp.linalg.norm(rays, axis=2)
    # each pixel's offset in pixels from its tile's first one (window y up); per tile where
    # the images' row orders differ
    pu = jnp.arange(npx, dtype=jnp.int32) % tile
    pv = jnp.arange(npx, dtype=jnp.int32) // tile
    ups = {bu for _, _, bu in sizes}
    if len(ups) == 1:
        offset = (pu[None, :], (pv if ups.pop() else -pv)[None, :])
    else:
        sign = np.concatenate([np.full(m, 1 if bu else -1, np.int32)
                               for m, (_, _, bu) in zip(nts, sizes)])
        offset = (pu[None, :], jnp.asarray(sign)[:, None] * pv[None, :])
    # each tile's clip distances: the view's (scalars for one image)
    if n == 1:
        near, far = views[0].near, views[0].far
    else:
        near, far = (jnp.concatenate([jnp.broadcast_to(getattr(v, a), (m, 1))
                                      for v, m in zip(views, nts)]) for a in ("near", "far"))

    # A zero row at index F (the images' triangles in one list) stands for an empty slot
    # (d . n == 0: never a hit).
    coef = jnp.concatenate([coefficients(v, tri, w, h)
                            for v, tri, (w, h, _) in zip(views, tris, sizes)]
                           + [jnp.zeros((1, _NCOEF), dt)], axis=0)  # (F + 1, _NCOEF)

    def dots(d, kc):  # d . n0, d . n1, d . n2, d . n, for kc of d's rank + 1
        return [d[0] * kc[..., 3 * i] + d[1] * kc[..., 3 * i + 1] + d[2] * kc[..., 3 * i + 2]
                for i in range(4)]

    boxes = [_tile_ranges(v, tri, w, h, bu, tile)
             for v, tri, (w, h, bu) in zip(views, tris, sizes)]
    if n == 1:
        (ntx, nty), = grids
        binned = _bin(*boxes[0], ntx, nty, k, pair_slots[0], with_check=check)  # (NT, K)
    else:
        # one sort for all the images: each triangle's box in its image's grid
        tx0, tx1, ty0, ty1, live = (jnp.concatenate([b[i] for b in boxes]) for i in range(5))
        # (broadcasts, not F-long constants in the program)
        first = jnp.concatenate([jnp.full((f,), int(tile_at[i]), jnp.int32)
                                 for i, f in enumerate(f_counts)])
        across = jnp.concatenate([jnp.full((f,), grids[i][0], jnp.int32)
                                  for i, f in enumerate(f_counts)])
        slots = sum(m * kk if p is None else p for m, kk, p in zip(nts, per_k, pair_slots))
        binned = _bin(tx0, tx1, ty0, ty1, live, nt, 1, k, slots, grids=(first, across),
                      with_check=check)
    cand, held = binned if check else (binned, None)
    inf = jnp.asarray(jnp.inf, dt)
    no_face = jnp.asarray(f_count, jnp.int32)

    def nearest(d, dnorm, origin, cand):
        """(best_z, best_f) [T, P] of T tiles' rays d (3 x [T, P]), first pixels origin
        (2 x [T, 1]), against all of cand [T, K] (K a multiple of chunk)."""
        t, kk = cand.shape
        cand = cand.reshape(t, kk // chunk, chunk).transpose(1, 2, 0)  # (K / C, C, T)
        init = (jnp.full((t, npx), inf), jnp.full((t, npx), no_face))
        step = functools.partial(_step, d, dnorm, origin, offset, near, far, chunk)
        return lax.scan(step, init, cand)[0]

    def per_tile(x, at):   # a per-tile value [NT, ...] at tiles `at`; one shared by all as is
        return x[at] if jnp.ndim(x) and x.shape[0] == nt else x

    def nearest_grouped(tiles, count):
        """(best_z, best_f) [G, P] of the tiles `tiles` [G] against their first
        ceil(max(count) / chunk) chunks of candidates only: a trip count per group. A
        padding entry (tile nt, count 0) scans tile nt - 1's lists; its result is dropped."""
        at = jnp.minimum(tiles, nt - 1)
        dg, ng, og = tuple(x[at] for x in d), dnorm[at], tuple(o[at] for o in origin)
        offg = tuple(per_tile(o, at) for o in offset)
        near_g, far_g = per_tile(near, at), per_tile(far, at)
        cg = cand[at].reshape(-1, k // chunk, chunk).transpose(1, 2, 0)  # (K / C, C, G)
        steps = (jnp.max(count) + chunk - 1) // chunk
        init = (jnp.full((tiles.shape[0], npx), inf), jnp.full((tiles.shape[0], npx), no_face))
        body = lambda i, carry: _step(dg, ng, og, offg, near_g, far_g, chunk, carry, cg[i])[0]
        return lax.fori_loop(0, steps, body, init)

    def _step(d, dnorm, origin, offset, near, far, chunk, carry, cidx):  # cidx: (C, T)
        kc = coef[cidx][:, :, None, :]  # (C, T, 1, _NCOEF)
        # One candidate at a time, elementwise over (NT, P): XLA fuses the chunk into one
        # loop over pixels that keeps the running nearest hit in registers (a reduction
        # over a candidate axis is several times slower on CPU). Each tile's candidates
        # come in increasing face order, so a strict `<` keeps the lowest face on ties.
        best_z, best_f = carry
        sq, sx, sy = _snapped_setup(origin, kc)
        for j in range(chunk):
            kj = kc[j]
            e0, e1, e2, s = dots(d, kj)  # (T, P)
            sg = jnp.sign(s)
            # s == 0 (edge-on, or an empty slot) gives z = inf or nan: fails the depth test
            by_ray = jnp.minimum(jnp.minimum(e0 * sg, e1 * sg), e2 * sg) >= -dnorm * kj[..., 13]
            by_gl = _snapped_inside(offset, sq[j], sx[j], sy[j])
            inside = jnp.where(kj[..., _NCOEF - 1] > 0, by_gl, by_ray)
            z = kj[..., 12] / s
            take = inside & (z >= near) & (z <= far) & (z < best_z)
            best_z = jnp.where(take, z, best_z)
            best_f = jnp.where(take, cidx[j][:, None], best_f)
        return (best_z, best_f), None

    if group is None or group >= nt:
        best_z, best_f = nearest(d, dnorm, origin, cand)
    else:
        # fullest tiles first, so that a group's tiles hold similar counts; padded with
        # tile index nt (no candidates, dropped on the way back)
        count = jnp.sum(cand < f_count, axis=1)
        ngroups = -(-nt // group)
        order = jnp.argsort(-count, stable=True).astype(jnp.int32)
        order = jnp.pad(order, (0, ngroups * group - nt), constant_values=nt)
        count = jnp.pad(count, (0, ngroups * group - nt))[order]   # the padding's is 0
        bz, bf = lax.map(lambda a: nearest_grouped(*a),
                         (order.reshape(ngroups, group), count.reshape(ngroups, group)))
        best_z = jnp.full((nt, npx), inf).at[order].set(bz.reshape(-1, npx), mode="drop")
        best_f = jnp.full((nt, npx), no_face).at[order].set(bf.reshape(-1, npx), mode="drop")

    def fragments(i):
        """Image i's Fragments: barycentrics of the winner only, from the same edge
        functions."""
        (ntx, nty), (width, height, _) = grids[i], sizes[i]
        ts = slice(int(tile_at[i]), int(tile_at[i + 1]))
        bz, bf = best_z[ts], best_f[ts]
        # from the image's own rays, as one image's raster forms them (not a slice of all
        # the images' rays: XLA rounded those apart, ~1e-6)
        r = parts[i][0]
        e0, e1, e2, s = dots((r[:, :, 0], r[:, :, 1], r[:, :, 2]), coef[bf])  # (NT_i, P)
        e = jnp.stack([e0, e1, e2], axis=-1) * jnp.sign(s)[..., None]
        e = jnp.maximum(e, 0.0)  # tolerance-accepted centres: clamp, then renormalise
        empty = bf == f_count
        tot = jnp.sum(e, axis=-1, keepdims=True)
        bary = jnp.where(empty[..., None], 0.0, e / jnp.where(empty[..., None], 1.0, tot))
        face = jnp.where(empty, -1, bf - int(face_at[i]))
        depth = jnp.where(empty, views[i].far, bz)

        def untile(v):
            v = v.reshape((nty, ntx, tile, tile) + v.shape[2:])
            v = jnp.swapaxes(v, 1, 2).reshape((nty * tile, ntx * tile) + v.shape[4:])
            return v[:height, :width]

        return Fragments(untile(face), untile(bary.astype(dt)), untile(depth.astype(dt)))

    out = tuple(fragments(i) for i in range(n))
    return (out, held) if check else out


rasterize_jit = stored_jit(rasterize, static_argnames=("width", "height", "max_per_tile",
                           "bottom_up", "tile", "chunk"), one_shot=True, keep=True)
# a prepare's camera G-buffers and a still light's one shadow map, drawn by one program where
# a later run reads them back (`_prepare.rasters`): the rasteriser compiled once, not twice
rasterize_many_once_jit = stored_jit(rasterize_many,
                                     static_argnames=("targets", "tile", "chunk", "check"),
                                     one_shot=True, keep=True)


def shadow_map(light_view: View, triangles: Triangles, size: int, *, max_per_tile,
               tile: int = 16, chunk: int = 8) -> ShadowMap:
    """(S, S) linear light depth (world units along the light's axis) of the nearest
    occluder, `far` where empty; row 0 at t = 0 (GL texture order). Size `max_per_tile`
    with tile_capacity(light_view, triangles, size, size, bottom_up=True, tile=tile)."""
    return rasterize(light_view, triangles, size, size, max_per_tile=max_per_tile,
                     bottom_up=True, tile=tile, chunk=chunk).depth


# a moving light's maps, one a frame: optimised; a still light's one map, where a later run
# reads it back (`_prepare.shadow_maps`): a one-shot stage
shadow_map_jit = stored_jit(shadow_map, static_argnames=("size", "max_per_tile", "tile",
                            "chunk"), keep=True)
shadow_map_once_jit = shadow_map_jit.one_shot_twin()
