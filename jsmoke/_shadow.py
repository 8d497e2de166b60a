"""Shadow-map lookups: the 4-tap bilinear footprint, and the two tests built on it.

- `soft_lit` (of taps), `soft_lit_at` (of points): the external shadow on smoke (thesis
  5.2-5.3), a smooth weight between the fragment's linear light depth and the map's;
  sigma((z_i + bias - z) / softness).
- `pcf`: the mesh's own shadow, 2x2 bilinear percentage-closer filtering of the hard test.

Both are computed by hand from a linear-depth map (what a `sampler2DShadow` returns is
implementation-defined), exactly as the GL back end's shaders do.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._camera import View, project
from ._types import ShadowMap


class Taps(NamedTuple):
    """weights [..., 4] bilinear weights b_i; depths [..., 4] stored depths z_i; z [...]
    linear light depth of the query point; inside [...] bool, in the light's frustum."""
    weights: jax.Array
    depths: jax.Array
    z: jax.Array
    inside: jax.Array


class TexelCoords(NamedTuple):
    """i0, j0 [...] int32 lower-left texel (column, row; may be -1 or S-1 at the edges);
    fu, fv [...] bilinear fractions in [0, 1); z [...] linear light depth; inside [...]
    bool, in the light's frustum."""
    i0: jax.Array
    j0: jax.Array
    fu: jax.Array
    fv: jax.Array
    z: jax.Array
    inside: jax.Array


def texel_coords(light: View, size: int, points) -> TexelCoords:
    """Where each world point (..., 3) falls in an S x S map: texel centres at (i+0.5)/S,
    rows of the map are t (row 0 at t = 0)."""
    nx, ny, z = project(light, points)
    s = 0.5 * (nx + 1.0)
    t = 0.5 * (ny + 1.0)
    inside = (z > light.near) & (z < light.far) & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    # Out-of-frustum points are answered with lit = 1 by the callers; clamp them first so
    # that their (unused) taps stay finite and their gradients are exact zeros, not NaN.
    s = jnp.where(inside, s, 0.5)
    t = jnp.where(inside, t, 0.5)
    u = s * size - 0.5
    v = t * size - 0.5
    i0 = jnp.floor(u)
    j0 = jnp.floor(v)
    return TexelCoords(i0.astype(jnp.int32), j0.astype(jnp.int32), u - i0, v - j0, z, inside)


