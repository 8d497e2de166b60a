"""The real-time frame loop: one jit-compiled step, particle state in, next state and the
frame out, everything on the device.

`prepare` computes every frame's fixed inputs up front, for a fit that renders the same
frames many times. A viewer renders each frame once, as it comes: `FrameLoop.step(state)`
runs the frame's particle steps, sorts the particles into their footprint classes, draws the
shadow map when the light moves, shades the mesh, splats the smoke and composites, in one
program, and returns the next state with the image. What no frame changes is computed once
in `make_loop`: the camera's G-buffer, the mesh arrays, the shadow map of a still light, the
footprint classes' sizes, and the particles' noise, uploaded as one table (the same numbers
`prepare` and the GL path use, so that frame k of the loop is frame k of `prepare`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _opacity, _tile_splat
from . import _particles as particles
from ._falloff import lit_and_falloff, target_of
from ._frame import FrameData, RenderConfig, SmokeFrame, render_config, resolve_layout
from ._mesh import load_meshes
from ._over import needs_fragments, scan_lit_sum
from ._params import Params
from ._prepare import footprint_classes, gbuffers, mesh_arrays
from ._raster import shadow_map, tile_counts
from ._render import render
from ._scene import Scene, SceneError
from ._setup import camera_view, draw_noise, frame_steps, light_position, light_view
from ._shading import mesh_layer
from ._shadow import splat_weight
from ._splat import footprint_px, splat_sum


class LoopState(NamedTuple):
    """particles: the system after frame `frame`'s last step; frame: int32 [] index of the
    next frame to draw; overflow: int32 [] the `OVERFLOW` bits of every budget that some
    frame so far outgrew (0: every frame drawn whole)."""
    particles: particles.ParticleState
    frame: jax.Array
    overflow: jax.Array


#: The step's static sizes are measured ahead from `prepare`'s simulation of the same
#: particles; the step's own simulation matches it to float rounding, which can carry a
#: particle across a footprint class's edge or a screen tile's. Each bit is a size some
#: frame outgrew where the step draws with it, which would drop or clip particles:
#: `FrameLoop.check` raises instead. (A moving light's shadow-map tile budget is measured
#: from the same host views and triangles the step rasterises, by the same formulas; it is
#: not checked in the step.)
OVERFLOW = {1: "a footprint class's slots", 2: "the largest footprint class's patch",
            4: "the screen tiles' pair slots", 8: "the screen tiles' work items",
            16: "a light footprint class's slots", 32: "the light's largest footprint class"}


class LoopBudgetError(RuntimeError):
    """A frame of the compiled loop outgrew a size measured ahead (`OVERFLOW`)."""


@dataclass(frozen=True, eq=False)
class FrameLoop:
    """A compiled frame step for one scene and camera: `step(state) -> (state, image [H, W,
    3] linear RGB)`; `initial` is the state before frame 0 (after the warm-up); tile_kernel:
    whether the step sums the screen tiles by the kernel (`_tile_splat_gpu`; False where
    the layout asks for it but the scene has what it does not compute: a spot cone,
    opacity maps)."""
    scene: Scene
    cfg: RenderConfig
    frames: int
    initial: LoopState
    step: object        # `BoundStep`: (params, state) -> (state, image), jitted
    tile_kernel: bool = False

    def run(self, params: Params, state: LoopState | None = None):
        """Yield each frame [H, W, 3] (device array) in order, frames in all; raises
        `LoopBudgetError` before yielding a frame that was not drawn whole. Frame k + 1 is
        dispatched before frame k is checked (which waits for it), so that the device
        draws the next frame while the caller writes this one."""
        # (the step takes `done` before `check` reads its flags: a step that donated its
        # state's buffers would need the check first)
        st = self.initial if state is None else state
        left = int(self.frames) - int(st.frame)
        if left <= 0:
            return
        st, img = self.step(params, st)
        for k in range(left):
            done, shown = st, img
            if k + 1 < left:
                st, img = self.step(params, st)
            self.check(done)
            yield shown

    def describe(self) -> str:
        """The layout's line (`Layout.describe`), saying where this scene's loop does not
        sum the tiles by the kernel that the layout names."""
        lay = self.cfg.layout
        if lay.uncached_splat != "kernel" or self.tile_kernel:
            return lay.describe()
        if self.cfg.blend == "additive":
            # the loop sums by the scan: say so, with the scan's sizes, not the kernel's
            return (replace(lay, uncached_splat="tiles").describe() +
                    " (not the layout's kernel: it takes the additive rung's float32 sums "
                    "without a spot cone or opacity maps)")
        # over and wboit draw their fragments their own way: no tile splat at all
        return lay.describe(f"the {self.cfg.blend} blend's own sums (the tile splat is the "
                            "additive rung's)")

    def check(self, state: LoopState):
        """Raise `LoopBudgetError` when some frame up to `state` outgrew a size measured
        ahead (waits for that frame)."""
        bits = int(state.overflow)
        if bits:
            what = ", ".join(v for k, v in OVERFLOW.items() if bits & k)
            raise LoopBudgetError(
                f"frame loop: by frame {int(state.frame) - 1} the particles outgrew {what} "
                "measured ahead for the loop; render without --loop (prepare measures "
                "each frame)")


def _class_slots(cls, buckets):
    """Slot order of a frame's particles by footprint class (stable: ascending index within
    a class, as `_buckets.bucketed`), padded with -1: int32 [M] (traceable); and whether
    every class's members fit its slots (bool [])."""
    n = cls.shape[0]
    out = []
    fits = jnp.asarray(True)
    for k, (_, cap) in enumerate(buckets):
        member = cls == k
        # the first `cap` members in index order; slots past the class's count are -1
        key = jnp.where(member, jnp.arange(n), n + jnp.arange(n))
        idx = jnp.argsort(key)[:cap] if cap <= n else \
            jnp.concatenate([jnp.argsort(key), jnp.full(cap - n, n)])
        count = jnp.sum(member)
        fits = fits & (count <= cap)
        out.append(jnp.where(jnp.arange(cap) < count, idx, -1))
    return jnp.concatenate(out).astype(jnp.int32), fits


