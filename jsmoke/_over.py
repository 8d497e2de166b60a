"""Over blending, `[smoke] blend = "over"` (MODEL.md 8.1, beyond the thesis): smoke that
absorbs what lies behind it.

A fragment f of optical depth tau_f = density * kappa f phi (the additive rung's alpha) has
opacity alpha_f = 1 - exp(-tau_f) and colour c_f = rho_s (A_s + g I_L lit_f) (g the lit
gain, I_L times F with falloff on, MODEL.md 8.2-8.3). Billboards face
the camera, so a particle has one view depth and sorting the particles by view depth orders
every pixel's fragments. With P_f the sum of kappa f phi over the fragments in front of f at
its pixel,

    T_f = exp(-density P_f),   T = exp(-density * sum_f kappa f phi)
    C   = sum_f T_f alpha_f c_f + T * C_mesh_or_background
        = rho_s (A_s (1 - T) + g I_L sum_f T_f alpha_f lit_f) + T * C_mesh_or_background

(the ambient sum telescopes). Nothing in P_f, kappa f phi or the lit-side inputs (shadow
taps, depth margins) depends on a fitted parameter, so `build` computes them once per frame
(`prepare`): the fragments sorted by (pixel, particle depth rank), P_f their exclusive sums
per pixel run. A solver step then evaluates two exponentials and the soft weight per
fragment and one sum (`lit_sum`, with a JVP that gives d/d density and d/d softness as two
more images of the same pass). The sum follows the execution layout as `_fragcache`'s
does: slabs on a CPU, run sums before the scatter on a GPU, else a plain sorted scatter.
Without a shadow caster lit = 1 and the whole layer is a function of the coverage image:
nothing is built. Over the cache budget, `build` runs inside `render` (the same values).

Ties in view depth: the particle of lower index in the system is in front (both back ends).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _fragcache, _oit_weight
from ._camera import lead, to_view_space
from ._falloff import factor_on, falloff, lit_and_falloff, target_of
from ._shadow import (
    one_sided_margin,
    per_fragment,
    shadow_point,
    shadow_taps,
    soft_step_and_slope,
    splat_weight,
    tap_sum,
)
from ._splat import coverage, patches, window_patches
from ._stored_jit import stored_jit


class OverCache(NamedTuple):
    """C live fragments, sorted by pixel and, within a pixel, front to back (padded to a
    static capacity with index = H*W, cov 0).

    index [C] int32 flat pixel; cov [C] kappa f phi; front [C] P_f, the sum of cov over the
    fragments in front of f at its pixel (0 for the frontmost). pixel mode: taps [C, 4]
    bilinear weights b_i, margin [C, 4] z_i + bias - z_w (scene units), inside [C] bool (in
    the light's frustum; lit = 1 outside); particle None (blend mode likewise, at w_beta).
    center mode: particle [C] int32 slot, and taps, margin [M, 4], inside [M] of each
    particle's centre.

    Slab layout (`Layout.lit_sum == "slabs"`, as `_fragcache`'s): index [S] the pixel of
    each slab, and every per-fragment field [S, L, ...]: a pixel's fragments, in order,
    padded to a multiple of L with cov 0, so that a slab's sum is a plain reduction and the
    scatter gets one value a slab.

    falloff [C] (slabs: [S, L]): F of each fragment (`_falloff`; at w in pixel mode, at its
    particle's centre in center mode) when `[light] falloff` is on, else None. Without a
    shadow caster (a cache built for falloff alone) taps and margin are 0 and inside False:
    lit = 1.

    blend = wboit (`_wboit`, MODEL.md 8.6) caches the same fragments sorted by pixel alone
    (no depth order within a pixel), with front None and depth_weight [C] (slabs: [S, L])
    the weight function's depth factor g(z_p) of each fragment's particle."""
    index: jax.Array
    cov: jax.Array
    front: jax.Array
    taps: jax.Array
    margin: jax.Array
    inside: jax.Array
    particle: jax.Array | None = None
    falloff: jax.Array | None = None
    depth_weight: jax.Array | None = None


def depth_rank(view, pos, order):
    """rank [M] int32 of each particle slot in front-to-back order: by view depth, ties by
    the particle's index in the system (`order`, lower in front); padding (order -1) last."""
    _, _, z = to_view_space(view, pos)
    real = order >= 0
    z = jnp.where(real, z, jnp.inf)
    idx = jnp.where(real, order, jnp.iinfo(jnp.int32).max)
    perm = jnp.lexsort((idx, z))                  # the last key is the primary one
    return jnp.zeros_like(perm).at[perm].set(jnp.arange(perm.shape[0], dtype=perm.dtype))


def exclusive_run_sums(values, index):
    """For values [C] sorted so that equal `index` are adjacent: the sum of the earlier
    values of the same run, [C] (0 for a run's first). A segmented scan, so its rounding is
    that of the run's own sum, not of the whole array's prefix."""
    start = jnp.concatenate([jnp.ones(1, bool), index[1:] != index[:-1]])
    prev = jnp.concatenate([jnp.zeros(1, values.dtype), values[:-1]])
    shifted = jnp.where(start, 0.0, prev)

    def op(a, b):
        (va, sa), (vb, sb) = a, b
        return jnp.where(sb, vb, va + vb), sa | sb

    return jax.lax.associative_scan(op, (shifted, start))[0]


def _no_taps(shape, dtype):
    """(weights, margins [..., 4], inside [...]) of points no occluder can shade: lit = 1."""
    zero = jnp.zeros(shape + (4,), dtype)
    return zero, zero, jnp.zeros(shape, bool)


def _fragments(view, light_view, shadow_map, bias, width, height, buckets, pos, radius, fade,
               depth, fade_distance, mode, target=None, beta=None):
    """All patch fragments, flat: (index, cov, particle slot, taps4, margin4, inside, F)
    (F None without a `target`; taps4, margin4, inside None in center mode). Pixel mode
    looks up at w, blend mode at w_beta (`_shadow.shadow_point`, beta its static β)."""
    idx, cov, part, b4, m4, ins, fall = [], [], [], [], [], [], []
    start = 0
    for bound, cap in buckets:
        sl = slice(start, start + cap)
        pt = patches(view, width, height, bound, pos[sl], radius[sl])
        c = coverage(pt, fade[sl], depth, fade_distance)
        idx.append(pt.index.reshape(-1))
        cov.append(c.reshape(-1))
        part.append(jnp.broadcast_to(jnp.arange(start, start + cap, dtype=jnp.int32)
                                     [:, None, None], c.shape).reshape(-1))
        x = shadow_point(pt.world, pos[sl], mode, beta) if per_fragment(mode) else None
        if x is not None and shadow_map is None:
            b, m, i = _no_taps(c.shape, c.dtype)
            b4.append(b.reshape(-1, 4))
            m4.append(m.reshape(-1, 4))
            ins.append(i.reshape(-1))
        elif x is not None:
            t = shadow_taps(light_view, shadow_map, x)
            b4.append(t.weights.reshape(-1, 4))
            m4.append((t.depths + bias - t.z[..., None]).reshape(-1, 4))
            ins.append(t.inside.reshape(-1))
        if x is not None and target is not None:
            fall.append(falloff(x, light_view.eye, target).reshape(-1))
        start += cap
    cat = lambda xs: jnp.concatenate(xs) if xs else None
    if mode == "center" and target is not None:
        fall = [falloff(pos, light_view.eye, target)[cat(part)]]
    return cat(idx), cat(cov), cat(part), cat(b4), cat(m4), cat(ins), cat(fall)


def build(view, light_view, shadow_map, bias, width, height, buckets, pos, radius, fade, order,
          depth, fade_distance, mode, capacity, target=None, one_sided=False,
          blend="over", beta=None) -> OverCache:
    """The depth-sorted fragments of one frame (see OverCache), `capacity` slots. shadow_map
    None: nothing casts a shadow (lit = 1); target: the light's target [3] when falloff is
    on; one_sided: the one-sided soft weight (clamped margins, doubled tap weights, as
    `_shadow.one_sided_margin`); blend "wboit": sorted by pixel only, with each fragment's
    depth weight in place of what lies in front of it; beta: `render.shadow_blend` in blend
    mode (stored as pixel mode, at w_beta)."""
    idx, cov, part, b4, m4, ins, fall = _fragments(view, light_view, shadow_map, bias, width,
                                                   height, buckets, pos, radius, fade, depth,
                                                   fade_distance, mode, target, beta)
    if one_sided and per_fragment(mode) and shadow_map is not None:
        m4, gain = one_sided_margin(m4)
        b4 = gain * b4
    hw = width * height
    live = cov > 0
    key = jnp.where(live, idx, hw)
    if blend == "over":
        rank = depth_rank(view, pos, order)
        perm = jnp.lexsort((rank[part], key))[:capacity]
    else:   # order-independent: grouped by pixel only, for the sums' layouts
        perm = jnp.argsort(key, stable=True)[:capacity]
    keep = live[perm]
    index = jnp.where(keep, idx[perm], hw)
    c = jnp.where(keep, cov[perm], 0.0)
    front, dw = None, None
    if blend == "over":
        front = exclusive_run_sums(c, index)
    else:
        dw = jnp.where(keep, _oit_weight.particle_depth_weight(view, pos)[part[perm]], 0.0)
    f = None if fall is None else jnp.where(keep, fall[perm], 0.0)
    if per_fragment(mode):
        return OverCache(index, c, front, jnp.where(keep[:, None], b4[perm], 0.0),
                         jnp.where(keep[:, None], m4[perm], 0.0), keep & ins[perm],
                         falloff=f, depth_weight=dw)
    if shadow_map is None:
        taps, margin, inside = _no_taps(pos.shape[:1], pos.dtype)
    else:
        t = shadow_taps(light_view, shadow_map, pos)
        taps, margin, inside = t.weights, t.depths + bias - t.z[:, None], t.inside
        if one_sided:
            margin, gain = one_sided_margin(margin)
            taps = gain * taps
    return OverCache(index, c, front, taps, margin, inside, part[perm], f, dw)


#: Groups of the depth-ordered scan (`scan_lit_sum`): G groups make a scan of T / G steps
#: (T tiles) over two [G, H*W + 1] images (held as the two halves of one array). For
#: 15,552 particles at 256^2 (T = 113k) on a 2-core CPU, G = 64 took 1.24 s, 128 1.66 s
#: and 255 1.93 s: more groups mean fewer steps but images that leave the caches (255
#: groups: 67 MB each), and more to add up.
SCAN_GROUPS = 64


def scan_groups(count: int) -> int:
    """G, the groups `scan_lit_sum` splits `count` tiles into (SCAN_GROUPS, never more
    than there are tiles)."""
    return max(1, min(count, SCAN_GROUPS))


def scan_items(buckets: tuple):
    """The tiles the scan draws (`scan_lit_sum`), from the footprint classes ((B, capacity),
    ...): t, the smallest class's B, is the tile size; a particle of class B is drawn as
    ceil(B / t)^2 tiles of t x t covering its B x B patch. Returns (t, slot [T], bound [T],
    du [T], dv [T]) as numpy int32: each tile's particle slot, its class's B, and its offset
    in the patch (pixels)."""
    t = min(b for b, _ in buckets)
    slot, bound, du, dv = [], [], [], []
    start = 0
    for b, cap in buckets:
        s = -(-b // t)
        u, v = np.meshgrid(np.arange(s) * t, np.arange(s) * t, indexing="xy")
        slot.append(np.repeat(np.arange(start, start + cap), s * s))
        bound.append(np.full(cap * s * s, b))
        du.append(np.tile(u.reshape(-1), cap))
        dv.append(np.tile(v.reshape(-1), cap))
        start += cap
    cat = lambda xs: np.concatenate(xs).astype(np.int32)
    return t, cat(slot), cat(bound), cat(du), cat(dv)


def scan_lit_sum(view, light_view, shadow_map, bias, width, height, buckets, pos, radius, fade,
                 order, depth, fade_distance, mode, density, softness, target=None,
                 one_sided=False, beta=None, groups=None, with_coverage=False, lit_at=None):
    """sum over fragments of T_f alpha_f lit_f (times F with a `target`), [H, W]: what
    `lit_sum(build(...), density, softness, ...)` gives, without sorting the fragments.

    A frame drawn once (the frame loop, a render over the cache budget) paid for `build`'s
    sort of every patch pixel by (pixel, depth), each frame: 9.6 s of an 11 s loop frame of
    15,488 particles at 256^2 on a 2-core CPU. Here only the particles are sorted, front
    to back (ties by index, as `depth_rank`), each cut into t x t tiles of its patch
    (`scan_items`), and the tiles, in that order, split into G consecutive groups of n. A
    scan of n steps draws the j-th tile of every group at once into per-group images: R_g,
    the sum of kappa f phi drawn so far (P_f within the group is R_g at the fragment's
    pixel before its own is added: a particle's tiles are disjoint), and L_g, the sum of
    exp(-density P_f) alpha_f lit_f. The groups in front of g add E_g = sum_{h<g} R_h to
    P_f, a factor exp(-density E_g) common to the pixel's fragments of group g:

        lit = sum_g exp(-density E_g) L_g.

    The same sums as the sorted cache's, added in another order (float rounding apart).
    groups: G (default `scan_groups`). pos [M, 3], radius, fade, order [M] as prepared
    (in the classes' slots; padding slots: order -1, fade 0); density, softness: scalars
    (traced). with_coverage: return (sum of kappa f phi [H, W], lit), the coverage being
    sum_g R_g (the frame loop then splats nothing else). lit_at: the lit side as a function
    of world points [..., 3] -> [...] (the opacity rung's F lit S, `_opacity.direct_lit_at`),
    in place of the shadow map's soft weight times F."""
    hw = width * height
    m = pos.shape[0]
    tile, slot, bound, du, dv = scan_items(buckets)
    items = slot.shape[0]
    g = scan_groups(items) if groups is None else int(groups)
    n = -(-items // g)
    # the tiles front to back: particles by depth rank, a particle's tiles together
    rank = depth_rank(view, pos, order)
    by_rank = jnp.argsort(rank[slot], stable=True)
    pad = g * n - items        # padding tiles: one invisible slot (at the eye, fade 0)
    take = lambda a, fill: jnp.concatenate([jnp.asarray(a)[by_rank],
                                            jnp.full(pad, fill, jnp.int32)]).reshape(g, n).T
    steps = (take(slot, m), take(bound, tile), take(du, 0), take(dv, 0))
    pos = jnp.concatenate([pos, view.eye[None].astype(pos.dtype)])
    radius = jnp.concatenate([radius, jnp.ones(1, radius.dtype)])
    fade = jnp.concatenate([fade, jnp.zeros(1, fade.dtype)])
    if lit_at is None:
        lit_at = lit_and_falloff(light_view, shadow_map, bias, softness, one_sided, target)
    weight = splat_weight(lit_at, pos, mode, beta)
    base = (jnp.arange(g, dtype=jnp.int32) * (hw + 1))[:, None, None]
    dtype = jnp.result_type(pos.dtype, density, softness)
    size = g * (hw + 1)

    def step(acc, xs):
        sel, b, u, v = xs
        pt = window_patches(view, width, height, b, pos[sel], radius[sel], u, v, tile)
        c = coverage(pt, fade[sel], depth, fade_distance).astype(dtype)
        lit = jnp.broadcast_to(weight(pt, sel), c.shape).reshape(-1)   # center mode: [G, 1, 1]
        c = c.reshape(-1)
        at = (base + pt.index).reshape(-1)        # index H*W: each group's spare slot
        front = acc[at]
        w = jnp.exp(-density * front) * -jnp.expm1(-density * c) * lit.astype(dtype)
        # R (first half) and L (second) in one array, updated by one scatter that needs the
        # gather's result: as two arrays, XLA copied both every step (1.5 ms each at 256^2)
        # to keep the gather's operand; joined on a last axis of 2, the join cost more
        # (a patch's off-screen pixels share the spare slot: not unique indices)
        return acc.at[jnp.concatenate([at, at + size])].add(jnp.concatenate([c, w])), None

    acc, _ = jax.lax.scan(step, jnp.zeros(2 * size, dtype), steps)
    run = acc[:size].reshape(g, hw + 1)[:, :hw]
    lsum = acc[size:].reshape(g, hw + 1)[:, :hw]
    ahead = jnp.concatenate([jnp.zeros((1, hw), dtype), jnp.cumsum(run, 0)[:-1]])
    lit = jnp.sum(jnp.exp(-density * ahead) * lsum, 0).reshape(height, width)
    return (jnp.sum(run, 0).reshape(height, width), lit) if with_coverage else lit


def frame_scan_lit_sum(params, frame, cfg, lit_at=None):
    """`scan_lit_sum` of a prepared item (a FrameData) at these parameters: the lit sum of
    a frame whose fragments are not stored. lit_at: as `scan_lit_sum`'s (the opacity
    rung's F lit S); else the frame's soft weight times F."""
    return scan_lit_sum(*build_args(frame, cfg), params.density, params.softness,
                        target=target_of(cfg), one_sided=cfg.soft_weight == "one_sided",
                        beta=cfg.shadow_blend, lit_at=lit_at)


def to_slabs(cache: OverCache, hw: int, size: int, slabs: int) -> OverCache:
    """The flat cache in slab layout (see OverCache): fragment j of a pixel whose run
    starts at `first` goes to slot j - first of the pixel's slabs (the order is kept)."""
    index = cache.index
    live = index < hw
    ci = jnp.minimum(index, hw - 1)
    cnt = jnp.zeros(hw, jnp.int32).at[index].add(1, mode="drop")
    first = jnp.cumsum(cnt) - cnt
    per = (cnt + size - 1) // size
    start = jnp.cumsum(per) - per
    rank = jnp.arange(index.shape[0], dtype=jnp.int32) - first[ci]
    dest = jnp.where(live, start[ci] * size + rank, slabs * size)   # padding: dropped
    put = lambda a: jnp.zeros((slabs * size,) + a.shape[1:], a.dtype).at[dest].set(
        a, mode="drop").reshape((slabs, size) + a.shape[1:])
    pixel = jnp.full(slabs, hw, jnp.int32).at[dest // size].set(index, mode="drop")
    opt = lambda a: None if a is None else put(a)
    f, dw = opt(cache.falloff), opt(cache.depth_weight)
    if cache.particle is None:      # pixel mode: the taps are the fragments'
        return OverCache(pixel, put(cache.cov), opt(cache.front), put(cache.taps),
                         put(cache.margin), put(cache.inside), falloff=f, depth_weight=dw)
    return cache._replace(index=pixel, cov=put(cache.cov), front=opt(cache.front),
                          particle=put(cache.particle), falloff=f, depth_weight=dw)


def build_slabs(*args, capacity, slab=None, target=None, one_sided=False,
                blend="over", beta=None) -> OverCache:
    """`build`, then the slab layout when `slab` = (L, S) is given."""
    cache = build(*args, capacity=capacity, target=target, one_sided=one_sided, blend=blend,
                  beta=beta)
    width, height = args[4], args[5]
    return cache if slab is None else to_slabs(cache, width * height, *slab)


build_jit = stored_jit(build_slabs, static_argnums=(4, 5, 6, 13), static_argnames=("capacity",
                       "slab", "one_sided", "blend", "beta"), keep=True)
# ... and its one-shot twin, for a prepare whose fragments are kept (`_fragcache.build_once`):
# the default scene's ladder at 128^2 on a 2-core CPU, its two over rungs' builds compile
# in 1.9-2.6 s instead of 3.9-4.4 s and run ~0.35 s instead of ~0.22 s (a later run reads
# the fragments back)
build_once_jit = build_jit.one_shot_twin()


def bytes_per_fragment(mode: str, falloff: bool = False) -> int:
    # index, cov, front (wboit: the depth weight); pixel mode: 4 taps, 4 margins, inside;
    # center mode: the particle; with falloff, F
    return 12 + (33 if per_fragment(mode) else 4) + (4 if falloff else 0)


def slab_bytes(mode: str, size: int, slabs: int, falloff: bool = False) -> int:
    """A slab-layout cache: a slot holds a fragment less its index; a slab its pixel."""
    return slabs * ((bytes_per_fragment(mode, falloff) - 4) * size + 4)


def build_args(fr, cfg) -> tuple:
    """The arguments of `build` for one prepared item (a FrameData)."""
    sm = fr.smoke
    return (fr.view, fr.light_view, fr.shadow_map, cfg.bias, cfg.width, cfg.height,
            cfg.buckets, sm.pos, sm.radius, sm.fade, sm.order, scene_depth(fr, cfg),
            cfg.soft_fade_distance, cfg.shadow_mode)


def scene_depth(fr, cfg, dtype=None):
    """The opaque scene's view depth [H, W]: the mesh's, or the camera's far without one (in
    dtype, default the particles')."""
    if fr.mesh is not None:
        return fr.mesh.depth
    return jnp.full((cfg.height, cfg.width), fr.view.far,
                    fr.smoke.pos.dtype if dtype is None else dtype)


def needs_fragments(cfg) -> bool:
    """Whether the over rung's lit sum needs the fragments: a shadow caster (lit varies) or
    the light's factor (F varies: falloff, a spot cone); else it is 1 - T, a function of
    the coverage image. The wboit rung always does: its weight sum is not a function of the
    coverage image (MODEL.md 8.6)."""
    return cfg.has_smoke and (cfg.blend == "wboit" or cfg.has_shadow or factor_on(cfg))


def with_over_fragments(items: list, cfg, budget_mb):
    """prepare's stage for blend = over or wboit: where the fragments are needed
    (`needs_fragments`), the fragment capacity (into cfg.over_capacity) and, when it fits
    the budget (MB or "auto", as the additive cache), each item's OverCache (cfg.cached).
    Returns (items, cfg)."""
    from dataclasses import replace

    if not needs_fragments(cfg):
        return items, cfg
    from ._prepare import ONE_SHOT_ITEMS  # (prepare imports this module)
    per_pixel, capacity = _fragcache.live_counts(items, cfg, len(items) <= ONE_SHOT_ITEMS,
                                                 lambda fr: scene_depth(fr, cfg))
    cfg = replace(cfg, over_capacity=capacity)
    slab = None
    target = target_of(cfg)
    nbytes = capacity * bytes_per_fragment(cfg.shadow_mode, target is not None)
    if cfg.layout.lit_sum == "slabs":
        slab = _fragcache.slab_size(per_pixel)   # (L, S)
        nbytes = slab_bytes(cfg.shadow_mode, *slab, falloff=target is not None)
    if len(items) * nbytes / 2**20 > _fragcache.budget_mb(budget_mb):
        return items, cfg
    build = build_once_jit if _fragcache.build_once(len(items), nbytes) else build_jit
    out = [fr._replace(smoke=fr.smoke._replace(over=build(
        *build_args(fr, cfg), capacity=capacity, slab=slab, target=target,
        one_sided=cfg.soft_weight == "one_sided", blend=cfg.blend, beta=cfg.shadow_blend)))
        for fr in items]
    return out, replace(cfg, cached=True)


# --- what a solver step evaluates ------------------------------------------------------------

def _lit(cache: OverCache, softness):
    """Per fragment lit_f (times F with falloff on) and its derivative in softness, [C]."""
    sig, dsig = soft_step_and_slope(cache.margin, softness)
    lit = jnp.where(cache.inside, tap_sum(cache.taps * sig), 1.0)
    dlit = jnp.where(cache.inside, tap_sum(cache.taps * dsig), 0.0)
    if cache.particle is not None:
        lit, dlit = lit[cache.particle], dlit[cache.particle]
    if cache.falloff is not None:     # I_L F: the lit term's irradiance at the fragment
        lit, dlit = lit * cache.falloff, dlit * cache.falloff
    return lit, dlit


def _weights(cache: OverCache, density):
    """T_f alpha_f = exp(-density P_f) (1 - exp(-density cov_f)) and its derivative in
    density, [C] each."""
    t = jnp.exp(-density * cache.front)
    a = -jnp.expm1(-density * cache.cov)
    return t * a, t * (cache.cov * (1.0 - a) - cache.front * a)


def _scatter(values, index, width, height, layout):
    """Sum fragments [C, k] (sorted by pixel; or slabs [S, L, k], summed over L first) into
    [H, W, k]; index H*W is dropped."""
    hw = width * height
    if values.ndim == 3:
        values = jnp.sum(values, 1)
    if layout.scatter_runs and values.shape[0] % _fragcache.CHUNK == 0:
        runs = [_fragcache.run_sums(values[:, j], index, hw) for j in range(values.shape[1])]
        values = jnp.stack([v for v, _ in runs], 1)
        index = runs[0][1]
    out = jnp.zeros((hw,) + values.shape[1:], values.dtype)
    out = out.at[index].add(values, mode="drop", indices_are_sorted=True)
    return out.reshape((height, width) + values.shape[1:])


@partial(jax.custom_jvp, nondiff_argnums=(3, 4, 5))
def _lit_sum(density, softness, cache, width, height, layout):
    w, _ = _weights(cache, density)
    lit, _ = _lit(cache, softness)
    return _scatter((w * lit)[..., None], cache.index, width, height, layout)[..., 0]


@_lit_sum.defjvp
def _lit_sum_jvp(width, height, layout, primals, tangents):
    # Only density and softness reach the sum (the cache is a constant of the frame): the
    # tangent is two derivative images of one pass, however many tangents a jacfwd pushes.
    density, softness, cache = primals
    w, dw = _weights(cache, density)
    lit, dlit = _lit(cache, softness)
    out = _scatter(jnp.stack([w * lit, dw * lit, w * dlit], -1), cache.index, width, height,
                   layout)
    return out[..., 0], out[..., 1] * tangents[0] + out[..., 2] * tangents[1]


def lit_sum(cache: OverCache, density, softness, width, height, layout):
    """sum over fragments of T_f alpha_f lit_f, [H, W]. Differentiable in density and
    softness (by a custom JVP; the cache's arrays are constants of the frame)."""
    return _lit_sum(density, softness, cache, width, height, layout)


def transmittance(params, frame):
    """T = exp(-density * sum_f kappa f phi) [H, W]: what the smoke lets through of the
    mesh or background behind it."""
    return jnp.exp(-params.density * frame.smoke.coverage_sum)


def smoke_layer(params, frame, cfg):
    """The smoke alone over a black background, sum_f T_f alpha_f c_f, [H, W, 3] linear RGB:
    rho_s (A_s (1 - T) + g I_L sum_f T_f alpha_f F_f lit_f) (F = 1 without falloff)."""
    sm = frame.smoke
    opacity = -jnp.expm1(-params.density * sm.coverage_sum)        # 1 - T
    if needs_fragments(cfg) and sm.lit_sum is not None:
        lit = sm.lit_sum        # drawn with the coverage, at these parameters (`_loop`)
    elif needs_fragments(cfg) and sm.over is None and cfg.layout.over_order == "scan":
        # nothing cached (the frame loop, a render over the budget): drawn in depth order
        lit = frame_scan_lit_sum(params, frame, cfg)
    elif needs_fragments(cfg):
        cache = sm.over
        if cache is None:       # over the budget: sorted here, every call (same values)
            cache = build(*build_args(frame, cfg), capacity=cfg.over_capacity,
                          target=target_of(cfg), one_sided=cfg.soft_weight == "one_sided",
                          beta=cfg.shadow_blend)
        lit = lit_sum(cache, params.density, params.softness, cfg.width, cfg.height,
                      cfg.layout)
    else:
        lit = opacity           # nothing casts a shadow, no falloff: lit = 1
    albedo = jnp.asarray(cfg.smoke_albedo, opacity.dtype)
    light = params.smoke_ambient * opacity[..., None] \
        + lead(params.lit_gain * frame.light_intensity, 3) * lit[..., None]
    return lead(albedo, 3) * light


def composite(params, frame, cfg, behind):
    """The frame: the smoke over `behind` [H, W, 3] (mesh or background)."""
    return smoke_layer(params, frame, cfg) + behind * transmittance(params, frame)[..., None]
