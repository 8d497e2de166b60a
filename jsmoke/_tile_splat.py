"""The smoke's uncached sums by screen tiles: the particles binned to t x t tiles of the
screen and each tile's pixels summed over its particles, with no scatter per fragment.

`_splat.splat_sum` scatter-adds every patch pixel of every particle into the image. On a
GPU each of those adds is an atomic on the pixel, and under the smoke's core a pixel takes
thousands of them (at 512^2 with 65k particles, 2.3e8 patch pixels a frame, up to ~14,000
particles over one 8 x 8 tile). Here, as tile rasterisers of splats do:

1. every live particle's pixel box (the pixel centres its disc can reach) is cut into the
   tiles it meets, less the box's corner tiles whose pixel centres the disc misses
   (`_disc_meets_tile`): (tile, particle) pairs, sorted by tile and, within a tile, by
   particle;
2. each tile's list is cut into work items of `chunk` particles (the last one padded);
3. a `lax.scan` over batches of items forms, for each item, the chunk x t^2 fragments'
   values, sums them over the chunk in registers (one fused loop), and adds the item's
   t^2 partial sums into its tile: one add per pixel per `chunk` particles.

A fragment's value is the patch path's, formula for formula (`_splat.window_patches`,
`coverage`, `_shadow.splat_weight`): the same image up to the order of the float additions.
A pixel outside a particle's disc has kernel 0 and adds nothing, so the tile's other pixels
cost time but not accuracy. The budget (`TileSplatBudget`: pair and item slots) is static;
it is measured over the frames to be drawn (`measure`), as the rasteriser's tile budget is.
A budget too small for a frame drops that frame's last pairs: measure with the frames drawn,
and where the frames drawn are only close to those measured (the frame loop's), have
`tile_sums` say whether each fit (`with_overflow`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._camera import View, focal_px, lead, pixel_slopes
from ._raster import first_of_keys, slot_owners, sorted_box_pairs, tile_grid
from ._shadow import per_fragment, shadow_point
from ._splat import kernel, screen_centres, soft_particle
from ._stored_jit import stored_jit

#: tile side (pixels), candidates per work item, work items per scan step
TILE = 8
CHUNK = 32
BATCH = 2048


class TileSplatBudget(NamedTuple):
    """Static sizes of one compiled tile splat: pairs, slots for the (tile, particle) pairs
    of a frame; items, slots for its work items; tile, chunk, batch as above; one_scatter,
    the coverage and lit sums added into the tiles by one scatter (`Layout.tile_one_scatter`)."""
    pairs: int
    items: int
    tile: int = TILE
    chunk: int = CHUNK
    batch: int = BATCH
    one_scatter: bool = False


def _boxes(view: View, width: int, height: int, pos, radius, fade, tile: int):
    """Per particle [M]: view-space x, y and depth z (1 where not visible), visibility, and
    the inclusive tile range (tx0, tx1, ty0, ty1) of the pixel centres within its disc
    (one pixel of margin), with `live` (visible, fade > 0, on screen)."""
    xv, yv, zs, visible, cx, cy = screen_centres(view, width, height, pos)
    rho = radius * focal_px(view, height) / zs          # the disc's radius in pixels
    lo_c = jnp.clip(jnp.ceil(cx - rho - 1.5), -1.0, width + 1.0).astype(jnp.int32)
    hi_c = jnp.clip(jnp.floor(cx + rho + 0.5), -1.0, width + 1.0).astype(jnp.int32)
    lo_r = jnp.clip(jnp.ceil(cy - rho - 1.5), -1.0, height + 1.0).astype(jnp.int32)
    hi_r = jnp.clip(jnp.floor(cy + rho + 0.5), -1.0, height + 1.0).astype(jnp.int32)
    c0, c1 = jnp.maximum(lo_c, 0), jnp.minimum(hi_c, width - 1)
    r0, r1 = jnp.maximum(lo_r, 0), jnp.minimum(hi_r, height - 1)
    live = visible & (fade > 0) & (c0 <= c1) & (r0 <= r1)
    return (xv, yv, zs, visible), (c0 // tile, c1 // tile, r0 // tile, r1 // tile, live)


def _disc_meets_tile(view: View, width: int, height: int, tile: int, xv, yv, zs, radius):
    """keep(particle, tile x, tile y) -> bool [S] for `sorted_box_pairs`: whether the
    particle's disc can reach a pixel centre of the tile, for xv, yv, zs [M] (`_boxes`) and
    radius [M]. A fragment's kernel is > 0 only where q = (z s - (x, y)) / r, s the pixel's
    ray slopes, has |q| < 1, so the test is the distance from (x, y) to the nearest point of
    the tile's slope rectangle scaled by z, against r (1/1000 more, for float rounding): a
    box's corner tiles that the disc misses (about a fifth of a frame's pairs at 512^2)
    carry no fragment and are left out of the work items."""
    tx, ty = view.tan_half_fov * view.aspect, view.tan_half_fov

    def keep(owner, ix, iy):
        # the tile's first and last pixel centres on screen (the last tiles are partial)
        c0, r0 = ix * tile, iy * tile
        c1, r1 = jnp.minimum(c0 + tile - 1, width - 1), jnp.minimum(r0 + tile - 1, height - 1)
        c0, c1, r0, r1 = (a.astype(xv.dtype) for a in (c0, c1, r0, r1))
        z, x, y = zs[owner], xv[owner], yv[owner]
        (sx0, sy0), (sx1, sy1) = (pixel_slopes(c, r, width, height, tx, ty)
                                  for c, r in ((c0, r0), (c1, r1)))
        dx = jnp.clip(x, z * sx0, z * sx1) - x
        dy = jnp.clip(y, z * sy1, z * sy0) - y
        reach = radius[owner] * 1.001
        return dx * dx + dy * dy < reach * reach
    return keep


def _pair_counts(view, pos, radius, fade, width, height, tile):
    """(pairs, per-tile counts [NT]) of one frame."""
    ntx, nty = tile_grid(width, height, tile)
    _, (tx0, tx1, ty0, ty1, live) = _boxes(view, width, height, pos, radius, fade, tile)
    one = live.astype(jnp.int32)
    diff = jnp.zeros((nty + 1, ntx + 1), jnp.int32)
    diff = diff.at[ty0, tx0].add(one).at[ty0, tx1 + 1].add(-one)
    diff = diff.at[ty1 + 1, tx0].add(-one).at[ty1 + 1, tx1 + 1].add(one)
    counts = jnp.cumsum(jnp.cumsum(diff, axis=0), axis=1)[:nty, :ntx].reshape(-1)
    return jnp.sum(counts), counts


_pair_counts_jit = stored_jit(_pair_counts, static_argnames=("width", "height", "tile"),
                              one_shot=True)


def measure(frames, width: int, height: int, *, tile: int = TILE, chunk: int = CHUNK,
            batch: int = BATCH, one_scatter: bool = False) -> TileSplatBudget:
    """The budget that holds every frame of `frames`, an iterable of (view, pos [M, 3],
    radius [M], fade [M]): the most pairs and work items of any one frame (counted over the
    particles' whole boxes: the pairs are enumerated so before the corner-tile cut, and the
    items the cut leaves are fewer, about a fifth at 512^2), with 1/64 more
    (the frame loop's particles are these to float rounding, which can move a box's edge
    across a tile's), rounded up (pairs to 1024, items to a whole batch). Host side."""
    most_pairs, most_items = 1, 1
    for view, pos, radius, fade in frames:
        n, counts = jax.device_get(_pair_counts_jit(view, pos, radius, fade, width=width,
                                                    height=height, tile=tile))
        most_pairs = max(most_pairs, int(n))
        most_items = max(most_items, int(np.sum(-(-np.asarray(counts) // chunk))))
    most_pairs += most_pairs // 64 + 1
    most_items += most_items // 64 + 1
    batch = min(int(batch), -(-most_items // 64) * 64)
    return TileSplatBudget(-(-most_pairs // 1024) * 1024, -(-most_items // batch) * batch,
                           tile, chunk, batch, one_scatter)


def _work_items(key, part, nt: int, m: int, chunk: int, items: int):
    """Work items [items]: the tile of each (NT for unused slots) and its chunk of
    candidates [items, chunk] (M for an empty candidate)."""
    first = first_of_keys(key, nt)
    count = first[1:] - first[:-1]
    # each item's tile and its place among the tile's items
    owner, j, used = slot_owners((count + chunk - 1) // chunk, items)
    at = first[owner][:, None] + j[:, None] * chunk + jnp.arange(chunk, dtype=jnp.int32)[None, :]
    ok = used[:, None] & (at < first[owner + 1][:, None])
    cand = jnp.where(ok, part[jnp.minimum(at, part.shape[0] - 1)], m)
    # the items the tiles' lists need (right whenever the pairs fit their slots)
    need = jnp.sum((count + chunk - 1) // chunk)
    return jnp.where(used, owner, nt), cand, need


def tile_sums(view: View, width: int, height: int, budget: TileSplatBudget, pos, radius,
              fade, depth, fade_distance, at_points=None, mode: str = "pixel", beta=None,
              with_overflow: bool = False):
    """The smoke's coverage sum [H, W], Sum kappa f phi over particles and fragments, and
    with at_points (world points [..., 3] -> the lit side [...], `_falloff.lit_and_falloff`)
    also the lit sum [H, W], Sum kappa f phi w, with w looked up where `mode` says
    (`_shadow.splat_weight`): `(cov, lit)`. pos [M, 3], radius [M], fade [M] (padding
    particles with fade 0 are never binned), depth [H, W] the opaque scene's view depth.
    with_overflow: return `(sums, bits)`, bits int32 [] 1 where the frame's (tile,
    particle) pairs outgrew budget.pairs, | 2 where its work items outgrew budget.items
    (the sums then lack the rest); 0 when the budget held the frame."""
    dtype = pos.dtype
    tile, chunk, batch = budget.tile, budget.chunk, budget.batch
    ntx, nty = tile_grid(width, height, tile)
    nt, npx = ntx * nty, tile * tile
    b = binned(view, width, height, budget, pos, radius, fade)
    item_tile, cand = b.item_tile, b.cand
    p_x, p_y, p_z, p_r, p_f = b.x, b.y, b.z, b.radius, b.fade
    p_c = pad_empty(pos, 0.0)
    if at_points is not None and not per_fragment(mode):
        p_w = pad_empty(at_points(pos), 0.0)      # "center": once per particle

    # per tile pixel [NT + 1, P]: the ray's lateral slopes, the scene's depth, on screen
    cols = (jnp.arange(ntx, dtype=jnp.int32) * tile)[None, :, None, None] + \
        jnp.arange(tile, dtype=jnp.int32)[None, None, None, :]
    rows = (jnp.arange(nty, dtype=jnp.int32) * tile)[:, None, None, None] + \
        jnp.arange(tile, dtype=jnp.int32)[None, None, :, None]
    cols = jnp.broadcast_to(cols, (nty, ntx, tile, tile)).reshape(nt, npx)
    rows = jnp.broadcast_to(rows, (nty, ntx, tile, tile)).reshape(nt, npx)
    on = (cols < width) & (rows < height)
    tx = view.tan_half_fov * view.aspect
    ty = view.tan_half_fov
    sx, sy = pixel_slopes(cols.astype(dtype), rows.astype(dtype), width, height, tx, ty)
    zscene = to_tiles(depth, tile)
    t_sx, t_sy = pad_empty(sx, 0.0), pad_empty(sy, 0.0)
    t_z, t_on = pad_empty(zscene, 0.0), pad_empty(on, False)

    with_lit = at_points is not None
    steps = budget.items // batch

    def body(acc, xs):
        it, cd = xs                                           # [b], [b, C]
        zz = p_z[cd][..., None]                               # [b, C, 1]
        ssx, ssy = t_sx[it][:, None, :], t_sy[it][:, None, :]  # [b, 1, P]
        qx = (zz * ssx - p_x[cd][..., None]) / p_r[cd][..., None]
        qy = (zz * ssy - p_y[cd][..., None]) / p_r[cd][..., None]
        kap = jnp.where(t_on[it][:, None, :], kernel(qx * qx + qy * qy), 0.0)
        phi = soft_particle(t_z[it][:, None, :], zz, fade_distance)
        cov = kap * p_f[cd][..., None] * phi                  # [b, C, P]
        out = [cov]
        if with_lit:
            if per_fragment(mode):
                world = (lead(view.eye, 4) + zz[..., None] * (
                    lead(view.forward, 4) + ssx[..., None] * lead(view.right, 4)
                    + ssy[..., None] * lead(view.up, 4)))      # [b, C, P, 3]
                b_, c_ = cd.shape
                pt = shadow_point(world.reshape(b_ * c_, npx, 1, 3),
                                  p_c[cd].reshape(b_ * c_, 3), mode, beta)
                w = at_points(pt).reshape(b_, c_, npx)
            else:
                w = p_w[cd][..., None]
            out.append(cov * w)
        if budget.one_scatter:
            both = jnp.sum(jnp.stack(out, axis=-1), axis=1)   # [b, P, k]
            return (acc[0].at[it].add(both, mode="drop"),), None
        return tuple(a.at[it].add(jnp.sum(o, axis=1), mode="drop")
                     for a, o in zip(acc, out)), None

    k = 2 if with_lit else 1
    init = (jnp.zeros((nt, npx, k), dtype),) if budget.one_scatter else \
        tuple(jnp.zeros((nt, npx), dtype) for _ in range(k))
    acc, _ = lax.scan(body, init, (item_tile.reshape(steps, batch),
                                   cand.reshape(steps, batch, chunk)))
    if budget.one_scatter:
        acc = tuple(acc[0][..., j] for j in range(k))

    out = tuple(untile(a, width, height, tile) for a in acc)
    out = out if with_lit else out[0]
    return (out, b.overflow) if with_overflow else out


def untile(v, width: int, height: int, tile: int):
    """Per-tile pixels [NT, t^2] (tiles row-major, pixels row-major within a tile) -> the
    image [H, W] they cover."""
    ntx, nty = tile_grid(width, height, tile)
    v = v.reshape(nty, ntx, tile, tile).transpose(0, 2, 1, 3).reshape(nty * tile, ntx * tile)
    return v[:height, :width]


def to_tiles(image, tile: int):
    """`untile`'s inverse: the image [H, W] as per-tile pixels [NT, t^2], pixels past the
    image's edge (in its partial tiles) 0."""
    height, width = image.shape
    ntx, nty = tile_grid(width, height, tile)
    v = jnp.pad(image, ((0, nty * tile - height), (0, ntx * tile - width)))
    return v.reshape(nty, tile, ntx, tile).transpose(0, 2, 1, 3).reshape(ntx * nty,
                                                                          tile * tile)


def pad_empty(a, v):
    """a [M, ...] with one more row of v (index M, the empty candidate)."""
    return jnp.concatenate([a, jnp.full((1,) + a.shape[1:], v, a.dtype)])


class Binned(NamedTuple):
    """A frame's particles binned to its tiles: item_tile int32 [items] (NT for an unused
    slot), cand int32 [items, chunk] (M for an empty candidate); per particle with the empty
    candidate's row M appended [M + 1]: view-space x, y, depth z (1 where not visible),
    radius (1 where not visible), fade (0 where not visible, and for row M); overflow int32
    [] the `tile_sums` overflow bits."""
    item_tile: jax.Array
    cand: jax.Array
    x: jax.Array
    y: jax.Array
    z: jax.Array
    radius: jax.Array
    fade: jax.Array
    overflow: jax.Array


def binned(view: View, width: int, height: int, budget: TileSplatBudget, pos, radius,
           fade) -> Binned:
    """Steps 1-2 of the module docstring for pos [M, 3], radius [M], fade [M]: what both
    the scan (`tile_sums`) and the GPU kernel (`_tile_splat_gpu`) sum over."""
    ntx, nty = tile_grid(width, height, budget.tile)
    m = pos.shape[0]
    (xv, yv, zs, visible), boxes = _boxes(view, width, height, pos, radius, fade, budget.tile)
    meets = _disc_meets_tile(view, width, height, budget.tile, xv, yv, zs, radius)
    key, part = sorted_box_pairs(*boxes, ntx, nty, budget.pairs, keep=meets)
    item_tile, cand, items_needed = _work_items(key, part, ntx * nty, m, budget.chunk,
                                                budget.items)
    tx0, tx1, ty0, ty1, live = boxes
    pairs_needed = jnp.sum(jnp.where(live, (tx1 - tx0 + 1) * (ty1 - ty0 + 1), 0))
    bits = jnp.where(pairs_needed > budget.pairs, 1, 0) | \
        jnp.where(items_needed > budget.items, 2, 0)
    return Binned(item_tile, cand, pad_empty(xv, 0.0), pad_empty(yv, 0.0), pad_empty(zs, 1.0),
                  pad_empty(jnp.where(visible, radius, 1.0), 1.0),
                  pad_empty(jnp.where(visible, fade, 0.0), 0.0), bits.astype(jnp.int32))
