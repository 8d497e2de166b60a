"""The smoke's fragments, cached: everything of the external shadow that the fit does not
change, computed once per frame so that a solver step only evaluates sigmoids and one sum.

For a fragment, lit = sum_i b_i sigma((z_i + bias - z_w) / softness): the bilinear weights
b_i, the stored depths z_i and the fragment's light depth z_w do not depend on any fitted
parameter, nor does its coverage kappa f phi. So `build` keeps, for every fragment that can
contribute (coverage > 0; the square patches are mostly empty corners and padding), its
pixel and, in `pixel` mode, (cov * b_i, z_i + bias - z_w) for the 4 taps; fragments outside
the light's frustum (lit = 1) go into a fixed image instead. In `center` mode each particle
keeps its 4 taps and each fragment its coverage and particle. `blend` mode is stored as
`pixel` mode, its taps and z_w taken at the fragment's shadow point w_beta instead of w.

Fragments are sorted by pixel, which the sum exploits, as the execution layout says
(`_frame.Layout.lit_sum`): "kernel", one Pallas kernel sums each pixel's run of fragments
in registers (`_litsum_gpu`); "slabs", each pixel's fragments are padded into slabs (see
`slab_size`) that a vectorised reduction sums before the scatter; "scatter", one
scatter-add a fragment. This trades memory (36 bytes a live fragment in pixel mode, ~32 in slabs, 12
in center mode) for the projection and the 4 gathers per fragment per step; `prepare` uses
it when the estimate fits `render.fragment_cache_mb`.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._falloff import falloff
from ._shadow import (
    SOFTNESS_FLOOR,
    one_sided_margin,
    per_fragment,
    shadow_point,
    shadow_taps,
    soft_step_and_slope,
    tap_sum,
)
from ._splat import SPLAT_CHUNK_PIXELS, coverage, patches, splat_sum
from ._stored_jit import can_keep, stored_jit


class FragmentCache(NamedTuple):
    """C live fragments (padded to a static capacity with index = H*W, weight 0).

    index [C] int32 flat pixel, sorted. pixel (and blend) mode: weight [C, 4] cov*b_i
    (cov*F*b_i with falloff on), margin [C, 4] z_i + bias - z_w (scene units); particle,
    taps, inside None.
    center mode: weight [C] cov (cov*F of the particle's centre with falloff on); particle
    [C] int32; margin [M, 4], taps [M, 4] b_i and inside [M] bool per particle (a particle
    outside the light's frustum is lit).

    Slab layout (pixel mode with `Layout.lit_sum == "slabs"`, see `slab_size`): index [S]
    the pixel of each slab, weight and margin [S, L, 4]: each pixel's fragments padded to a
    multiple of L (weight 0), so the sum over a slab is a plain reduction and the scatter
    gets one value a slab."""
    index: jax.Array
    weight: jax.Array
    margin: jax.Array
    particle: jax.Array | None = None
    taps: jax.Array | None = None
    inside: jax.Array | None = None


def budget_mb(setting) -> float:
    """`render.fragment_cache_mb`: a number, or "auto": a quarter of the device's memory on
    an accelerator (an H100 holds the default scene's 65k particles at 512^2 that way), 1 GiB
    on a CPU (host memory is shared with everything else)."""
    if setting != "auto":
        return float(setting)
    dev = jax.devices()[0]
    if dev.platform != "cpu":
        stats = dev.memory_stats() or {}
        limit = stats.get("bytes_limit")
        if limit:
            return 0.25 * limit / 2**20
    return 1024.0


def bytes_per_fragment(mode: str) -> int:
    return 4 + (32 if per_fragment(mode) else 8)


def slab_bytes(size: int, slabs: int) -> int:
    """Bytes of a slab-layout cache: 32 a slot (4 weights, 4 margins), 4 a slab (its pixel);
    no per-fragment index, so usually less than the flat layout's 36 a fragment."""
    return slabs * (32 * size + 4)


# XLA:CPU runs a scatter as a serial loop, one element at a time, while a reduction over a
# contiguous slab vectorises: summing each pixel's fragments in slabs of L before the
# scatter halves the lit sum on a CPU (docs/bench/HISTORY.md). The cost model: slots read +
# SLAB_SCATTER_COST per slab scattered.
SLAB_SIZES = (4, 8, 16, 32, 64)
SLAB_SCATTER_COST = 4


def slab_size(pixel_counts) -> tuple[int, int]:
    """(L, slabs) for a list of per-pixel live-fragment counts [H*W] (one per prepared item,
    host side): the L of SLAB_SIZES that minimises slots + SLAB_SCATTER_COST * slabs for the
    worst item, and the slab capacity that every item fits."""
    best = None
    for size in SLAB_SIZES:
        slabs = max(int(np.sum(-(-np.asarray(c) // size))) for c in pixel_counts)
        cost = slabs * (size + SLAB_SCATTER_COST)
        if best is None or cost < best[0]:
            best = (cost, size, slabs)
    return best[1], max(best[2], 1)


def _fragments(view, light_view, shadow_map, bias, width, height, buckets, pos, radius, fade,
               depth, fade_distance, mode, target=None, beta=None):
    """All patch fragments, flat: (index, cov, weight4, margin4, particle, outside). With
    the light's `target` (falloff on), pixel mode's weight4 and outside carry F(w). Blend
    mode is pixel mode's layout with every tap (and F) at w_beta (`_shadow.shadow_point`):
    the cache holds geometry only, so where the lookup happens costs a step nothing."""
    idx, cov, w4, m4, part, outside = [], [], [], [], [], []
    start = 0
    for bound, cap in buckets:
        sl = slice(start, start + cap)
        pt = patches(view, width, height, bound, pos[sl], radius[sl])
        c = coverage(pt, fade[sl], depth, fade_distance)
        idx.append(pt.index.reshape(-1))
        cov.append(c.reshape(-1))
        part.append(jnp.broadcast_to(jnp.arange(start, start + cap, dtype=jnp.int32)
                                     [:, None, None], c.shape).reshape(-1))
        if per_fragment(mode):
            x = shadow_point(pt.world, pos[sl], mode, beta)
            t = shadow_taps(light_view, shadow_map, x)
            ins = t.inside[..., None]
            cl = c if target is None else c * falloff(x, light_view.eye, target)
            w4.append(jnp.where(ins, cl[..., None] * t.weights, 0.0).reshape(-1, 4))
            m4.append(jnp.where(ins, t.depths + bias - t.z[..., None], 0.0).reshape(-1, 4))
            outside.append(jnp.where(t.inside, 0.0, cl).reshape(-1))
        start += cap
    cat = lambda xs: jnp.concatenate(xs) if xs else None
    return cat(idx), cat(cov), cat(w4), cat(m4), cat(part), cat(outside)


def count(view, light_view, shadow_map, bias, width, height, buckets, pos, radius, fade, depth,
          fade_distance, mode, chunk_pixels=SPLAT_CHUNK_PIXELS):
    """Live fragments (coverage > 0) of one frame per pixel, [H*W] int32 (the coverage
    alone: the same in every shadow mode). Counted as `_splat.splat_sum` sums, a class of
    more than chunk_pixels patch pixels a chunk of particles at a time: the count decides
    whether a cache fits, so it must fit where the cache does not (counted whole, 1024^2
    with 262k particles asked for 28 GB)."""
    one = lambda c, pt, sel: (c > 0).astype(jnp.int32)
    return splat_sum(view, width, height, buckets, pos, radius, fade, depth, fade_distance,
                     values=one, chunk_pixels=chunk_pixels).reshape(-1)


def _to_slabs(index, weight, margin, hw: int, size: int, slabs: int) -> FragmentCache:
    """The sorted flat cache in slab layout (see FragmentCache): fragment j of a pixel whose
    run starts at `first` goes to slot j - first of the pixel's slabs."""
    live = index < hw
    ci = jnp.minimum(index, hw - 1)
    cnt = jnp.zeros(hw, jnp.int32).at[index].add(1, mode="drop")
    first = jnp.cumsum(cnt) - cnt
    start = jnp.cumsum((cnt + size - 1) // size) - (cnt + size - 1) // size
    rank = jnp.arange(index.shape[0], dtype=jnp.int32) - first[ci]
    dest = jnp.where(live, start[ci] * size + rank, slabs * size)  # padding: dropped
    put = lambda a: jnp.zeros((slabs * size,) + a.shape[1:], a.dtype).at[dest].set(
        a, mode="drop").reshape((slabs, size) + a.shape[1:])
    pixel = jnp.full(slabs, hw, jnp.int32).at[dest // size].set(index, mode="drop")
    return FragmentCache(pixel, put(weight), put(margin))


def build(view, light_view, shadow_map, bias, width, height, buckets, pos, radius, fade, depth,
          fade_distance, mode, capacity, slab=None, target=None, one_sided=False, beta=None):
    """-> (FragmentCache with `capacity` slots, lit_outside [H, W]: the coverage of pixel-mode
    fragments outside the light's frustum, whose lit is 1 whatever the softness).

    slab: None (flat, sorted by pixel), or (L, S) for the slab layout (pixel and blend
    modes only). beta: `render.shadow_blend` in blend mode (taps and F at w_beta).
    target: the light's target [3] when falloff is on: F (`_falloff`) is multiplied into
    the weights and lit_outside, at the fragment's w (pixel mode) or at its particle's
    centre (center mode). one_sided: the one-sided soft weight, stored as clamped margins
    and doubled tap weights (`_shadow.one_sided_margin`)."""
    idx, cov, w4, m4, part, outside = _fragments(
        view, light_view, shadow_map, bias, width, height, buckets, pos, radius, fade, depth,
        fade_distance, mode, target, beta)
    if one_sided and per_fragment(mode):
        m4, gain = one_sided_margin(m4)
        w4 = gain * w4
    hw = width * height
    lit_outside = jnp.zeros(hw, cov.dtype)
    if per_fragment(mode):
        lit_outside = lit_outside.at[idx].add(outside, mode="drop")
    live = cov > 0
    key = jnp.where(live, idx, hw)
    order = jnp.argsort(key, stable=True)[:capacity]
    keep = live[order]
    index = jnp.where(keep, idx[order], hw)
    if per_fragment(mode):
        cache = FragmentCache(index, jnp.where(keep[:, None], w4[order], 0.0),
                              jnp.where(keep[:, None], m4[order], 0.0))
        if slab is not None:
            cache = _to_slabs(*cache[:3], hw, *slab)
    else:
        t = shadow_taps(light_view, shadow_map, pos)
        w = cov[order] if target is None else \
            cov[order] * falloff(pos, light_view.eye, target)[part[order]]
        margin, taps = t.depths + bias - t.z[:, None], t.weights
        if one_sided:
            margin, gain = one_sided_margin(margin)
            taps = gain * taps
        cache = FragmentCache(index, jnp.where(keep, w, 0.0), margin, part[order], taps,
                              t.inside)
    return cache, lit_outside.reshape(height, width)


_STATIC = ("width", "height", "buckets", "mode")


def fragment_args(fr, cfg, mode: str | None = None, depth=None) -> tuple:
    """The arguments of `count` / `build` for one prepared item (a `_frame.FrameData` and
    its `RenderConfig`): mode the shadow mode passed (default the scene's; the count needs
    none, so its callers pass "center" and compile one count for every mode), depth the
    opaque scene's view depth [H, W] (default the mesh layer's)."""
    sm = fr.smoke
    return (fr.view, fr.light_view, fr.shadow_map, cfg.bias, cfg.width, cfg.height,
            cfg.buckets, sm.pos, sm.radius, sm.fade, fr.mesh.depth if depth is None else depth,
            cfg.soft_fade_distance, cfg.shadow_mode if mode is None else mode)


count_jit = stored_jit(count, static_argnames=_STATIC + ("chunk_pixels",), keep=True)
# for a prepare of few items (`_prepare.ONE_SHOT_ITEMS`): compiled at level 0 on a CPU (the
# default scene's fit at 128^2: 0.85 -> 0.45 s to compile, 45 -> 60 ms a run)
count_once_jit = count_jit.one_shot_twin()
build_jit = stored_jit(build, static_argnames=_STATIC + ("capacity", "slab", "one_sided", "beta"),
                       keep=True)
# ... and its one-shot twin, for a prepare whose cache is kept (`_prepare.with_fragment_cache`):
# the default scene's fit at 256^2 on a 2-core CPU, 2.8-3.1 -> 1.2 s to compile, 0.5-0.7 ->
# 1.1-1.3 s a run (a kept cache is read back, not rebuilt, so a second run pays neither)
build_once_jit = build_jit.one_shot_twin()

#: the most (frame, view) items a prepare builds with a build's one-shot twin (`build_once`)
ONE_SHOT_BUILD_ITEMS = 2


def build_once(count: int, nbytes: int) -> bool:
    """Whether a prepare of `count` items builds its fragments (the fit's cache, the over
    rung's, the opacity rung's; nbytes an item) with the build's one-shot twin: only where a
    later run reads them back (`_stored_jit.can_keep`: kept, small enough to keep, and
    within what the process may still write), so that the twin's slower run is paid once,
    and for at most ONE_SHOT_BUILD_ITEMS items (the fit's cache at 256^2 saves ~1.7 s of
    compile and runs ~0.6 s longer an item)."""
    return count <= ONE_SHOT_BUILD_ITEMS and can_keep(nbytes, count)


def live_counts(items: list, cfg, once: bool, depth=lambda fr: None) -> tuple[list, int]:
    """(each prepared item's live fragments a pixel, [H*W] int32 NumPy, the fragment capacity
    that holds the fullest item: a multiple of 1024, at least 1024). The count does not
    depend on the shadow mode: one compiled count ("center") for every mode and rung. once:
    the one-shot count (a prepare of few items); depth(fr): the opaque depth [H, W] that
    bounds the soft particles (None: the mesh layer's)."""
    count = count_once_jit if once else count_jit
    per_pixel = [np.asarray(count(*fragment_args(fr, cfg, "center", depth(fr)),
                                  chunk_pixels=cfg.layout.splat_chunk_pixels)) for fr in items]
    return per_pixel, max(-(-max(int(c.sum()) for c in per_pixel) // 1024) * 1024, 1024)


def _fragment_values(cache: FragmentCache, softness):
    """Per-fragment kappa f phi lit and its derivative with respect to softness, [C] each
    ([S], per slab, in the slab layout)."""
    sig, dsig = soft_step_and_slope(cache.margin, softness)
    if cache.taps is None:          # pixel mode: [C], or [S] summed over each slab
        axes = tuple(range(1, cache.weight.ndim))
        return jnp.sum(cache.weight * sig, axes), jnp.sum(cache.weight * dsig, axes)
    lit = jnp.where(cache.inside, tap_sum(cache.taps * sig), 1.0)
    dlit = jnp.where(cache.inside, tap_sum(cache.taps * dsig), 0.0)
    return cache.weight * lit[cache.particle], cache.weight * dlit[cache.particle]


# Fragments are summed in runs of this many before they reach the image: a pixel under the
# dense core of the smoke gets thousands of fragments, and one atomic add each serialises on
# a GPU. Sorted by pixel, a run of CHUNK mostly covers one or two pixels, so the scatter does
# at most one add per pixel per run (`Layout.scatter_runs`).
CHUNK = 256


def run_sums(val, index, hw):
    """(values, indices) with the fragments of each run of equal `index` inside a chunk of
    CHUNK summed onto the run's last fragment (others get index hw: dropped)."""
    v = val.reshape(-1, CHUNK)
    i = index.reshape(-1, CHUNK)
    csum = jnp.cumsum(v, axis=1)
    end = jnp.concatenate([i[:, 1:] != i[:, :-1], jnp.ones((i.shape[0], 1), bool)], axis=1)
    pos = jnp.arange(CHUNK, dtype=jnp.int32)
    last_end = jax.lax.cummax(jnp.where(end, pos, -1), axis=1)
    prev_end = jnp.concatenate([jnp.full((i.shape[0], 1), -1, jnp.int32), last_end[:, :-1]],
                               axis=1)
    base = jnp.where(prev_end >= 0,
                     jnp.take_along_axis(csum, jnp.maximum(prev_end, 0), axis=1), 0.0)
    runs = jnp.where(end, csum - base, 0.0).reshape(-1)
    return runs, jnp.where(end, i, hw).reshape(-1)


def _scatter(val, index, width, height, layout):
    hw = width * height
    if layout.scatter_runs and val.shape[0] % CHUNK == 0:
        val, index = run_sums(val, index, hw)
    out = jnp.zeros(hw, val.dtype).at[index].add(val, mode="drop", indices_are_sorted=True)
    return out.reshape(height, width)


def _kernel_applies(cache: FragmentCache, layout) -> bool:
    # pixel mode in float32 where the layout says so: one Pallas kernel (see _litsum_gpu);
    # center mode's gather of the particle's lit and float64 (the gradient tests) keep the
    # XLA path. The kernel's module is imported only where it runs: importing Pallas costs a
    # CPU run's start-up 0.15 s.
    if cache.taps is not None or layout.lit_sum != "kernel":
        return False
    from . import _litsum_gpu
    return (cache.weight.ndim == 2 and cache.weight.dtype == jnp.float32
            and cache.index.shape[0] % _litsum_gpu.BLOCK == 0)


def _kernel_sums(cache, softness, width, height, deriv):
    from . import _litsum_gpu
    out = _litsum_gpu.lit_sums(softness, SOFTNESS_FLOOR, cache.weight, cache.margin,
                               cache.index, width * height, deriv=deriv)
    return tuple(o.reshape(height, width) for o in out)


@partial(jax.custom_jvp, nondiff_argnums=(3, 4, 5))
def _lit_sum(softness, cache, lit_outside, width, height, layout):
    if _kernel_applies(cache, layout):
        return lit_outside + _kernel_sums(cache, softness, width, height, False)[0]
    val, _ = _fragment_values(cache, softness)
    return lit_outside + _scatter(val, cache.index, width, height, layout)


@_lit_sum.defjvp
def _lit_sum_jvp(width, height, layout, primals, tangents):
    # Only softness reaches the lit sum (the cache and lit_outside are fixed per frame, see
    # the module docstring), so the tangent is d(lit sum)/d softness times softness's
    # tangent: one derivative image, however many tangents a jacfwd pushes through (the
    # Levenberg-Marquardt Jacobian pushes one per fitted parameter).
    softness, cache, lit_outside = primals
    if _kernel_applies(cache, layout):
        out, dout = _kernel_sums(cache, softness, width, height, True)
        return lit_outside + out, dout * tangents[0]
    val, dval = _fragment_values(cache, softness)
    out = lit_outside + _scatter(val, cache.index, width, height, layout)
    return out, _scatter(dval, cache.index, width, height, layout) * tangents[0]


def lit_sum(cache: FragmentCache, lit_outside, softness, width, height, layout):
    """sum over fragments of kappa f phi lit, [H, W], from the cache, reduced as `layout`
    (a `_frame.Layout`) says. Differentiable in softness only (by a custom JVP; the cache's
    arrays are constants of the frame)."""
    return _lit_sum(softness, cache, lit_outside, width, height, layout)
