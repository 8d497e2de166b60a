"""The whole frame in OpenGL 3.3 core: the reference the JAX path is tested against.

`GLRenderer.render_scene` runs MODEL.md pass by pass, as the thesis does on a GPU:

1. particle update by transform feedback (`particle_step.vert`), ping-pong buffers, one
   draw per step fed with the host's noise row for that step;
2. shadow pass: occluders from the light into an R32F target of linear light depth;
3. mesh pass: GL_TRIANGLES_ADJACENCY with SCAO's curvature in the geometry shader,
   Blinn-Phong + PCF + rim + ambient k_a ao(x), colour and view depth as MRT;
4. particle pass: points expanded to billboards in a geometry shader, soft particles,
   external shadow, light falloff and lit gain, SRC_ALPHA/ONE blending into the mesh colour
   and into a zero layer
   (`[smoke] blend = "over"`: sorted back to front on the host, premultiplied, ONE /
   ONE_MINUS_SRC_ALPHA, the zero layer's alpha keeping the transmittance; `"wboit"`:
   unsorted into an accumulation and a weight target, then a composite pass, MODEL.md 8.6).

Every input that is not geometry (frame steps, light per frame, cameras, noise, slots and
phases, tolerances) comes from the host functions both back ends share (`jsmoke._setup`),
so that the two differ only in how they rasterise and round; nothing of the JAX frame
pipeline is imported here. Images come back as float32 numpy arrays,
row 0 the top row; shadow maps in GL's own order, row 0 at t = 0.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from .._camera import View
from .._mesh import MeshPart, SceneMesh, load_meshes
from .._params import PARAM_NAMES, Params, check_params
from .._scene import Scene, SceneError
from .._setup import area_tolerance, camera_view, frame_steps, light_position, light_view
from ._buffer_texture import BufferTexture, set_sampler_unit
from ._context import create_context
from ._glutil import Pool, clip_matrix, f32, light_uniforms, set_uniforms, view_uniforms
from ._opacity import OpacityPass, sampler_units
from ._particles import ParticleSim
from ._shaders import program

try:
    import moderngl
except ImportError:  # create_context() reports it as GLUnavailable, with what to install
    moderngl = None

# Texture units: the shadow map and the opaque depth for sampler2Ds, the corner table for
# the samplerBuffer (two samplers of different types may not share a unit).
_SHADOW_UNIT, _DEPTH_UNIT, _CORNER_UNIT = 0, 1, 2
# The wboit composite's two targets, read after the particle pass: units the particle pass
# has finished with (every pass binds what it reads before it draws).
_ACCUM_UNIT, _WEIGHT_UNIT = 0, 1
# The bounce passes' (MODEL.md 8.7) source and the smoke target, read after the particle pass.
_BOUNCE_SRC_UNIT, _BOUNCE_SMOKE_UNIT = 0, 1


@dataclass
class GLResult:
    """What one `render_scene` call produced; float32 numpy arrays.

    frames [K, H, W, 3] final linear RGB, unclamped, row 0 the top row. smoke [K, H, W, 3]
    the smoke layer alone (particles blended onto zero; zeros without smoke). mesh
    [K, H, W, 3] the opaque pass alone, background where empty (the background everywhere
    without a mesh). depth [K, H, W] the opaque scene's view depth (scene units), the
    camera's `far` where empty. shadow_maps [F, S, S] linear light depth, row 0 at t = 0
    (GL texture order, not flipped), light.far where empty; None when nothing casts a
    shadow (the pass is not built). particles [F, N, 3] world positions at each frame's
    step; None without smoke. K = frames x views, frame-major (as `jsmoke.prepare`):
    frames[k] is frame frame_index[k] from camera view_index[k]; steps[f] the step of frame
    f. transmittance [K, H, W] (blend = over only, else None): the share of the mesh or
    background that the smoke lets through, exp(-density sum kappa f phi). seconds: wall
    time of each pass (ctx.finish() before each clock read). accumulation [K, H, W, 4] and
    revealage [K, H, W] (blend = wboit only, else None; MODEL.md 8.6): channels 0-2 sum_f
    c_f a_f w_f, channel 3 A = sum_f a_f w_f; R = prod_f (1 - a_f).
    """
    frames: np.ndarray
    smoke: np.ndarray
    mesh: np.ndarray
    depth: np.ndarray
    shadow_maps: np.ndarray | None
    particles: np.ndarray | None
    frame_index: tuple
    view_index: tuple
    steps: tuple
    transmittance: np.ndarray | None = None
    seconds: dict = field(default_factory=dict)
    opacity_maps: np.ndarray | None = None   # [F, K, S, S] shadows = opacity (gl/_opacity)
    opacity_starts: np.ndarray | None = None  # [F, S, S] each texel's d_0 of those layers
    accumulation: np.ndarray | None = None
    revealage: np.ndarray | None = None

    def frame_seconds(self, readback: bool = True) -> float:
        """Wall seconds of the frames' own passes: particles, shadow, opacity, mesh, smoke,
        bounce (the passes a scene does not use are 0), with the readback to the host or not; not
        the scene's loading and upload."""
        keys = FRAME_PASSES + (("readback",) if readback else ())
        return sum(self.seconds.get(k, 0.0) for k in keys)


