"""The opacity shadow maps' pass in OpenGL (MODEL.md 8.4), before the mesh and particle
passes of each frame: the particles from the light, as light-facing billboards
(`opacity.vert/geom/frag`), into ceil(K/4) RGBA32F colour attachments of S x S texels (MRT,
four layers an attachment), blended ONE, ONE, the layers starting at each texel's d_0 (an
R32F map). The mesh and particle passes then read the layers and d_0 by texelFetch
(`opacity_taps.glsl`).

Uniform maps: one d_0 and Delta from GL's own particle positions, read back after the
update, with the radii and fades the host forms from the integer age counter
(`_setup.particle_radius_fade`), through the rule both back ends share
(`_setup.opacity_depths`). Deep maps: a first pass (`opacity_extent.frag`, blended MIN) finds
each texel's nearest and farthest smoke, read back for `_setup.deep_opacity_depths`."""

from __future__ import annotations

import numpy as np

from .._setup import deep_opacity_depths, life_steps, opacity_depths, particle_radius_fade
from ._glutil import Pool, clip_matrix, set_uniforms, view_uniforms

try:
    import moderngl
except ImportError:
    moderngl = None

#: Texture units of the layer textures (after the shadow map, depth and corner units).
FIRST_UNIT = 3
MAX_GROUPS = 8      # 32 layers, GL 3.3's guaranteed 8 draw buffers
START_UNIT = FIRST_UNIT + MAX_GROUPS   # the map of each texel's d_0


def sampler_units() -> dict:
    """u_opacity0..7 and u_opacity_start -> their texture units, for every program that
    includes opacity_taps.glsl."""
    return {**{f"u_opacity{g}": FIRST_UNIT + g for g in range(MAX_GROUPS)},
            "u_opacity_start": START_UNIT}


class OpacityPass:
    """The layer targets of one render call and the pass that fills them."""

    def __init__(self, ctx, pool: Pool, prog, extent_prog, smoke, dt: float, size: int,
                 layers: int, deep: bool):
        self.ctx, self.prog, self.extent_prog, self.smoke, self.dt = (ctx, prog, extent_prog,
                                                                      smoke, dt)
        self.size, self.layers, self.deep = size, layers, deep
        groups = -(-layers // 4)
        self.textures = [pool(ctx.texture((size, size), 4, dtype="f4")) for _ in range(groups)]
        self.start = pool(ctx.texture((size, size), 1, dtype="f4"))
        for t in self.textures + [self.start]:
            t.filter = (moderngl.NEAREST, moderngl.NEAREST)   # read by texelFetch only
        self.fbo = pool(ctx.framebuffer(self.textures))
        if deep:
            self.extent = pool(ctx.texture((size, size), 2, dtype="f4"))
            self.extent_fbo = pool(ctx.framebuffer([self.extent]))
        self.uniforms: dict = {}
        self.d0 = np.zeros((size, size), np.float32)   # the last frame's d_0, row 0 at t = 0
        common = dict(u_life_steps=life_steps(smoke, dt), u_dt=float(np.float32(dt)),
                      u_radius0=smoke.radius, u_growth=smoke.growth, u_fade_in=smoke.fade_in,
                      u_fade_out=smoke.fade_out, u_lifetime=smoke.lifetime)
        set_uniforms(prog, u_opacity_start=START_UNIT, **common)
        if deep:
            set_uniforms(extent_prog, **common)

    def _starts(self, sim, light, step: int, positions: np.ndarray):
        """(d_0 [S, S] float32, row 0 at t = 0; Delta) of this frame's layers."""
        if not self.deep:
            radius, fade = particle_radius_fade(self.smoke, self.dt, step)
            d0, delta = opacity_depths(light, positions, radius, fade, self.layers)
            return np.full((self.size, self.size), d0, np.float32), delta
        ctx = self.ctx
        self.extent_fbo.use()
        self.extent_fbo.clear(float(np.float32(light.far)), 0.0, 0.0, 0.0)
        ctx.enable_only(moderngl.BLEND)
        ctx.blend_equation = moderngl.MIN
        set_uniforms(self.extent_prog, u_step=step, u_clip=clip_matrix(light),
                     **view_uniforms(light))
        sim.draw_points(self.extent_prog)
        ext = np.frombuffer(self.extent.read(), np.float32).reshape(self.size, self.size, 2)
        ctx.blend_equation = moderngl.FUNC_ADD
        return deep_opacity_depths(ext[..., 0], -ext[..., 1], self.layers)

    def render(self, sim, light, step: int, positions: np.ndarray) -> np.ndarray:
        """Fill the layers for the particles `sim` holds at `step` (positions [N, 3], read
        back) seen from `light`; returns them [K, S, S], row 0 at t = 0, keeps their d_0 in
        `self.d0` and the uniforms the lookups need in `self.uniforms`."""
        ctx = self.ctx
        d0, delta = self._starts(sim, light, step, positions)
        self.d0 = np.ascontiguousarray(d0, np.float32)
        self.start.write(self.d0.tobytes())
        self.uniforms = dict(u_opacity_step=delta, u_opacity_layers=self.layers,
                             u_opacity_size=self.size)
        self.fbo.use()
        self.fbo.clear(0.0, 0.0, 0.0, 0.0)
        ctx.enable_only(moderngl.BLEND)
        ctx.blend_equation = moderngl.FUNC_ADD
        ctx.blend_func = moderngl.ONE, moderngl.ONE
        self.start.use(START_UNIT)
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
        self.start.use(START_UNIT)
