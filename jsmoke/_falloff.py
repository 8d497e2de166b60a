"""Light falloff, `[light] falloff = "inverse_square"` (MODEL.md 8.2, beyond the thesis).

The thesis's light has one irradiance I_L everywhere. With inverse-square falloff a point
x receives I_L F(x), F(x) = (|target - p_L| / |x - p_L|)^2, with p_L the light's position
at the frame (it may orbit) and `target` the light's look-at target: the scene keeps its
brightness at the light's target. F depends on geometry alone, never on a fitted
parameter, so `prepare` multiplies it into what it caches (the mesh layer's direct term,
the fragment caches' weights, the unshadowed lit sum `falloff_sum`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._camera import lead
from ._splat import splat_sum

#: Floor of |x - p_L|^2 (scene units^2): no sane scene puts a lit point on the light, but
#: a point there gets a large finite F, never inf or NaN.
DIST2_FLOOR = 1e-12


def falloff(points, light_pos, target):
    """F [...] at points [..., 3] (world) for the light at light_pos [3] looking at
    target [3]: |target - p_L|^2 / max(|x - p_L|^2, DIST2_FLOOR)."""
    d = points - lead(light_pos, points.ndim)
    d0 = jnp.asarray(target, points.dtype) - light_pos
    return jnp.sum(d0 * d0) / jnp.maximum(jnp.sum(d * d, -1), DIST2_FLOOR)


def target_of(cfg):
    """The light's target as an array when the scene's falloff is on, else None (off: no
    F is formed anywhere, and the thesis's frame is computed as it always was)."""
    return None if cfg.falloff == "none" else jnp.asarray(cfg.light_target, jnp.float32)


def falloff_sum(view, light_view, target, width, height, buckets, pos, radius, fade, depth,
                fade_distance, mode):
    """sum over fragments of kappa f phi F, [H, W]: the lit sum where nothing casts a shadow
    (lit = 1). F at the fragment's world point w (`mode` "pixel") or at its particle's
    centre ("center"), as the lit term is evaluated in that mode."""
    eye = light_view.eye
    if mode == "pixel":
        weight = lambda pt, sl: falloff(pt.world, eye, target)
    else:
        f_c = falloff(pos, eye, target)
        weight = lambda pt, sl: f_c[sl][:, None, None]
    return splat_sum(view, width, height, buckets, pos, radius, fade, depth, fade_distance,
                     weight)


falloff_sum_jit = jax.jit(falloff_sum, static_argnames=("width", "height", "buckets", "mode"))
