"""Weighted blended order-independent transparency, `[smoke] blend = "wboit"` (MODEL.md 8.6;
McGuire & Bavoil 2013, JCGT 2(2)): what a real-time engine draws in place of the over rung's
sort.

A fragment f has the over rung's opacity a_f = 1 - exp(-tau_f), tau_f = density kappa f phi,
and colour c_f = rho_s (A_s + g I_L F_f lit_f S_f), and the weight w_f = a_f g(z_p) of the
paper's eq. 8, z_p its particle's view depth (`depth_weight`). Per pixel

    A = sum_f a_f w_f,   accum = sum_f c_f a_f w_f = rho_s (A_s A + g I_L L),
    L = sum_f a_f w_f F_f lit_f S_f,   R = prod_f (1 - a_f) = exp(-density sum_f kappa f phi),
    C = accum / max(A, EPSILON) * (1 - R) + R * C_mesh_or_background.

R is the over rung's transmittance T exactly; only the colour's order is approximated (a
weighted mean of the fragments' colours in place of the sorted sum). Nothing of a
fragment's coverage, depth weight or lit-side inputs depends on a fitted parameter, so the
over rung's fragment cache holds them (`_over.build(..., blend="wboit")`: grouped by pixel,
no depth order); a solver step evaluates a_f, the soft weight and two sums in one pass,
with a custom JVP that gives d/d density and d/d softness as three more images of that pass
(`sums`). With opacity shadow maps the same two sums come from `_opacity`'s fragments,
with a custom JVP of the same shape (`_opacity.wboit_sums`).
"""

from __future__ import annotations

from dataclasses import replace
from functools import partial

import jax
import jax.numpy as jnp

from . import _opacity, _over
from ._camera import lead
from ._falloff import lit_and_falloff, target_of
from ._oit_weight import depth_weight, particle_depth_weight  # noqa: F401 (this rung's API)
from ._shadow import splat_weight
from ._splat import splat_sum
from ._stored_jit import stored_jit

#: The composite's floor on the weight sum A. It only keeps 0 / 0 finite (no fragment: accum
#: = A = 0, and 1 - R = 0 multiplies it): a pixel with 0 < A < EPSILON has every a_f below
#: ~1e-6 (g >= 10 where the scenes' smoke is), so 1 - R there is below 1e-6 a fragment.
#: Not smaller: d(L / A) / d density has a 1 / A^2, which must stay finite in float32.
EPSILON = 1e-12


def _weights(cache, density):
    """a_f w_f = a_f^2 g_f and its derivative in density, [C] each (da/d density = cov (1 -
    a))."""
    a = -jnp.expm1(-density * cache.cov)
    w = a * a * cache.depth_weight
    return w, 2.0 * a * cache.cov * (1.0 - a) * cache.depth_weight


def _scatter(values, index, width, height, layout):
    """Sum fragments [C, k] (sorted by pixel; or slabs [S, L, k]) into [H, W, k], as
    `_over._scatter`, except that the run sums a GPU's layout asks for come from a segmented
    scan (`_over.exclusive_run_sums`), not from differences of a chunk's running sum: accum
    / A divides two sums, so each must be accurate relative to itself, and a pixel's A of
    1e-6 vanishes in the rounding of a running sum of weights that reach 1e2."""
    hw = width * height
    if values.ndim == 2 and layout.scatter_runs:
        end = jnp.concatenate([index[1:] != index[:-1], jnp.ones(1, bool)])
        runs = [_over.exclusive_run_sums(values[:, j], index) + values[:, j]
                for j in range(values.shape[1])]
        values = jnp.where(end[:, None], jnp.stack(runs, 1), 0.0)
        index = jnp.where(end, index, hw)
        return _over._scatter(values, index, width, height, replace(layout,
                                                                  scatter_runs=False))
    return _over._scatter(values, index, width, height, layout)


@partial(jax.custom_jvp, nondiff_argnums=(3, 4, 5))
def _sums(density, softness, cache, width, height, layout):
    w, _ = _weights(cache, density)
    lit, _ = _over._lit(cache, softness)
    return _scatter(jnp.stack([w, w * lit], -1), cache.index, width, height, layout)


