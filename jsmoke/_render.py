"""A frame, end to end: prepare what the fitted parameters don't touch, then render.

`prepare(scene)` runs once per scene: meshes, particle trajectories, shadow maps, camera
G-buffers, the mesh layer and the smoke's coverage. `render(params, frame, cfg)` is the only
thing a solver calls: mesh ambient + alpha-additive smoke, jit-compiled once per scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _fragcache
from . import _particles as P
from ._camera import View, make_view
from ._mesh import SceneMesh, load_meshes
from ._raster import default_tile, rasterize, tile_budget, tile_counts
from ._raster import shadow_map as raster_shadow_map
from ._scene import PARAM_NAMES, Scene, SceneError
from ._shading import MeshLayer, mesh_color, mesh_layer
from ._shadow import shadow_taps, soft_lit
from ._splat import accumulate, check_footprint, coverage, footprint_px, patches
from ._types import Image


class Params(NamedTuple):
    """The fitted parameters, scalars. density: particle opacity; softness: width of the
    external shadow's soft weight (scene units, > 0); smoke_ambient: A_s; scao_ambient: k_a;
    scao_gain: k_c (concavity); scao_ridge: k_r."""
    density: jax.Array
    softness: jax.Array
    smoke_ambient: jax.Array
    scao_ambient: jax.Array
    scao_gain: jax.Array
    scao_ridge: jax.Array

    @classmethod
    def make(cls, dtype=jnp.float32, **values) -> Params:
        missing = [k for k in PARAM_NAMES if k not in values]
        if missing:
            raise ValueError(f"missing parameter(s): {', '.join(missing)}")
        extra = [k for k in values if k not in PARAM_NAMES]
        if extra:
            raise ValueError(f"unknown parameter(s): {', '.join(extra)} "
                             f"(known: {', '.join(PARAM_NAMES)})")
        for k, v in values.items():
            v = float(v)
            if not math.isfinite(v):
                raise ValueError(f"parameter {k} must be finite, got {v}")
            if v < 0 or (k == "softness" and v == 0):
                raise ValueError(f"parameter {k} must be {'> 0' if k == 'softness' else '>= 0'}"
                                 f", got {v}")
        return cls(**{k: jnp.asarray(values[k], dtype) for k in PARAM_NAMES})

    @classmethod
    def from_scene(cls, scene: Scene, dtype=jnp.float32) -> Params:
        return cls.make(dtype, **{k: getattr(scene.params, k) for k in PARAM_NAMES})

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in zip(self._fields, self)}


@dataclass(frozen=True)
class RenderConfig:
    """The static part of a frame: sizes, modes and scene constants (hashable; a change
    recompiles, a change of Params never does)."""
    width: int
    height: int
    splat_bound: int
    shadow_mode: str
    background: tuple
    smoke_albedo: tuple
    bias: float
    soft_fade_distance: float
    has_mesh: bool
    has_smoke: bool
    has_shadow: bool
    buckets: tuple = ()   # ((B, capacity), ...): splat patch size and particle slots per class
    cached: bool = False  # the smoke's fragments are cached (see _fragcache)


class SmokeFrame(NamedTuple):
    """Particles sorted into footprint classes (`RenderConfig.buckets`): class k holds the
    slots [sum of earlier capacities, + capacity_k), padded with invisible particles.

    pos [M, 3] world; radius [M] billboard half-size (scene units); fade [M] life fade f(a);
    order [M] int32 index of the particle in the system (-1 for padding); coverage_sum
    [H, W] sum over fragments of kappa*f*phi (alpha / density), which the ambient part of
    the smoke's colour needs and no parameter but density scales. cache, lit_outside: the
    fragment cache (see `_fragcache`), when `RenderConfig.cached`."""
    pos: jax.Array
    radius: jax.Array
    fade: jax.Array
    order: jax.Array
    coverage_sum: jax.Array
    cache: tuple | None = None
    lit_outside: jax.Array | None = None


class FrameData(NamedTuple):
    """Everything about one frame seen from one camera that the fit does not change."""
    view: View
    light_view: View
    light_intensity: jax.Array        # [3] linear RGB
    mesh: MeshLayer | None
    shadow_map: jax.Array | None      # [S, S] linear light depth, row 0 at t = 0
    smoke: SmokeFrame | None


@dataclass(frozen=True, eq=False)
class Prepared:
    """A prepared scene: frames[k] is frame frame_index[k] seen from camera view_index[k];
    `frames` is a FrameData whose arrays are stacked on a leading axis K."""
    scene: Scene
    cfg: RenderConfig
    frames: FrameData
    frame_index: tuple
    view_index: tuple
    mesh: SceneMesh | None
    steps: tuple
    light_positions: np.ndarray       # [F, 3]

    @property
    def count(self) -> int:
        return len(self.frame_index)

    def frame(self, k: int) -> FrameData:
        return jax.tree.map(lambda a: a[k], self.frames)


def light_position(scene: Scene, step: int) -> np.ndarray:
    """The light at step n: fixed, or on the thesis's circle p_L(t) = c + r(cos wt, 0,
    sin wt) + h up with t = n dt."""
    li = scene.light
    if li.orbit is None:
        return np.asarray(li.position, np.float64)
    o = li.orbit
    t = step * scene.render.dt
    w = o.angular_speed * t
    return np.asarray(o.center) + o.radius * np.array([math.cos(w), 0.0, math.sin(w)]) \
        + o.height * np.array([0.0, 1.0, 0.0])


def light_view(scene: Scene, position) -> View:
    li = scene.light
    try:
        return make_view(position, li.target, li.up, li.fov_deg, 1.0, li.near, li.far)
    except ValueError as e:
        raise SceneError(f"{scene.path}: light: {e}") from None


def camera_view(scene: Scene, index: int = 0) -> View:
    cam = scene.cameras[index]
    r = scene.render
    return make_view(cam.eye, cam.target, cam.up, cam.fov_deg, r.width / r.height, cam.near,
                     cam.far)


def render_config(scene: Scene, mesh: SceneMesh | None) -> RenderConfig:
    r = scene.render
    sm = scene.smoke
    return RenderConfig(
        width=r.width, height=r.height, splat_bound=r.splat_bound, shadow_mode=r.shadow_mode,
        background=tuple(r.background),
        smoke_albedo=tuple(sm.albedo) if sm else (0.0, 0.0, 0.0), bias=scene.light.bias,
        soft_fade_distance=sm.soft_fade_distance if sm else 1.0,
        has_mesh=mesh is not None, has_smoke=sm is not None,
        has_shadow=mesh is not None and bool(np.any(mesh.casts_shadow)))


# --- the per-frame stages (jit-compiled once per scene shape) -----------------------------

def _mesh_arrays(mesh: SceneMesh) -> dict:
    return {k: jnp.asarray(getattr(mesh, k)) for k in
            ("triangles", "normals", "albedo", "specular", "shininess", "rim", "scao_x")}


_raster_jit = jax.jit(rasterize, static_argnames=("width", "height", "max_per_tile",
                                                   "bottom_up", "tile"))
_shadow_jit = jax.jit(raster_shadow_map, static_argnames=("size", "max_per_tile", "tile"))
_mesh_layer_jit = jax.jit(mesh_layer, static_argnames=("width", "height"))


@partial(jax.jit, static_argnums=2)
def _radius_fade(states, consts, smoke):
    """Billboard half-size and life fade [F, N] of the stacked states, from their ages."""
    ages = jax.vmap(P.age, in_axes=(0, None))(states, consts)
    return P.radius_and_fade(ages, smoke)


def splat_sum(view, width, height, buckets, pos, radius, fade, depth, fade_distance,
              weight=None):
    """Sum over particles and fragments of kappa*f*phi [* weight(patches)] as an [H, W] image,
    one footprint class at a time (each with its own patch size B)."""
    total = jnp.zeros((height, width), pos.dtype)
    start = 0
    for bound, cap in buckets:
        sl = slice(start, start + cap)
        pt = patches(view, width, height, bound, pos[sl], radius[sl])
        cov = coverage(pt, fade[sl], depth, fade_distance)
        if weight is not None:
            cov = cov * weight(pt, sl)
        total = total + accumulate(cov, pt.index, width, height)
        start += cap
    return total


_footprint_jit = jax.jit(footprint_px, static_argnames=("height",))
_splat_sum_jit = jax.jit(splat_sum, static_argnames=("width", "height", "buckets"))


def bucket_sizes(bound: int, smallest: int = 8) -> tuple[int, ...]:
    """Patch sizes of the footprint classes: the splat bound, then steps of 1/sqrt(2) (even
    sizes) down to `smallest`. A particle is drawn in the smallest class that holds it: the
    cost is the sum of the particles' class areas rather than N * bound^2, and a class is at
    most twice the area its particles need."""
    sizes = [bound]
    while True:
        nxt = 2 * int(round(sizes[-1] / np.sqrt(2.0) / 2.0))
        if nxt < smallest or nxt >= sizes[-1]:
            break
        sizes.append(nxt)
    return tuple(sizes)


def assign_buckets(footprints: np.ndarray, bound: int):
    """footprints [K, N] px for each prepared item -> (buckets ((B, capacity), ...), class
    [K, N] index into buckets). Capacities are the max over items, rounded up to 8."""
    sizes = bucket_sizes(bound)
    cls = np.zeros(footprints.shape, np.int64)
    for k, b in enumerate(sizes):
        cls = np.where(footprints <= b - 2, k, cls)
    counts = np.stack([(cls == k).sum(1) for k in range(len(sizes))], 1).max(0)
    keep = [k for k in range(len(sizes)) if counts[k] > 0]
    remap = np.full(len(sizes), -1)
    remap[keep] = np.arange(len(keep))
    buckets = tuple((sizes[k], int(-(-counts[k] // 8) * 8)) for k in keep)
    return buckets, remap[cls]


def _bucketed(pos, radius, fade, cls_row, buckets, eye):
    """Reorder one item's particles into its class slots, padding with invisible ones (at
    the eye: view depth 0, culled; fade 0)."""
    idx = []
    for k, (_, cap) in enumerate(buckets):
        members = np.nonzero(cls_row == k)[0]
        idx.append(np.concatenate([members, np.full(cap - len(members), -1)]))
    order = np.concatenate(idx).astype(np.int32)
    take = np.maximum(order, 0)
    pad = order < 0
    pos = np.where(pad[:, None], np.asarray(eye)[None], np.asarray(pos)[take])
    radius = np.where(pad, 1.0, np.asarray(radius)[take])
    fade = np.where(pad, 0.0, np.asarray(fade)[take])
    f = lambda a: jnp.asarray(a, jnp.float32)
    return f(pos), f(radius), f(fade), jnp.asarray(order)


def prepare(scene: Scene, frames: int | None = None, views: tuple | None = None,
            mesh: SceneMesh | None = None) -> Prepared:
    """Compute, once, everything that the fitted parameters do not change.

    frames: number of frames (default scene.render.frames); views: camera indices (default
    all cameras of the scene). Raises SceneError / FootprintError on unusable input."""
    r = scene.render
    nframes = r.frames if frames is None else int(frames)
    if nframes < 1:
        raise SceneError(f"{scene.path}: frames must be >= 1")
    views = tuple(range(len(scene.cameras))) if views is None else tuple(views)
    if mesh is None:
        mesh = load_meshes(scene.meshes, r.scao_mode, scene.path)
    cfg = render_config(scene, mesh)
    steps = tuple(int(n) for n in P.frame_steps(r, nframes))

    # particles: one simulation for all frames
    smoke_states = None
    if scene.smoke is not None:
        sm = scene.smoke
        consts = P.make_consts(sm, r.dt)
        noise = P.draw_noise(sm, r, nframes) if steps[-1] > 0 else \
            np.zeros((0, sm.count, 3), np.float32)
        st = P.simulate_jit(consts, noise, warmup=r.warmup_steps,
                            steps_per_frame=r.steps_per_frame, frames=nframes)
        radius, fade = _radius_fade(st, consts, sm)
        smoke_states = (st.pos, radius, fade)

    # lights and shadow maps: once if the light is still, per frame if it orbits
    lpos = np.stack([light_position(scene, n) for n in steps])
    still = scene.light.orbit is None
    lviews = [light_view(scene, lpos[0 if still else f]) for f in range(nframes)]
    smaps = [None] * nframes
    if cfg.has_shadow:
        occ = jnp.asarray(mesh.triangles[mesh.casts_shadow])
        size = scene.light.shadow_map_size
        uniq = [0] if still else list(range(nframes))
        tile = default_tile()
        cap = tile_budget(*(tile_counts(lviews[f], occ, size, size, bottom_up=True, tile=tile)
                            for f in uniq))
        for f in uniq:
            smaps[f] = _shadow_jit(lviews[f], occ, size, max_per_tile=cap, tile=tile)
        if still:
            smaps = [smaps[0]] * nframes

    marr = _mesh_arrays(mesh) if mesh is not None else None
    cams = {v: camera_view(scene, v) for v in views}
    gbuf = {}
    if mesh is not None:
        tris = jnp.asarray(mesh.triangles)
        for v, cv in cams.items():
            tile = default_tile()
            cap = tile_budget(tile_counts(cv, tris, r.width, r.height, tile=tile))
            gbuf[v] = _raster_jit(cv, tris, width=r.width, height=r.height, max_per_tile=cap,
                                  tile=tile)

    pairs = [(f, v) for f in range(nframes) for v in views]
    if smoke_states is not None:
        fps = []
        for f, v in pairs:
            fp = _footprint_jit(cams[v], r.height, smoke_states[0][f], smoke_states[1][f])
            check_footprint(cams[v], r.height, r.splat_bound, None, None, footprints=fp,
                            where=f"{scene.path}: frame {f}, camera {v}: ")
            fps.append(np.asarray(fp))
        fps = np.stack(fps)
        buckets, classes = assign_buckets(fps, r.splat_bound)
        cfg = replace(cfg, buckets=buckets)

    items = []
    intensity = jnp.asarray(scene.light.intensity, jnp.float32)
    for k, (f, v) in enumerate(pairs):
        cv = cams[v]
        layer = None
        if mesh is not None:
            layer = _mesh_layer_jit(cv, r.width, r.height, gbuf[v], marr,
                                    jnp.asarray(lpos[f], jnp.float32), intensity,
                                    lviews[f], smaps[f], cfg.bias, cfg.background)
        smoke = None
        if smoke_states is not None:
            pos, rad, fade, order = _bucketed(*(a[f] for a in smoke_states), classes[k],
                                              cfg.buckets, cv.eye)
            depth = layer.depth if layer is not None else \
                jnp.full((r.height, r.width), cv.far, jnp.float32)
            cov = _splat_sum_jit(cv, r.width, r.height, cfg.buckets, pos, rad, fade, depth,
                                 cfg.soft_fade_distance)
            smoke = SmokeFrame(pos, rad, fade, order, cov)
        items.append(FrameData(cv, lviews[f], intensity, layer, smaps[f], smoke))
    if cfg.has_shadow and cfg.has_smoke:
        items, cfg = _with_fragment_cache(items, cfg, r.fragment_cache_mb)
    fidx = tuple(f for f, _ in pairs)
    vidx = tuple(v for _, v in pairs)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *items)
    return Prepared(scene, cfg, stacked, fidx, vidx, mesh, steps, lpos)


def fragment_args(fr: FrameData, cfg: RenderConfig) -> tuple:
    """The arguments of `_fragcache.count` / `build` for one prepared item."""
    return (fr.view, fr.light_view, fr.shadow_map, cfg.bias, cfg.width, cfg.height,
            cfg.buckets, fr.smoke.pos, fr.smoke.radius, fr.smoke.fade, fr.mesh.depth,
            cfg.soft_fade_distance, cfg.shadow_mode)


def _with_fragment_cache(items, cfg: RenderConfig, budget_mb):
    """Attach the fragment cache to every item when its estimate fits the budget."""
    args = lambda fr: fragment_args(fr, cfg)
    per_pixel = [np.asarray(_fragcache.count_jit(*args(fr))) for fr in items]
    capacity = max(-(-max(int(c.sum()) for c in per_pixel) // 1024) * 1024, 1024)
    slab = None
    nbytes = capacity * _fragcache.bytes_per_fragment(cfg.shadow_mode)
    if cfg.shadow_mode == "pixel" and jax.default_backend() == "cpu":
        slab = _fragcache.slab_size(per_pixel)   # (L, S); the GPU has a kernel for flat
        nbytes = _fragcache.slab_bytes(*slab)
    mb = len(items) * nbytes / 2**20
    if mb > _fragcache.budget_mb(budget_mb):
        return items, cfg
    out = []
    for fr in items:
        cache, lit_outside = _fragcache.build_jit(*args(fr), capacity=capacity, slab=slab)
        out.append(fr._replace(smoke=fr.smoke._replace(cache=cache, lit_outside=lit_outside)))
    return out, replace(cfg, cached=True)


# --- what the solver calls ----------------------------------------------------------------

def smoke_layer(params: Params, frame: FrameData, cfg: RenderConfig) -> Image:
    """Sum over particles and fragments of alpha * c (alpha-additive), [H, W, 3] linear RGB:
    density * rho_s * (A_s * sum(kappa f phi) + I_L * sum(kappa f phi lit))."""
    sm = frame.smoke
    cov_sum = sm.coverage_sum
    if cfg.cached:
        lit_sum = _fragcache.lit_sum(sm.cache, sm.lit_outside, params.softness, cfg.width,
                                     cfg.height)
    elif cfg.has_shadow:
        taps = lambda x: shadow_taps(frame.light_view, frame.shadow_map, x)
        if cfg.shadow_mode == "pixel":
            weight = lambda pt, sl: soft_lit(taps(pt.world), cfg.bias, params.softness)
        else:  # one lookup per particle, at its centre
            lit_c = soft_lit(taps(sm.pos), cfg.bias, params.softness)
            weight = lambda pt, sl: lit_c[sl][:, None, None]
        lit_sum = splat_sum(frame.view, cfg.width, cfg.height, cfg.buckets, sm.pos, sm.radius,
                            sm.fade, frame.mesh.depth, cfg.soft_fade_distance, weight)
    else:
        lit_sum = cov_sum  # nothing casts a shadow: lit = 1 everywhere
    albedo = jnp.asarray(cfg.smoke_albedo, cov_sum.dtype)
    light = params.smoke_ambient * cov_sum[..., None] + frame.light_intensity * lit_sum[..., None]
    return params.density * albedo * light


def render(params: Params, frame: FrameData, cfg: RenderConfig) -> Image:
    """One frame [H, W, 3], linear RGB, unclamped: C_mesh_or_background + smoke."""
    if cfg.has_mesh:
        img = mesh_color(frame.mesh, params.scao_ambient, params.scao_gain, params.scao_ridge)
    else:
        img = jnp.broadcast_to(jnp.asarray(cfg.background, jnp.float32),
                               (cfg.height, cfg.width, 3))
    if cfg.has_smoke:
        img = img + smoke_layer(params, frame, cfg)
    return img


render_jit = jax.jit(render, static_argnames=("cfg",))
smoke_layer_jit = jax.jit(smoke_layer, static_argnames=("cfg",))


def render_stack(params: Params, frames: FrameData, cfg: RenderConfig):
    """All K prepared frames [K, H, W, 3], one at a time under lax.map (bounded memory)."""
    return jax.lax.map(lambda fr: render(params, fr, cfg), frames)


render_stack_jit = jax.jit(render_stack, static_argnames=("cfg",))
