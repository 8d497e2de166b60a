"""The light's geometric factor F (MODEL.md 8.2, beyond the thesis): inverse-square
falloff, `[light] falloff = "inverse_square"`, and a spot cone, `[light] spot_cutoff_deg`.

The thesis's light has one irradiance I_L everywhere. With the factor on, a point x receives
I_L F(x), F(x) = F_dist(x) cone(x), p_L the light's position at the frame (it may orbit):

- F_dist(x) = (|target - p_L| / |x - p_L|)^2 with inverse-square falloff, `target` the
  light's look-at target, so that the scene keeps its brightness there; 1 without;
- cone(x), with the spot cone, is Mitsuba's `spot` emitter's profile in the angle theta
  between x - p_L and the axis target - p_L: 1 for theta <= theta_b (the beam), 0 for
  theta >= theta_c (the cutoff), (theta_c - theta) / (theta_c - theta_b) between; 1 without.

F depends on geometry alone, never on a fitted parameter, so `prepare` multiplies it into
what it caches (the mesh layer's direct term, the fragment caches' weights, the unshadowed
lit sum `falloff_sum`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ._camera import lead
from ._shadow import soft_lit_at, splat_weight
from ._splat import SPLAT_CHUNK_PIXELS, splat_sum
from ._stored_jit import stored_jit

#: Floor of |x - p_L|^2 (scene units^2): no sane scene puts a lit point on the light, but
#: a point there gets a large finite F, never inf or NaN.
DIST2_FLOOR = 1e-12


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True, eq=False)
class LightFactor:
    """What F needs besides the frame's light position: the light's target [3] (world, a
    traced leaf) and, static, whether F_dist is the inverse square and the spot cone's
    `Cone` (None: no cone). A change of the static part recompiles, as any RenderConfig
    change does."""
    target: jax.Array
    inverse_square: bool = True
    cone: Cone | None = None

    def tree_flatten(self):
        return (self.target,), (self.inverse_square, self.cone)

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        return cls(leaves[0], *aux)


@dataclass(frozen=True)
class Cone:
    """The spot cone's constants as float32 values (Python floats), formed on the host once
    so that both back ends compare and ramp with the same numbers: cos_cutoff, cos_beam
    (the thresholds on cos theta, Mitsuba's test), cutoff (radians) and inv_width =
    1 / (cutoff - beam) (1/radians; 0 where beam = cutoff and the ramp is empty)."""
    cos_cutoff: float
    cos_beam: float
    cutoff: float
    inv_width: float

    @classmethod
    def of(cls, cutoff_deg: float, beam_deg: float) -> Cone:
        c, b = math.radians(cutoff_deg), math.radians(beam_deg)
        f = lambda v: float(np.float32(v))
        return cls(f(math.cos(c)), f(math.cos(b)), f(c), f(1.0 / (c - b)) if c > b else 0.0)


def inverse_square(points, light_pos, target):
    """F_dist [...] at points [..., 3] (world) for the light at light_pos [3] looking at
    target [3]: |target - p_L|^2 / max(|x - p_L|^2, DIST2_FLOOR)."""
    d = points - lead(light_pos, points.ndim)
    d0 = jnp.asarray(target, points.dtype) - light_pos
    return jnp.sum(d0 * d0) / jnp.maximum(jnp.sum(d * d, -1), DIST2_FLOOR)


def cone(points, light_pos, target, c: Cone):
    """cone(x) [...] in [0, 1] at points [..., 3] (world) for the light at light_pos [3]
    whose axis points at target [3]: Mitsuba's spot profile, linear in the angle theta."""
    d = points - lead(light_pos, points.ndim)
    a = jnp.asarray(target, points.dtype) - light_pos
    a = a / jnp.sqrt(jnp.maximum(jnp.sum(a * a), DIST2_FLOOR))
    cos = jnp.sum(d * lead(a, points.ndim), -1) / jnp.sqrt(
        jnp.maximum(jnp.sum(d * d, -1), DIST2_FLOOR))
    ramp = (cos < c.cos_beam) & (cos > c.cos_cutoff)
    # acos only where the ramp is taken: elsewhere cos may round past 1 (NaN) or sit at
    # +-1, where acos's derivative is infinite and would poison the gradient through where
    theta = jnp.arccos(jnp.where(ramp, cos, 0.5 * (c.cos_beam + c.cos_cutoff)))
    inner = jnp.where(ramp, (c.cutoff - theta) * c.inv_width, 1.0)
    return jnp.where(cos > c.cos_cutoff, inner, 0.0).astype(points.dtype)


def falloff(points, light_pos, target):
    """F [...] at points [..., 3] (world) for the light at light_pos [3]. target: a
    `LightFactor` (F_dist times the cone, as the scene asks), or the light's target [3]
    alone for the inverse square F_dist."""
    if not isinstance(target, LightFactor):
        return inverse_square(points, light_pos, target)
    if target.cone is None:      # falloff alone: the same operations as without the class
        return inverse_square(points, light_pos, target.target)
    k = cone(points, light_pos, target.target, target.cone)
    return inverse_square(points, light_pos, target.target) * k if target.inverse_square else k


def target_of(cfg):
    """The light's `LightFactor` when the scene forms F (inverse-square falloff or a spot
    cone, `LightSettings.forms_factor`), else None (no F is formed anywhere, and the
    thesis's frame is computed as it always was)."""
    if cfg.light_target is None:
        return None
    return LightFactor(jnp.asarray(cfg.light_target, jnp.float32),
                       inverse_square=cfg.falloff != "none",
                       cone=None if cfg.spot is None else Cone.of(*cfg.spot))


def factor_on(cfg) -> bool:
    """Whether the frame forms F (cfg: a RenderConfig): the light's target is kept then."""
    return cfg.light_target is not None


def lit_and_falloff(light_view, shadow_map, bias, softness, one_sided: bool, target):
    """The lit side of a smoke fragment as a function of world points x [..., 3] -> [...]:
    the soft weight of the shadow map (`_shadow.soft_lit_at`; 1 where shadow_map is None)
    times F (1 where target is None). The uncached sums evaluate it where the shadow mode
    looks up (`_shadow.splat_weight`)."""
    def at(x):
        if shadow_map is None:
            v = jnp.ones(x.shape[:-1], x.dtype)
        else:
            v = soft_lit_at(light_view, shadow_map, x, bias, softness, one_sided)
        return v if target is None else v * falloff(x, light_view.eye, target)
    return at


def falloff_sum(view, light_view, target, width, height, buckets, pos, radius, fade, depth,
                fade_distance, mode, beta=None, chunk_pixels=SPLAT_CHUNK_PIXELS):
    """sum over fragments of kappa f phi F, [H, W]: the lit sum where nothing casts a shadow
    (lit = 1). F at the fragment's world point w (`mode` "pixel"), at w_beta ("blend", beta
    = `render.shadow_blend`, `_shadow.shadow_point`) or at its particle's centre
    ("center"), as the lit term is evaluated in that mode. chunk_pixels: the layout's splat
    chunk (`_splat.splat_sum`)."""
    eye = light_view.eye
    weight = splat_weight(lambda x: falloff(x, eye, target), pos, mode, beta)
    return splat_sum(view, width, height, buckets, pos, radius, fade, depth, fade_distance,
                     weight, chunk_pixels)


falloff_sum_jit = stored_jit(falloff_sum, static_argnames=("width", "height", "buckets", "mode",
                             "beta", "chunk_pixels"), keep=True)