@_sums.defjvp
def _sums_jvp(width, height, layout, primals, tangents):
    # As the over rung's: only density and softness reach the sums; A does not depend on
    # softness. Five images of one pass, however many tangents a jacfwd pushes.
    density, softness, cache = primals
    w, dw = _weights(cache, density)
    lit, dlit = _over._lit(cache, softness)
    out = _scatter(jnp.stack([w, w * lit, dw, dw * lit, w * dlit], -1), cache.index, width,
                   height, layout)
    dd, ds = tangents[0], tangents[1]
    return out[..., :2], jnp.stack([out[..., 2] * dd, out[..., 3] * dd + out[..., 4] * ds], -1)


def sums(params, frame, cfg):
    """(A, L) [H, W] each: sum_f a_f w_f and sum_f a_f w_f F_f lit_f S_f (S = 1 without
    opacity shadow maps). Differentiable in density and softness."""
    if cfg.has_opacity:
        return _opacity.wboit_sums(params, frame, cfg)
    cache = frame.smoke.over
    if cache is None:       # no stored fragments (the frame loop; prepare over the budget)
        return _direct_sums(params, frame, cfg)
    out = _sums(params.density, params.softness, cache, cfg.width, cfg.height, cfg.layout)
    return out[..., 0], out[..., 1]


def _direct_sums(params, frame, cfg):
    """(A, L), [H, W] each, splatted straight from the particles, for a frame whose
    fragments are not stored. Both are sums, which need neither order nor grouping, so the
    fragments are neither built nor sorted (at 512^2 and 65k particles the built fragments
    were 2.3e8 slots): per fragment the same factors as `_over.build` and `_sums` (a_f from
    its coverage, the particle's depth weight, the soft weight at its shadow point, F),
    summed a footprint class, or a chunk of one, at a time by `splat_sum`, each by its own
    scatter (a tuple of values: a stack of the two on a last axis is slower on a CPU).
    Differentiated by autodiff."""
    sm = frame.smoke
    at_points = lit_and_falloff(frame.light_view, frame.shadow_map, cfg.bias, params.softness,
                                cfg.soft_weight == "one_sided", target_of(cfg))
    lit = splat_weight(at_points, sm.pos, cfg.shadow_mode, cfg.shadow_blend)
    g = particle_depth_weight(frame.view, sm.pos)

    def values(cov, pt, sel):
        a = -jnp.expm1(-params.density * cov)
        w = a * a * g[sel][:, None, None]
        return w, w * lit(pt, sel)

    return splat_sum(frame.view, cfg.width, cfg.height, cfg.buckets, sm.pos, sm.radius,
                     sm.fade, _over.scene_depth(frame, cfg), cfg.soft_fade_distance,
                     chunk_pixels=cfg.layout.splat_chunk_pixels, values=values)


def accumulation(params, frame, cfg):
    """The accumulation buffer [H, W, 4]: channels 0-2 accum = sum_f c_f a_f w_f = rho_s (A_s
    A + g I_L L) (linear RGB times weight), channel 3 A = sum_f a_f w_f."""
    a, lit = sums(params, frame, cfg)
    albedo = lead(jnp.asarray(cfg.smoke_albedo, a.dtype), 3)
    accum = albedo * (params.smoke_ambient * a[..., None]
                      + lead(params.lit_gain * frame.light_intensity, 3) * lit[..., None])
    return jnp.concatenate([accum, a[..., None]], -1)


accumulation_jit = stored_jit(accumulation, static_argnames=("cfg",))


def revealage(params, frame):
    """R = prod_f (1 - a_f) = exp(-density sum_f kappa f phi) [H, W]: the over rung's
    transmittance."""
    return _over.transmittance(params, frame)


def smoke_layer(params, frame, cfg):
    """The smoke alone over a black background, accum / max(A, EPSILON) (1 - R), [H, W, 3]
    linear RGB."""
    acc = accumulation(params, frame, cfg)
    opacity = -jnp.expm1(-params.density * frame.smoke.coverage_sum)        # 1 - R
    return acc[..., :3] / jnp.maximum(acc[..., 3:], EPSILON) * opacity[..., None]