def _tap_list(light: View, shadow_map: ShadowMap, points):
    """The 4 taps around each world point (..., 3) as lists, in the order of `Taps`: weights
    [b_00, b_10, b_01, b_11] and stored depths, each [...], with z [...] and inside [...]
    (see `texel_coords`), lookups clamped to the edge."""
    size = shadow_map.shape[0]
    i0, j0, fu, fv, z, inside = texel_coords(light, size, points)
    ci = lambda i: jnp.clip(i, 0, size - 1)
    ia, ib, ja, jb = ci(i0), ci(i0 + 1), ci(j0), ci(j0 + 1)
    depths = [shadow_map[ja, ia], shadow_map[ja, ib], shadow_map[jb, ia], shadow_map[jb, ib]]
    weights = [(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv]
    return weights, depths, z, inside


def shadow_taps(light: View, shadow_map: ShadowMap, points) -> Taps:
    """Look up the 4 texels around each world point (..., 3) (see `texel_coords`), lookups
    clamped to the edge."""
    weights, depths, z, inside = _tap_list(light, shadow_map, points)
    return Taps(jnp.stack(weights, -1), jnp.stack(depths, -1), z, inside)


def tap_sum(x):
    """The sum over the 4 taps (the last axis) of x [..., 4], written as adds, (x0 + x1) +
    (x2 + x3): the order XLA:CPU's reduction of a plain array uses (so the mesh's PCF where
    all four taps pass is 1 exactly, as it was); where work is fused into a reduction XLA
    may add in another order, and sums can differ from `jnp.sum`'s in the last bit.
    XLA:CPU does not vectorise a reduction over a minor axis of 4 with elementwise work
    fused into it: the soft weight of 22 M stored taps took 148 ms as `jnp.sum(..., -1)`
    and 16 ms as adds (2-core CPU)."""
    return _add_taps(x[..., 0], x[..., 1], x[..., 2], x[..., 3])


def _add_taps(t0, t1, t2, t3):
    """The 4 taps' terms added in the one order both `tap_sum` and `soft_lit_at` use."""
    return (t0 + t1) + (t2 + t3)


#: `[render] shadow_mode`: where a fragment's external shadow is looked up (MODEL.md 4).
SHADOW_MODES = ("pixel", "center", "blend")


def per_fragment(mode: str) -> bool:
    """Whether `mode` looks the shadow up once per fragment ("pixel", "blend": at a point
    that moves over the billboard) rather than once per particle ("center")."""
    if mode not in SHADOW_MODES:
        raise ValueError(f"shadow mode must be one of {', '.join(SHADOW_MODES)}, got {mode!r}")
    return mode != "center"


def shadow_point(world, centre, mode: str, beta=None):
    """The world point [n, B, B, 3] at which each fragment's shadow (the taps, the soft
    weight, the light's falloff, the opacity O) is evaluated, for fragments at world
    [n, B, B, 3] of particles centred at centre [n, 3]: w in "pixel" mode (returned as is,
    no arithmetic, so that pixel mode is what it always was), and in "blend" mode w_beta =
    (1 - beta) w + beta c with beta = `render.shadow_blend` in [0, 1] (a static float). The
    light's view depth is affine in the point, so the compared depth is the same blend of
    the fragment's and the centre's depths (the thesis's weighting of the two, sec 5.3).
    "center" has no per-fragment point: its callers look up once at c."""
    if mode == "pixel":
        return world
    if mode != "blend":
        raise ValueError(f"shadow_point: no per-fragment point in shadow mode {mode!r}")
    if beta is None:
        raise ValueError("shadow_point: blend mode needs beta (render.shadow_blend)")
    b = jnp.asarray(beta, world.dtype)
    # written out as (1 - b) w + b c, as splat.frag writes it (GLSL's mix may be w + b (c -
    # w), whose b = 1 is not c exactly)
    return world * (1 - b) + centre[:, None, None, :] * b


def splat_weight(at_points, pos, mode: str, beta=None):
    """A `_splat.splat_sum` weight (pt, sel) -> [n, B, B] that evaluates at_points (world
    points [..., 3] -> [...]) where the mode looks up the shadow: at each fragment's
    `shadow_point` in "pixel" and "blend" modes, once per particle at its centre pos [M, 3]
    in "center" (evaluated here, then read per class)."""
    if per_fragment(mode):
        return lambda pt, sel: at_points(shadow_point(pt.world, pos[sel], mode, beta))
    at_centre = at_points(pos)
    return lambda pt, sel: at_centre[sel][:, None, None]


# Softness is clamped at this floor (scene units) inside the sigmoid. Below it the weight is
# the hard test to float precision anyway (a depth margin is 0 or at least ~1e-7 of a scene
# unit in float32), but d/d softness carries 1/softness^2, which overflows float32 below
# ~5e-20 and turned the zero gradient of a saturated sigmoid into 0 * inf = NaN.
SOFTNESS_FLOOR = 1e-12


def soft_step(margin, softness, one_sided: bool = False):
    """sigma(margin / softness), margin = z_i + bias - z (scene units); finite value and
    gradient for every softness > 0 (see SOFTNESS_FLOOR). one_sided (`render.soft_weight =
    "one_sided"`, MODEL.md 8.5): 2 sigma(min(margin, 0) / softness), 1 in front of the
    occluder (margin >= 0) and soft only into its shadow."""
    if one_sided:
        margin, gain = one_sided_margin(margin)
        return gain * jax.nn.sigmoid(margin / jnp.maximum(softness, SOFTNESS_FLOOR))
    return jax.nn.sigmoid(margin / jnp.maximum(softness, SOFTNESS_FLOOR))


def soft_step_and_slope(margin, softness):
    """(sigma(margin / s), d sigma / d softness) elementwise: the soft weight of a cache's
    stored margins and its derivative, which the caches' custom JVPs sum beside it. d
    sigma(m / s) / ds = -sigma (1 - sigma) m / s^2; 0 below SOFTNESS_FLOOR, where s is
    clamped."""
    s = jnp.maximum(softness, SOFTNESS_FLOOR)
    sig = soft_step(margin, softness)
    dsig = jnp.where(softness > SOFTNESS_FLOOR, -sig * (1.0 - sig) * margin / (s * s), 0.0)
    return sig, dsig


def one_sided_margin(margin):
    """(min(margin, 0), 2): the one-sided weight written as the centred one, gain *
    sigma(margin' / softness), so that the caches (which store margins and tap weights,
    fixed per frame) give it by storing margin' and gain x their weights."""
    return jnp.minimum(margin, 0.0), 2.0


def soft_lit(taps: Taps, bias, softness, one_sided: bool = False):
    """lit = sum_i b_i sigma((z_i + bias - z) / softness); 1 outside the frustum (with
    one_sided, `soft_step`'s one-sided weight).

    0.5 exactly where z = z_i + bias on every tap (centred); the hard test as softness ->
    0."""
    lit = tap_sum(taps.weights * soft_step(taps.depths + bias - taps.z[..., None], softness,
                                           one_sided))
    return jnp.where(taps.inside, lit, 1.0)


def soft_lit_at(light: View, shadow_map: ShadowMap, points, bias, softness,
                one_sided: bool = False):
    """`soft_lit(shadow_taps(light, shadow_map, points), ...)` at world points (..., 3),
    the same arithmetic tap by tap (summed as `tap_sum` sums): the taps are never stacked
    on a last axis of 4, whose concatenation XLA:CPU emits element by element and whose
    sum it does not vectorise (the uncached lit sum of a 15k-particle frame at 256^2:
    1.12 s stacked, 0.58 s tap by tap, 2-core CPU)."""
    weights, depths, z, inside = _tap_list(light, shadow_map, points)
    lit = [w * soft_step(d + bias - z, softness, one_sided) for w, d in zip(weights, depths)]
    return jnp.where(inside, _add_taps(*lit), 1.0)


def hard_lit(taps: Taps, bias):
    """The hard test z <= z_i + bias, bilinearly filtered (2x2 PCF); 1 outside."""
    hit = (taps.z[..., None] <= taps.depths + bias).astype(taps.weights.dtype)
    return jnp.where(taps.inside, tap_sum(taps.weights * hit), 1.0)
