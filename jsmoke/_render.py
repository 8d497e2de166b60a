"""What the solver calls: a prepared frame at given parameters.

`render(params, frame, cfg)` = mesh (or background) + the alpha-additive smoke layer,
jit-compiled once per scene; everything the parameters don't change came from `prepare`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _fragcache, _opacity, _over, _wboit
from ._bounce import bounce_light
from ._camera import lead
from ._falloff import lit_and_falloff, target_of
from ._frame import FrameData, Prepared, RenderConfig
from ._params import Params, check_params
from ._shading import mesh_color
from ._shadow import splat_weight
from ._splat import splat_sum
from ._stored_jit import stored_jit
from ._types import Image


def smoke_layer(params: Params, frame: FrameData, cfg: RenderConfig) -> Image:
    """Sum over particles and fragments of alpha * c (alpha-additive), [H, W, 3] linear RGB:
    density * rho_s * (A_s * sum(kappa f phi) + g * I_L * sum(kappa f phi F lit)), g the lit
    gain and F the light's falloff (1 when off); for blend = over, the smoke over black
    (`_over.smoke_layer`); for blend = wboit, `_wboit.smoke_layer` (with or without opacity
    shadow maps); with opacity shadow maps, `_opacity.smoke_layer`."""
    if cfg.blend == "wboit":
        return _wboit.smoke_layer(params, frame, cfg)
    if cfg.has_opacity:   # the smoke shadows itself (MODEL.md 8.4)
        return _opacity.smoke_layer(params, frame, cfg)
    if cfg.blend == "over":
        return _over.smoke_layer(params, frame, cfg)
    sm = frame.smoke
    cov_sum = sm.coverage_sum
    if sm.lit_sum is not None:
        lit_sum = sm.lit_sum  # formed with the coverage, at these parameters (`_loop`)
    elif cfg.cached:
        lit_sum = _fragcache.lit_sum(sm.cache, sm.lit_outside, params.softness, cfg.width,
                                     cfg.height, cfg.layout)
    elif cfg.has_shadow:
        lit_at = lit_and_falloff(frame.light_view, frame.shadow_map, cfg.bias, params.softness,
                                 cfg.soft_weight == "one_sided", target_of(cfg))
        # at w (pixel), w_beta (blend) or once per particle at its centre
        weight = splat_weight(lit_at, sm.pos, cfg.shadow_mode, cfg.shadow_blend)
        lit_sum = splat_sum(frame.view, cfg.width, cfg.height, cfg.buckets, sm.pos, sm.radius,
                            sm.fade, frame.mesh.depth, cfg.soft_fade_distance, weight,
                            cfg.layout.splat_chunk_pixels)
    elif sm.falloff_sum is not None:
        lit_sum = sm.falloff_sum  # lit = 1, F from prepare
    else:
        lit_sum = cov_sum  # nothing casts a shadow: lit = 1 everywhere
    albedo = jnp.asarray(cfg.smoke_albedo, cov_sum.dtype)
    light = params.smoke_ambient * cov_sum[..., None] \
        + lead(params.lit_gain * frame.light_intensity, 3) * lit_sum[..., None]
    return params.density * lead(albedo, 3) * light


def render(params: Params, frame: FrameData, cfg: RenderConfig) -> Image:
    """One frame [H, W, 3], linear RGB, unclamped: C_mesh_or_background + smoke (additive),
    or smoke + T * C_mesh_or_background (over; wboit, whose revealage R is T)."""
    if cfg.has_mesh:
        img = mesh_color(frame.mesh, params.scao_ambient, params.scao_gain, params.scao_ridge,
                         params.density)
    else:
        img = jnp.broadcast_to(jnp.asarray(cfg.background, jnp.float32),
                               (cfg.height, cfg.width, 3))
    if cfg.has_smoke and cfg.blend in ("over", "wboit"):
        # seen through the smoke
        t = _over.transmittance(params, frame)
        out = smoke_layer(params, frame, cfg) + img * t[..., None]
        if cfg.bounce_px > 0:   # and the surfaces' light the smoke scatters (MODEL.md 8.7)
            out = out + bounce_light(params.bounce_gain, cfg.smoke_albedo, t, img,
                                     cfg.bounce_px)
        img = out
    elif cfg.has_smoke:
        img = img + smoke_layer(params, frame, cfg)
    return img


render_jit = stored_jit(render, static_argnames=("cfg",))
smoke_layer_jit = stored_jit(smoke_layer, static_argnames=("cfg",))


def render_stack(params: Params, frames: FrameData, cfg: RenderConfig):
    """All K prepared frames [K, H, W, 3], one at a time under lax.map (bounded memory)."""
    return jax.lax.map(lambda fr: render(params, fr, cfg), frames)


render_stack_jit = stored_jit(render_stack, static_argnames=("cfg",))


def render_params(prepared: Prepared, params: dict) -> np.ndarray:
    """All K prepared frames at `params` (dict over PARAM_NAMES): [K, H, W, 3] numpy."""
    p = Params.make(**check_params(params))
    return np.asarray(render_stack_jit(p, prepared.frames, prepared.cfg))