#: The passes of a frame, as `GLResult.seconds` names them.
FRAME_PASSES = ("particles", "shadow", "opacity", "mesh", "smoke", "bounce")


def param_values(scene: Scene, params=None) -> dict[str, float]:
    """The fitted parameters as floats: the scene's, replaced by `params` (a jsmoke.Params
    or a dict of some of PARAM_NAMES); checked by the parameters' one rule."""
    values = scene.param_values()
    if params is None:
        pass
    elif isinstance(params, Params):
        values = params.as_dict()
    elif isinstance(params, Mapping):
        values.update(params)
    else:
        raise TypeError(f"params must be a jsmoke.Params or a dict, got {type(params).__name__}")
    checked = check_params(values)
    return {k: checked[k] for k in PARAM_NAMES}


class _PartDraw:
    """One MeshPart on the GPU: its vertices, with the adjacency index buffer (mesh pass)
    and the triangle one (shadow pass), and its per-part uniforms."""

    def __init__(self, ctx, pool: Pool, part: MeshPart, scao_mode: str, mesh_prog,
                 shadow_prog):
        self.part = part
        vbo = pool(ctx.buffer(f32(part.vertices).tobytes()))
        adj = pool(ctx.buffer(np.ascontiguousarray(part.adjacency, np.int32).tobytes()))
        tri = pool(ctx.buffer(np.ascontiguousarray(part.faces, np.int32).tobytes()))
        self.mesh_vao = pool(ctx.vertex_array(mesh_prog, [(vbo, "3f", "in_pos")], adj, 4))
        self.shadow_vao = pool(ctx.vertex_array(shadow_prog, [(vbo, "3f", "in_pos")], tri, 4))
        s = part.settings
        self.casts_shadow = s.casts_shadow
        self.uniforms = dict(
            u_face_offset=part.start,
            # 0: scao = false (x = 0); 1: flat, the GS's own H_f; 2: smooth, the host's x
            u_scao_mode=0 if not s.scao else (1 if scao_mode == "flat" else 2),
            u_scao_scale=part.scale, u_area_tol=area_tolerance(part.vertices),
            u_albedo=f32(s.albedo), u_specular=s.specular, u_shininess=s.shininess,
            u_rim=f32(s.rim if s.rim is not None else (0.0, 0.0, 0.0)))


