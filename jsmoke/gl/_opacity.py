"""The opacity shadow maps' pass in OpenGL (MODEL.md 8.4), before the mesh and particle
passes of each frame: the particles from the light, as light-facing billboards
(`opacity.vert/geom/frag`), into ceil(K/4) RGBA32F colour attachments of S x S texels (MRT,
four layers an attachment), blended ONE, ONE. The mesh and particle passes then read the
layers by texelFetch (`opacity_taps.glsl`).

d_0 and Delta come from GL's own particle positions, read back after the update, with the
radii and fades the host forms from the integer age counter (`_setup.particle_radius_fade`),
through the rule both back ends share (`_setup.opacity_depths`)."""

from __future__ import annotations

import numpy as np

from .._setup import life_steps, opacity_depths, particle_radius_fade
from ._glutil import Pool, clip_matrix, set_uniforms, view_uniforms

try:
    import moderngl
except ImportError:
    moderngl = None

#: Texture units of the layer textures (after the shadow map, depth and corner units).
FIRST_UNIT = 3
MAX_GROUPS = 8      # 32 layers, GL 3.3's guaranteed 8 draw buffers


def sampler_units() -> dict:
    """u_opacity0..7 -> their texture units, for every program that includes
    opacity_taps.glsl."""
    return {f"u_opacity{g}": FIRST_UNIT + g for g in range(MAX_GROUPS)}


class OpacityPass:
    """The layer targets of one render call and the pass that fills them."""

    def __init__(self, ctx, pool: Pool, prog, smoke, dt: float, size: int, layers: int):
        self.ctx, self.prog, self.smoke, self.dt = ctx, prog, smoke, dt
        self.size, self.layers = size, layers
        groups = -(-layers // 4)
        self.textures = [pool(ctx.texture((size, size), 4, dtype="f4")) for _ in range(groups)]
        for t in self.textures:
            t.filter = (moderngl.NEAREST, moderngl.NEAREST)   # read by texelFetch only
        self.fbo = pool(ctx.framebuffer(self.textures))
        self.uniforms: dict = {}
        set_uniforms(prog, u_life_steps=life_steps(smoke, dt), u_dt=float(np.float32(dt)),
                     u_radius0=smoke.radius, u_growth=smoke.growth, u_fade_in=smoke.fade_in,
                     u_fade_out=smoke.fade_out, u_lifetime=smoke.lifetime)

    def render(self, sim, light, step: int, positions: np.ndarray) -> np.ndarray:
        """Fill the layers for the particles `sim` holds at `step` (positions [N, 3], read
        back) seen from `light`; returns them [K, S, S], row 0 at t = 0, and keeps the
        uniforms the lookups need in `self.uniforms`."""
        ctx = self.ctx
        radius, fade = particle_radius_fade(self.smoke, self.dt, step)
        d0, delta = opacity_depths(light, positions, radius, fade, self.layers)
        self.uniforms = dict(u_opacity_d0=d0, u_opacity_step=delta,
                             u_opacity_layers=self.layers, u_opacity_size=self.size)
        self.fbo.use()
        self.fbo.clear(0.0, 0.0, 0.0, 0.0)
        ctx.enable_only(moderngl.BLEND)
        ctx.blend_equation = moderngl.FUNC_ADD
        ctx.blend_func = moderngl.ONE, moderngl.ONE
        set_uniforms(self.prog, u_step=step, u_clip=clip_matrix(light), **view_uniforms(light),
                     **self.uniforms)
        sim.draw_points(self.prog)
        planes = [np.frombuffer(t.read(), np.float32).reshape(self.size, self.size, 4)
                  for t in self.textures]
        return np.ascontiguousarray(np.concatenate(planes, -1)[..., :self.layers]
                                    .transpose(2, 0, 1))

    def use(self):
        for g, t in enumerate(self.textures):
            t.use(FIRST_UNIT + g)