def _into_classes(view, height: int, buckets: tuple, pos, radius, fade):
    """The particles sorted into the view's footprint classes, padded with invisible ones at
    the eye (as `_buckets.bucketed`): (pos [M, 3], radius [M], fade [M], order [M]), and the
    `OVERFLOW` bits a frame drawn from these classes sets: 1 where a class has more members
    than slots (the last are dropped), 2 where a live particle's footprint exceeds the
    largest class's patch (it is clipped) (int32 [])."""
    fp = footprint_px(view, height, pos, radius)
    cls = jnp.zeros(fp.shape, jnp.int32)
    for k, (b, _) in enumerate(buckets):   # the smallest class that holds the footprint
        cls = jnp.where(fp <= b - 2, k, cls)
    order, fits = _class_slots(cls, buckets)
    take = jnp.maximum(order, 0)
    pad = order < 0
    # a particle of fade 0 draws nothing, clipped or not
    widest = jnp.max(jnp.where(fade > 0, fp, 0.0))
    bits = jnp.where(fits, 0, 1) | jnp.where(widest > buckets[0][0] - 2, 2, 0)
    return (jnp.where(pad[:, None], view.eye[None], pos[take]), jnp.where(pad, 1.0, radius[take]),
            jnp.where(pad, 0.0, fade[take]), order), bits.astype(jnp.int32)