class _Targets:
    """The render targets of one call. Mesh pass: colour (RGBA32F) and view depth (R32F)
    as MRT over a depth buffer. Particle pass: the same colour texture (so the smoke blends
    onto the mesh: the final frame) beside a second RGBA32F cleared to zero (the smoke
    layer alone). Shadow pass: R32F linear light depth over its own depth buffer.

    Each differently-cleared texture also has a framebuffer of its own, since
    moderngl's clear() sets every attachment of a framebuffer to one value.

    wboit (MODEL.md 8.6): an accumulation and a weight target (RGBA32F), the particle
    pass's in place of the colour and smoke ones; one blend state serves both (GL 3.3 has
    no per-attachment blend functions): colour ONE, ONE, alpha ZERO, ONE_MINUS_SRC_ALPHA, so
    the revealage is each target's alpha."""

    def __init__(self, ctx, pool: Pool, width: int, height: int, shadow_size: int | None,
                 wboit: bool = False, bounce: bool = False):
        tex = lambda size, comps: pool(ctx.texture(size, comps, dtype="f4"))
        self.color = tex((width, height), 4)
        self.depth = tex((width, height), 1)
        self.smoke = tex((width, height), 4)
        self.mesh_fbo = pool(ctx.framebuffer(
            [self.color, self.depth], pool(ctx.depth_renderbuffer((width, height)))))
        self.depth_fbo = pool(ctx.framebuffer([self.depth]))
        self.splat_fbo = pool(ctx.framebuffer([self.color, self.smoke]))
        self.smoke_fbo = pool(ctx.framebuffer([self.smoke]))
        if shadow_size:
            self.shadow = tex((shadow_size, shadow_size), 1)
            self.shadow_fbo = pool(ctx.framebuffer(
                [self.shadow], pool(ctx.depth_renderbuffer((shadow_size, shadow_size)))))
        else:  # the shaders still declare the sampler: give it a complete texture
            self.shadow = pool(ctx.texture((1, 1), 1, f32([1.0]).tobytes(), dtype="f4"))
            self.shadow_fbo = None
        read = [self.color, self.depth, self.smoke, self.shadow]
        if bounce:   # the mesh colour blurred along x, then the frame it is added onto
            self.bounce = tex((width, height), 4)
            self.bounce_fbo = pool(ctx.framebuffer([self.bounce]))
            self.color_fbo = pool(ctx.framebuffer([self.color]))
            read.append(self.bounce)
        if wboit:
            self.accum = tex((width, height), 4)
            self.weight = tex((width, height), 4)
            self.wboit_fbo = pool(ctx.framebuffer([self.accum, self.weight]))
            read += [self.accum, self.weight]
        for t in read:
            t.filter = (moderngl.NEAREST, moderngl.NEAREST)  # read by texelFetch only


def _read_rgb(tex, w: int, h: int) -> np.ndarray:
    """RGBA32F texture -> [H, W, 3], row 0 the top row (GL's rows run bottom-up)."""
    return np.frombuffer(tex.read(), np.float32).reshape(h, w, 4)[::-1, :, :3]


def _read_alpha(tex, w: int, h: int) -> np.ndarray:
    return np.frombuffer(tex.read(), np.float32).reshape(h, w, 4)[::-1, :, 3]


def back_to_front(cam: View, positions: np.ndarray) -> np.ndarray:
    """Particle indices [N] in drawing order for blend = over: by view depth, farthest
    first; of equal depths the higher index first, so that the lower one ends in front
    (MODEL.md 8.1). Depth in float64 from the float32 positions."""
    z = (np.asarray(positions, np.float64) - np.asarray(cam.eye, np.float64)) \
        @ np.asarray(cam.forward, np.float64)
    return np.lexsort((np.arange(len(z)), z))[::-1].astype(np.int32)


def falloff_d2(light: View, target) -> float:
    """|target - p_L|^2 of falloff.glsl, formed in float32 from the light's float32 eye as
    the JAX path forms it."""
    d0 = f32(target) - f32(light.eye)
    return float(np.sum(d0 * d0, dtype=np.float32))


def factor_uniforms(light: View, settings) -> dict:
    """falloff.glsl's uniforms for this frame's light view (settings: the scene's
    LightSettings, whose `forms_factor` holds): F_dist's switch and |target - p_L|^2, and
    the spot cone's axis, cosines, cutoff and inverse width, the angles formed from the
    degrees in float64 and rounded once to float32 as the JAX path rounds them."""
    u = dict(u_falloff_dist=settings.falloff != "none",
             u_falloff_d2=falloff_d2(light, settings.target))
    angles = settings.spot_angles()
    u["u_spot"] = angles is not None
    if angles is not None:
        c, b = np.radians(angles[0]), np.radians(angles[1])
        a = (f32(settings.target) - f32(light.eye)).astype(np.float64)
        u.update(u_spot_axis=f32(a / np.linalg.norm(a)), u_spot_cos_cutoff=float(f32(np.cos(c))),
                 u_spot_cos_beam=float(f32(np.cos(b))), u_spot_cutoff=float(f32(c)),
                 u_spot_inv_width=float(f32(1.0 / (c - b))) if c > b else 0.0)
    return u


def _read_r(tex, w: int, h: int) -> np.ndarray:
    return np.frombuffer(tex.read(), np.float32).reshape(h, w)[::-1]


class _Clock:
    """Wall time per pass; ctx.finish() before each reading, so a pass is charged for its
    own GPU work."""

    def __init__(self, ctx, keys):
        self.ctx = ctx
        self.seconds = dict.fromkeys(keys, 0.0)

    def __call__(self, key):
        clock = self

        class _Span:
            def __enter__(self):
                self.t = time.perf_counter()

            def __exit__(self, *exc):
                clock.ctx.finish()
                clock.seconds[key] += time.perf_counter() - self.t

        return _Span()


class GLRenderer:
    """The OpenGL reference back end. Holds one moderngl context (EGL, OpenGL >= 3.3 core)
    and its compiled programs: create once, render many scenes, then `release()` (or use it
    as a context manager). Raises GLUnavailable when no context can be made."""

    def __init__(self):
        self.ctx = create_context()
        ctx = self.ctx
        try:
            self._step = program(ctx, "particle_step.vert", varyings=("out_pos", "out_vel"))
            self._shadow = program(ctx, "shadow.vert", "shadow.frag")
            self._mesh = program(ctx, "mesh.vert", "mesh.frag", "mesh.geom")
            self._scao = program(ctx, "mesh.vert", geometry="scao_debug.geom",
                                 varyings=("t_curvature",))
            self._splat = program(ctx, "splat.vert", "splat.frag", "splat.geom")
            set_uniforms(self._mesh, u_shadow_map=_SHADOW_UNIT)
            set_sampler_unit(self._mesh, "u_corners", _CORNER_UNIT)
            set_uniforms(self._splat, u_shadow_map=_SHADOW_UNIT, u_scene_depth=_DEPTH_UNIT)
            self._opacity = program(ctx, "opacity.vert", "opacity.frag", "opacity.geom")
            self._opacity_extent = program(ctx, "opacity.vert", "opacity_extent.frag",
                                           "opacity.geom")
            set_uniforms(self._mesh, **sampler_units())
            set_uniforms(self._splat, **sampler_units())
            self._composite = program(ctx, "wboit_composite.vert", "wboit_composite.frag")
            set_uniforms(self._composite, u_accum=_ACCUM_UNIT, u_weight=_WEIGHT_UNIT)
            self._fullscreen = ctx.vertex_array(self._composite, [])
            self._bounce = program(ctx, "wboit_composite.vert", "bounce.frag")
            set_uniforms(self._bounce, u_src=_BOUNCE_SRC_UNIT, u_smoke=_BOUNCE_SMOKE_UNIT)
            self._bounce_triangle = ctx.vertex_array(self._bounce, [])
            # Draw calls, transform feedback included, need a complete framebuffer bound;
            # a standalone EGL context has none of its own.
            self._idle_fbo = ctx.framebuffer([ctx.renderbuffer((1, 1))])
        except Exception:
            ctx.release()
            raise

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()

    def release(self):
        if self.ctx is not None:
            self.ctx.release()
            self.ctx = None

    @property
    def info(self) -> str:
        """The GL renderer and version, e.g. 'llvmpipe (LLVM 15.0.6, 256 bits) / 4.5 ...'."""
        return f"{self.ctx.info['GL_RENDERER']} / {self.ctx.info['GL_VERSION']}"

    # --- single stages, for tests and inspection ---------------------------------------

    def face_curvature(self, part: MeshPart) -> np.ndarray:
        """H_f per face [F] float32 (1 / scene length) as the mesh pass's geometry shader
        computes it, captured by transform feedback (scao_debug.geom calls the same GLSL
        function as mesh.geom)."""
        ctx, pool = self.ctx, Pool()
        try:
            self._idle_fbo.use()
            vbo = pool(ctx.buffer(f32(part.vertices).tobytes()))
            adj = pool(ctx.buffer(np.ascontiguousarray(part.adjacency, np.int32).tobytes()))
            vao = pool(ctx.vertex_array(self._scao, [(vbo, "3f", "in_pos")], adj, 4))
            out = pool(ctx.buffer(reserve=max(len(part.faces), 1) * 4))
            set_uniforms(self._scao, u_area_tol=area_tolerance(part.vertices))
            vao.transform(out, mode=moderngl.TRIANGLES_ADJACENCY, vertices=part.adjacency.size)
            return np.frombuffer(out.read(), np.float32)[:len(part.faces)].copy()
        finally:
            pool.release()

    def simulate(self, scene: Scene, frames: int | None = None) -> np.ndarray:
        """Particle positions [F, N, 3] at each frame's step (`_particles.frame_steps`), by
        transform feedback alone."""
        if scene.smoke is None:
            raise SceneError(f"{scene.path}: the scene has no smoke")
        nframes = scene.render.frames if frames is None else int(frames)
        pool = Pool()
        try:
            self._idle_fbo.use()
            sim = ParticleSim(self.ctx, pool, self._step, self._splat, scene.smoke,
                              scene.render, nframes)
            out = []
            for n in frame_steps(scene.render, nframes):
                sim.advance_to(int(n))
                out.append(sim.positions())
            return np.stack(out)
        finally:
            pool.release()

    # --- the passes ----------------------------------------------------------------------

    def _shadow_pass(self, tg: _Targets, parts, light: View):
        """Occluders from the light: linear light depth, nearest wins, `far` where empty."""
        ctx = self.ctx
        tg.shadow_fbo.use()
        tg.shadow_fbo.clear(float(light.far), 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable_only(moderngl.DEPTH_TEST)  # and no culling: GL's default, and MODEL's
        ctx.depth_func = "<"
        set_uniforms(self._shadow, u_clip=clip_matrix(light), **view_uniforms(light))
        for pd in parts:
            if pd.casts_shadow:
                pd.shadow_vao.render(moderngl.TRIANGLES)

    def _mesh_pass(self, tg: _Targets, parts, tbo, cam: View, background):
        """Clear to the background and the camera's far, then draw every part (if any)."""
        ctx = self.ctx
        tg.mesh_fbo.use()
        tg.mesh_fbo.clear(*background, 1.0, depth=1.0)
        tg.depth_fbo.clear(float(cam.far), 0.0, 0.0, 0.0)
        if not parts:
            return
        tg.mesh_fbo.use()
        ctx.enable_only(moderngl.DEPTH_TEST)
        ctx.depth_func = "<"
        tg.shadow.use(_SHADOW_UNIT)
        tbo.use(_CORNER_UNIT)
        set_uniforms(self._mesh, u_clip=clip_matrix(cam), **view_uniforms(cam))
        for pd in parts:
            set_uniforms(self._mesh, **pd.uniforms)
            pd.mesh_vao.render(moderngl.TRIANGLES_ADJACENCY)

    def _wboit_pass(self, tg: _Targets, sim: ParticleSim, cam: View, step: int):
        """blend = wboit (MODEL.md 8.6): the billboards in the system's order, no sort, into
        the accumulation and weight targets (colour ONE, ONE; alpha, cleared to 1, ZERO,
        ONE_MINUS_SRC_ALPHA: the revealage); then the composite, one triangle over the
        viewport, (accum / max(A, eps), R) blended ONE_MINUS_SRC_ALPHA, SRC_ALPHA onto the
        mesh colour and onto a zero smoke layer (alpha: R)."""
        ctx = self.ctx
        tg.wboit_fbo.clear(0.0, 0.0, 0.0, 1.0)
        tg.wboit_fbo.use()
        ctx.enable_only(moderngl.BLEND)
        ctx.blend_equation = moderngl.FUNC_ADD
        ctx.blend_func = (moderngl.ONE, moderngl.ONE, moderngl.ZERO,
                          moderngl.ONE_MINUS_SRC_ALPHA)
        tg.shadow.use(_SHADOW_UNIT)
        tg.depth.use(_DEPTH_UNIT)
        set_uniforms(self._splat, u_step=step, u_clip=clip_matrix(cam), u_over=False,
                     u_wboit=True, **view_uniforms(cam))
        sim.splat_vao.render(moderngl.POINTS, vertices=sim.n)
        tg.smoke_fbo.clear(0.0, 0.0, 0.0, 0.0)
        tg.splat_fbo.use()
        ctx.blend_func = (moderngl.ONE_MINUS_SRC_ALPHA, moderngl.SRC_ALPHA, moderngl.ONE,
                          moderngl.ZERO)
        tg.accum.use(_ACCUM_UNIT)
        tg.weight.use(_WEIGHT_UNIT)
        self._fullscreen.render(moderngl.TRIANGLES, vertices=3)

    def _bounce_pass(self, tg: _Targets, compose: bool):
        """[smoke] bounce (MODEL.md 8.7), one axis of the blur: the mesh colour along x into
        the bounce target (after the mesh pass), or that along y times b rho_s (1 - T) added
        onto the frame (compose, after the smoke pass: blend ONE, ONE)."""
        ctx = self.ctx
        if compose:
            tg.color_fbo.use()
            ctx.enable_only(moderngl.BLEND)
            ctx.blend_equation = moderngl.FUNC_ADD
            ctx.blend_func = moderngl.ONE, moderngl.ONE
            tg.bounce.use(_BOUNCE_SRC_UNIT)
            tg.smoke.use(_BOUNCE_SMOKE_UNIT)
        else:
            tg.bounce_fbo.use()
            ctx.enable_only(moderngl.NOTHING)
            tg.color.use(_BOUNCE_SRC_UNIT)
        set_uniforms(self._bounce, u_axis=1 if compose else 0, u_compose=compose)
        self._bounce_triangle.render(moderngl.TRIANGLES, vertices=3)

    def _smoke_pass(self, tg: _Targets, sim: ParticleSim, cam: View, step: int,
                    positions: np.ndarray | None = None):
        """Billboards blended SRC_ALPHA, ONE onto the mesh colour and onto zero; with
        `positions` [N, 3] (blend = over), drawn back to front (`back_to_front`),
        premultiplied, ONE / ONE_MINUS_SRC_ALPHA, the smoke layer's alpha starting at 1 and
        multiplied by 1 - opacity (ZERO / ONE_MINUS_SRC_ALPHA): the transmittance."""
        ctx = self.ctx
        over = positions is not None
        tg.smoke_fbo.clear(0.0, 0.0, 0.0, 1.0 if over else 0.0)
        tg.splat_fbo.use()
        ctx.enable_only(moderngl.BLEND)
        ctx.blend_equation = moderngl.FUNC_ADD
        if over:
            ctx.blend_func = (moderngl.ONE, moderngl.ONE_MINUS_SRC_ALPHA, moderngl.ZERO,
                              moderngl.ONE_MINUS_SRC_ALPHA)
        else:
            ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE
        tg.shadow.use(_SHADOW_UNIT)
        tg.depth.use(_DEPTH_UNIT)
        set_uniforms(self._splat, u_step=step, u_clip=clip_matrix(cam), u_over=over,
                     u_wboit=False, **view_uniforms(cam))
        if over:
            sim.draw_sorted(back_to_front(cam, positions))
        else:
            sim.splat_vao.render(moderngl.POINTS, vertices=sim.n)

    # --- the frame ---------------------------------------------------------------------

    def render_scene(self, scene: Scene, params=None, frames: int | None = None,
                     views: tuple | None = None, mesh: SceneMesh | None = None) -> GLResult:
        """Render `frames` frames (default scene.render.frames) from cameras `views`
        (default all) of a scene, every pass on the GPU; see GLResult for what comes back.
        params: jsmoke.Params, a dict of (some of) PARAM_NAMES, or None for the scene's
        [params]. mesh: the scene's SceneMesh if already loaded (else loaded here)."""
        t_start = time.perf_counter()
        clock = _Clock(self.ctx, ("load", "upload") + FRAME_PASSES + ("readback",))
        ctx = self.ctx
        r = scene.render
        nframes = r.frames if frames is None else int(frames)
        if nframes < 1:
            raise SceneError(f"{scene.path}: frames must be >= 1")
        views = tuple(range(len(scene.cameras))) if views is None else tuple(views)
        pv = param_values(scene, params)
        with clock("load"):
            if mesh is None and scene.meshes:
                mesh = load_meshes(scene.meshes, r.scao_mode, scene.path)

        # the same host inputs as jsmoke.prepare: steps, light per frame, cameras
        steps = tuple(int(n) for n in frame_steps(r, nframes))
        still = scene.light.orbit is None
        lpos = [light_position(scene, n) for n in steps]
        lviews = [light_view(scene, lpos[0 if still else f]) for f in range(nframes)]
        cams = {v: camera_view(scene, v) for v in views}
        has_shadow = mesh is not None and bool(np.any(mesh.casts_shadow))
        smoke = scene.smoke
        size = scene.light.shadow_map_size
        w, h = r.width, r.height
        intensity = f32(scene.light.intensity)
        background = tuple(float(c) for c in f32(r.background))
        falloff = scene.light.forms_factor   # F: inverse-square falloff, a spot cone, or both

        kk = nframes * len(views)
        over = smoke is not None and smoke.blend == "over"
        wboit = smoke is not None and smoke.blend == "wboit"
        out = GLResult(
            frames=np.empty((kk, h, w, 3), np.float32),
            smoke=np.zeros((kk, h, w, 3), np.float32),
            mesh=np.empty((kk, h, w, 3), np.float32),
            depth=np.empty((kk, h, w), np.float32),
            shadow_maps=np.empty((nframes, size, size), np.float32) if has_shadow else None,
            particles=np.empty((nframes, smoke.count, 3), np.float32) if smoke else None,
            frame_index=tuple(f for f in range(nframes) for _ in views),
            view_index=tuple(v for _ in range(nframes) for v in views),
            steps=steps,
            transmittance=np.empty((kk, h, w), np.float32) if over else None,
            accumulation=np.empty((kk, h, w, 4), np.float32) if wboit else None,
            revealage=np.empty((kk, h, w), np.float32) if wboit else None)

        pool = Pool()
        try:
            with clock("upload"):
                self._idle_fbo.use()
                bounce = over and smoke.bounce > 0
                tg = _Targets(ctx, pool, w, h, size if has_shadow else None, wboit, bounce)
                if bounce:
                    sigma = float(smoke.bounce) * h   # as RenderConfig.bounce_px
                    set_uniforms(self._bounce, u_sigma=sigma, u_radius=int(np.ceil(3.0 * sigma)),
                                 u_gain=pv["bounce_gain"], u_albedo=f32(smoke.albedo))
                parts, tbo = [], None
                if mesh is not None:
                    corners = np.concatenate([mesh.normals.reshape(-1, 3),
                                              mesh.scao_x.reshape(-1, 1)], axis=1)
                    tbo = pool(BufferTexture(ctx, corners))
                    parts = [_PartDraw(ctx, pool, p, r.scao_mode, self._mesh, self._shadow)
                             for p in mesh.parts]
                sim = opac = None
                if smoke is not None and smoke.shadows == "opacity":   # MODEL.md 8.4
                    opac = OpacityPass(ctx, pool, self._opacity, self._opacity_extent, smoke,
                                       r.dt, smoke.opacity_map_size, smoke.opacity_layers,
                                       smoke.opacity_maps == "deep")
                    size_o = smoke.opacity_map_size
                    out.opacity_maps = np.empty((nframes, smoke.opacity_layers, size_o,
                                                 size_o), np.float32)
                    out.opacity_starts = np.empty((nframes, size_o, size_o), np.float32)
                # where the splat shaders look a fragment's shadow up: 1 at w (FS), 2 at the
                # centre (VS), 3 at w_beta (FS); 0 where nothing is looked up
                where = {"pixel": 1, "center": 2, "blend": 3}[r.shadow_mode]
                mode = where if opac else 0
                set_uniforms(self._mesh, u_has_opacity=opac is not None, u_density=pv["density"])
                if smoke is not None:
                    sim = ParticleSim(ctx, pool, self._step, self._splat, smoke, r, nframes)
                    lit_mode = where if has_shadow else 0
                    falloff_mode = where if falloff else 0
                    set_uniforms(
                        self._splat, u_life_steps=sim.life_steps, u_dt=float(np.float32(r.dt)),
                        u_radius0=smoke.radius, u_growth=smoke.growth, u_fade_in=smoke.fade_in,
                        u_fade_out=smoke.fade_out, u_lifetime=smoke.lifetime,
                        u_fade_distance=smoke.soft_fade_distance, u_density=pv["density"],
                        u_smoke_ambient=pv["smoke_ambient"], u_smoke_albedo=f32(smoke.albedo),
                        u_light_intensity=intensity, u_softness=pv["softness"],
                        u_lit_mode=lit_mode, u_falloff_mode=falloff_mode,
                        u_shadow_blend=r.shadow_blend if r.shadow_mode == "blend" else 0.0,
                        u_lit_gain=pv["lit_gain"],
                        u_one_sided=r.soft_weight == "one_sided", u_opacity_mode=mode)
                set_uniforms(self._mesh, u_light_intensity=intensity, u_has_shadow=has_shadow,
                             u_falloff=falloff,
                             u_scao_ambient=pv["scao_ambient"], u_scao_gain=pv["scao_gain"],
                             u_scao_ridge=pv["scao_ridge"])

            k = 0
            for f in range(nframes):
                if sim is not None:
                    with clock("particles"):
                        self._idle_fbo.use()
                        sim.advance_to(steps[f])
                    with clock("readback"):
                        out.particles[f] = sim.positions()

                lu = light_uniforms(lviews[f], size, scene.light.bias)
                if falloff:
                    lu.update(factor_uniforms(lviews[f], scene.light))
                set_uniforms(self._mesh, u_light_pos=f32(lpos[f]), **lu)
                set_uniforms(self._splat, **lu)
                if has_shadow and (f == 0 or not still):
                    with clock("shadow"):
                        self._shadow_pass(tg, parts, lviews[f])
                    with clock("readback"):
                        out.shadow_maps[f] = np.frombuffer(
                            tg.shadow.read(), np.float32).reshape(size, size)
                elif has_shadow:
                    out.shadow_maps[f] = out.shadow_maps[0]
                if opac is not None:
                    with clock("opacity"):
                        out.opacity_maps[f] = opac.render(sim, lviews[f], steps[f],
                                                          out.particles[f])
                        out.opacity_starts[f] = opac.d0
                        set_uniforms(self._mesh, **opac.uniforms)
                        set_uniforms(self._splat, **opac.uniforms)
                        opac.use()

                for v in views:
                    with clock("mesh"):
                        self._mesh_pass(tg, parts, tbo, cams[v], background)
                    with clock("readback"):
                        out.mesh[k] = _read_rgb(tg.color, w, h)
                        out.depth[k] = _read_r(tg.depth, w, h)
                    if bounce:
                        with clock("bounce"):
                            self._bounce_pass(tg, compose=False)
                    if sim is not None:
                        with clock("smoke"):
                            if wboit:
                                self._wboit_pass(tg, sim, cams[v], steps[f])
                            else:
                                self._smoke_pass(tg, sim, cams[v], steps[f],
                                                 out.particles[f] if over else None)
                        if bounce:
                            with clock("bounce"):
                                self._bounce_pass(tg, compose=True)
                        with clock("readback"):
                            out.frames[k] = _read_rgb(tg.color, w, h)
                            out.smoke[k] = _read_rgb(tg.smoke, w, h)
                            if over:
                                out.transmittance[k] = _read_alpha(tg.smoke, w, h)
                            if wboit:
                                acc = np.frombuffer(tg.accum.read(), np.float32).reshape(
                                    h, w, 4)[::-1]
                                out.accumulation[k, ..., :3] = acc[..., :3]
                                out.accumulation[k, ..., 3] = _read_rgb(tg.weight, w, h)[..., 0]
                                out.revealage[k] = acc[..., 3]
                    else:
                        out.frames[k] = out.mesh[k]
                    k += 1
        finally:
            self._idle_fbo.use()
            pool.release()
        out.seconds = dict(clock.seconds, total=time.perf_counter() - t_start)
        return out