def make_loop(scene: Scene, frames: int | None = None, view: int = 0,
              layout=None) -> FrameLoop:
    """Everything the frames share, computed once, and the compiled step. layout: a
    `_frame.Layout` (default: `resolve_layout()`, this device's)."""
    r = scene.render
    nframes = r.frames if frames is None else int(frames)
    if nframes < 1:
        raise SceneError(f"{scene.path}: frames must be >= 1")
    mesh = load_meshes(scene.meshes, r.scao_mode, scene.path)
    cfg = render_config(scene, mesh, resolve_layout() if layout is None else layout)
    steps = frame_steps(r, nframes)
    cam = camera_view(scene, view)
    still = scene.light.orbit is None
    light_pos = np.stack([light_position(scene, int(n)) for n in steps])
    gbuf = gbuffers(mesh, {view: cam}, cfg).get(view)
    marr = mesh_arrays(mesh) if mesh is not None else None
    intensity = jnp.asarray(scene.light.intensity, jnp.float32)

    # the shadow map: once for a still light; for a moving one, drawn every frame with a
    # tile budget measured over the frames' light positions
    fixed_map, map_budget, occ = None, None, None
    lay = cfg.layout
    if cfg.has_shadow:
        occ = jnp.asarray(mesh.triangles[mesh.casts_shadow])
        size = scene.light.shadow_map_size
        views = [light_view(scene, light_pos[0 if still else f])
                 for f in range(1 if still else nframes)]
        map_budget = lay.tile_budget(*(tile_counts(v, occ, size, size, bottom_up=True,
                                                   tile=lay.raster_tile) for v in views))
        if still:
            fixed_map = shadow_map(views[0], occ, size, max_per_tile=map_budget,
                                   tile=lay.raster_tile, chunk=lay.raster_chunk)

    # the particles: the footprint classes' sizes from the frames' footprints (as prepare
    # measures them), the noise of every step as one device table
    if scene.smoke is None:
        raise SceneError(f"{scene.path}: the frame loop draws smoke; this scene has none "
                         "(render it with jsmoke render)")
    sm = scene.smoke
    consts = particles.make_consts(sm, r.dt)
    last = int(steps[-1])
    noise = jnp.asarray(draw_noise(sm, r, nframes)) if last > 0 else \
        jnp.zeros((0, sm.count, 3), jnp.float32)
    sim = particles.simulate_jit(consts, noise, warmup=r.warmup_steps,
                                 steps_per_frame=r.steps_per_frame, frames=nframes)
    radius, fade = jax.vmap(lambda s: particles.radius_and_fade(particles.age(s, consts), sm))(sim)
    bound, buckets, _ = footprint_classes(scene, (sim.pos, radius, fade), {view: cam},
                                          [(f, view) for f in range(nframes)])
    cfg = replace(cfg, splat_bound=bound, buckets=buckets)
    # the fragments (over, wboit, opacity maps) are built in the step; their count is bounded
    # by every patch pixel of every slot (prepare measures the frames instead: nothing is
    # measured ahead here)
    capacity = -(-sum(b * b * cap for b, cap in buckets) // 1024) * 1024
    # (wboit's two sums are splatted straight from the particles: `_wboit._direct_sums`)
    if cfg.blend == "over" and needs_fragments(cfg) and not cfg.has_opacity:
        cfg = replace(cfg, over_capacity=capacity)
    if cfg.has_opacity:
        # the light's footprint classes over the frames, as prepare's (`_opacity.light_buckets`)
        lviews = [light_view(scene, light_pos[0 if still else f]) for f in range(nframes)]
        obuckets, _ = _opacity.light_buckets(scene, (sim.pos, radius), lviews)
        cfg = replace(cfg, opacity_buckets=obuckets, opacity_capacity=capacity)
    target = target_of(cfg)
    # the additive rung's sums by screen tiles (`Layout.uncached_splat`): the binning's
    # slots measured over the frames' particles, as the classes' sizes are
    tiles = None
    # the tile sums by one kernel where the layout asks and it applies (`_tile_splat_gpu`,
    # imported here: Pallas's Triton lowering takes 0.17 s to import); its work items hold
    # the layout's kernel_chunk particles, the scan's `_tile_splat.CHUNK`
    tiled = cfg.blend == "additive" and lay.uncached_splat in ("tiles", "kernel")
    by_kernel = tiled and lay.uncached_splat == "kernel" and not cfg.has_opacity
    if by_kernel:
        from . import _tile_splat_gpu
        by_kernel = _tile_splat_gpu.supports(target, sim.pos.dtype)
    if tiled:
        tiles = _tile_splat.measure(
            [(cam, sim.pos[f], radius[f], fade[f]) for f in range(nframes)],
            r.width, r.height, chunk=lay.kernel_chunk if by_kernel else _tile_splat.CHUNK,
            batch=lay.tile_batch, one_scatter=bool(lay.tile_one_scatter))

    def kernel_sums(ps_pos, rad, fad, depth, lview, smap, params, with_lit):
        return _tile_splat_gpu.kernel_sums(
            cam, r.width, r.height, tiles, ps_pos, rad, fad, depth, cfg.soft_fade_distance,
            light=lview, shadow_map=smap, bias=cfg.bias, softness=params.softness,
            one_sided=cfg.soft_weight == "one_sided", target=target, mode=cfg.shadow_mode,
            beta=cfg.shadow_blend, with_lit=with_lit, with_overflow=True,
            interpret=lay.platform != "gpu")

    warm = r.warmup_steps
    spf = r.steps_per_frame
    state0 = particles.initial_state(consts)
    if warm > 0:
        state0 = _advance(consts, state0, noise[:warm])
    initial = LoopState(state0, jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32))
    light_table = jnp.asarray(light_pos, jnp.float32)
    light_views = jax.tree.map(lambda *xs: jnp.stack(xs),
                               *[light_view(scene, light_pos[0 if still else k])
                                 for k in range(nframes)])

    # what the frames share goes into the step as arguments: closed over, each array would be
    # a constant of the program, which XLA folds and copies into it (at 1024^2 the mesh's
    # per-pixel triangle corners, a [1 M, 3, 3] gather of constants folded at compile time)
    data = dict(noise=noise, consts=consts, light_table=light_table, light_views=light_views,
                fixed_map=fixed_map, occ=occ, gbuf=gbuf, marr=marr, intensity=intensity)

    def step(d, params: Params, st: LoopState):
        noise, consts, light_table, light_views, fixed_map, occ, gbuf, marr, intensity = (
            d[k] for k in ("noise", "consts", "light_table", "light_views", "fixed_map", "occ",
                           "gbuf", "marr", "intensity"))
        f = st.frame
        # frame 0 is drawn at the end of the warm-up; frame f > 0 after spf more steps
        if spf > 0 and nframes > 1:
            rows = jax.lax.dynamic_slice_in_dim(
                noise, jnp.asarray(warm, jnp.int32) + (jnp.maximum(f, 1) - 1) * spf, spf)
            moved = _advance(consts, st.particles, rows)
            ps = jax.tree.map(lambda a, b: jnp.where(f > 0, a, b), moved, st.particles)
        else:
            ps = st.particles
        rad, fad = particles.radius_and_fade(particles.age(ps, consts), sm)
        (pos, rr, ff, order), cam_bits = _into_classes(cam, r.height, buckets, ps.pos, rad,
                                                       fad)
        # the camera's classes are drawn from unless the additive sums come by screen tiles
        over = cam_bits if tiles is None else jnp.asarray(0, jnp.int32)

        # the light's path is a table of the frames' positions and views (host float64, as
        # prepare makes them), so that an orbiting light is where prepare puts it
        lpos = light_table[jnp.minimum(f, nframes - 1)]
        lview = jax.tree.map(lambda a: a[jnp.minimum(f, nframes - 1)], light_views)
        smap = fixed_map
        if cfg.has_shadow and fixed_map is None:
            smap = shadow_map(lview, occ, scene.light.shadow_map_size, max_per_tile=map_budget,
                              tile=lay.raster_tile, chunk=lay.raster_chunk)
        maps = None
        if cfg.has_opacity:      # the layers from the light, this frame's (MODEL.md 8.4)
            size = cfg.opacity_size
            (lp, lr, lf, _), lover = _into_classes(lview, size, cfg.opacity_buckets, ps.pos,
                                                   rad, fad)
            over = over | lover * 16
            d0, dstep = _opacity.depths_in_step(lview, size, cfg.opacity_layers,
                                                cfg.opacity_deep, cfg.opacity_buckets, lp, lr,
                                                lf)
            maps = _opacity.OpacityMaps(_opacity.layers(
                lview, size, cfg.opacity_layers, cfg.opacity_buckets, lp, lr, lf, d0, dstep),
                d0, dstep)
        layer = None
        if mesh is not None:
            layer = mesh_layer(cam, r.width, r.height, gbuf, marr, lpos, intensity, lview,
                               smap, cfg.bias, cfg.background, target,
                               split_direct=cfg.has_opacity)
            if cfg.has_opacity:
                layer = _opacity.mesh_opacity(layer, gbuf, marr["triangles"], lview, maps)
        depth = layer.depth if layer is not None else \
            jnp.full((r.height, r.width), cam.far, jnp.float32)
        args = (cam, r.width, r.height, buckets, pos, rr, ff, depth, cfg.soft_fade_distance)
        lit = None
        if cfg.blend == "additive" and (cfg.has_shadow or target is not None
                                        or cfg.has_opacity):
            # the lit sum at these parameters beside the coverage, in one pass over the
            # patches (two passes cost 1.45x as much on a CPU, `_splat.splat_sum`)
            if cfg.has_opacity:
                lit_at = _opacity.direct_lit_at(params, lview, smap, maps, cfg)
            else:
                lit_at = lit_and_falloff(lview, smap, cfg.bias, params.softness,
                                         cfg.soft_weight == "one_sided", target)
            if by_kernel:
                (cov, lit), tbits = kernel_sums(ps.pos, rad, fad, depth, lview, smap, params,
                                                True)
                over = over | tbits * 4
            elif tiles is not None:   # the particles as the system holds them: sums need no class
                (cov, lit), tbits = _tile_splat.tile_sums(
                    cam, r.width, r.height, tiles, ps.pos, rad, fad, depth,
                    cfg.soft_fade_distance, at_points=lit_at, mode=cfg.shadow_mode,
                    beta=cfg.shadow_blend, with_overflow=True)
                over = over | tbits * 4
            else:
                weight = splat_weight(lit_at, pos, cfg.shadow_mode, cfg.shadow_blend)
                cov, lit = splat_sum(*args, chunk_pixels=lay.splat_chunk_pixels,
                                     values=lambda c, pt, sel: (c, c * weight(pt, sel)))
        elif cfg.blend == "over" and (needs_fragments(cfg) or cfg.has_opacity) \
                and lay.over_order == "scan":
            # the coverage and over's lit sum from one depth-ordered scan (`_over`); with
            # opacity maps each fragment's lit side is F lit S
            lit_at = _opacity.direct_lit_at(params, lview, smap, maps, cfg) \
                if cfg.has_opacity else None
            cov, lit = scan_lit_sum(cam, lview, smap, cfg.bias, r.width, r.height, buckets,
                                    pos, rr, ff, order, depth, cfg.soft_fade_distance,
                                    cfg.shadow_mode, params.density, params.softness,
                                    target=target, one_sided=cfg.soft_weight == "one_sided",
                                    beta=cfg.shadow_blend, with_coverage=True, lit_at=lit_at)
        elif tiles is not None:
            cov, tbits = kernel_sums(ps.pos, rad, fad, depth, lview, smap, params, False) \
                if by_kernel else \
                _tile_splat.tile_sums(cam, r.width, r.height, tiles, ps.pos, rad, fad, depth,
                                      cfg.soft_fade_distance, with_overflow=True)
            over = over | tbits * 4
        else:
            cov = splat_sum(*args, chunk_pixels=lay.splat_chunk_pixels)
        frame = FrameData(cam, lview, intensity, layer, smap,
                          SmokeFrame(pos, rr, ff, order, cov, lit_sum=lit), maps)
        img = render(params, frame, cfg)
        return LoopState(ps, f + 1, st.overflow | over), img

    return FrameLoop(scene, cfg, nframes, initial, BoundStep(jax.jit(step), data), by_kernel)


def _advance(consts, state, rows):
    """The particle system after one step per row of noise rows [n, M, 3]."""
    return jax.lax.scan(lambda s, xi: (particles.step(s, xi, consts), None), state, rows)[0]


@dataclass(frozen=True, eq=False)
class BoundStep:
    """`step(params, state) -> (state, image)`: the jitted `fn(data, params, state)` with the
    frames' shared arrays `data` bound as arguments; `lower(params, state)` lowers it."""
    fn: object
    data: dict

    def __call__(self, params, state):
        return self.fn(self.data, params, state)

    def lower(self, params, state):
        return self.fn.lower(self.data, params, state)
