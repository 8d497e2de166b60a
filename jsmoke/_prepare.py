"""`prepare`: everything about a scene's frames that the fitted parameters do not change,
computed once, as a list of stages.

scene -> host inputs (`_setup`) -> particles, shadow maps, G-buffers, mesh layer, footprint
classes, smoke coverage, fragment cache -> `Prepared` (stacked `FrameData`). A new pass is
a new stage module and one line here (see docs/ARCHITECTURE.md).
"""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from . import _cache, _fragcache, _opacity, _over
from . import _particles as particles
from ._buckets import assign_buckets, bucketed
from ._falloff import falloff_sum_jit, target_of
from ._frame import (
    FrameData,
    Layout,
    Prepared,
    RenderConfig,
    SmokeFrame,
    render_config,
    resolve_layout,
)
from ._mesh import SceneMesh, load_meshes
from ._raster import (
    RasterTarget,
    host_tile_counts,
    rasterize_jit,
    rasterize_many_once_jit,
    shadow_map_jit,
    shadow_map_once_jit,
    tile_counts,
)
from ._scene import Scene, SceneError
from ._setup import camera_view, draw_noise, frame_steps, light_position, light_view
from ._shading import mesh_layer
from ._shadow import per_fragment
from ._splat import (
    auto_bound,
    check_footprint,
    footprint_px_jit,
    splat_sum_jit,
    splat_sum_once_jit,
)
from ._stored_jit import keeps_outputs, stored_jit

_mesh_layer_jit = stored_jit(mesh_layer, static_argnames=("width", "height", "split_direct"),
                             keep=True)
# for a prepare of few items: compiled at level 0 (a CPU), which costs ~16 ms more a run
# (the default scene at 256^2) and ~0.3 s less to compile
_mesh_layer_once_jit = _mesh_layer_jit.one_shot_twin()
#: The footprint classes' size ratio for a prepare drawn once (`prepare(once=True)`) of at
#: most ONE_SHOT_ITEMS items: 2 instead of sqrt(2), so 3 classes instead of 5 for the default
#: scene. Its render and coverage programs compile in ~0.9 and ~0.3 s instead of ~1.4 and
#: ~0.45 s (less to lower too), for a frame of ~40 ms instead of ~17 ms (2-core CPU, 256^2):
#: a few frames drawn once are mostly the compile.
ONCE_CLASS_STEP = 2.0
#: the most (frame, view) items a prepare draws with the one-shot mesh layer, coverage sum
#: and fragment count: their level-0 runs cost ~35 ms more an item at 256^2 and save ~1.2 s
#: of compiling
ONE_SHOT_ITEMS = 4


@stored_jit(static_argnums=2, one_shot=True, keep=True)
def _radius_fade(states, consts, smoke):
    """Billboard half-size and life fade [F, N] of the stacked states, from their ages."""
    ages = jax.vmap(particles.age, in_axes=(0, None))(states, consts)
    return particles.radius_and_fade(ages, smoke)


@stored_jit(one_shot=True)
def _stack(items):
    # one program for all the frames' arrays: stacked one by one, each shape and dtype would
    # compile a program of its own (a few dozen, ~1 s on a 2-core CPU)
    return jax.tree.map(lambda *xs: jnp.stack(xs), *items)


# --- the stages ------------------------------------------------------------------------------

def simulate_smoke(scene: Scene, nframes: int):
    """Particle positions [F, N, 3], radii [F, N] and fades [F, N] at each frame's step (one
    simulation for all frames), or None without smoke."""
    if scene.smoke is None:
        return None
    sm, r = scene.smoke, scene.render
    consts = particles.make_consts(sm, r.dt)
    noise = draw_noise(sm, r, nframes) if frame_steps(r, nframes)[-1] > 0 else \
        np.zeros((0, sm.count, 3), np.float32)
    st = particles.simulate_jit(consts, noise, warmup=r.warmup_steps,
                                steps_per_frame=r.steps_per_frame, frames=nframes)
    radius, fade = _radius_fade(st, consts, sm)
    return st.pos, radius, fade


def shadow_maps(scene: Scene, mesh: SceneMesh, light_views: list, cfg: RenderConfig) -> list:
    """One [S, S] linear-depth shadow map per frame (computed once when the light is still),
    or Nones when nothing casts a shadow (the pass is not built)."""
    n = len(light_views)
    if not cfg.has_shadow:
        return [None] * n
    lay = cfg.layout
    occ = jnp.asarray(mesh.triangles[mesh.casts_shadow])
    size = scene.light.shadow_map_size
    uniq = [0] if scene.light.orbit is None else list(range(n))
    budget = lay.tile_budget(*(tile_counts(light_views[f], occ, size, size, bottom_up=True,
                                           tile=lay.raster_tile) for f in uniq))
    # a still light's one map is drawn once a prepare: a one-shot stage where a later run
    # reads the map back (its compile costs more than its run; unkept, its slower run at
    # level 0 would be paid by every run, 0.1-0.2 s -> 0.4-0.6 s)
    draw = shadow_map_once_jit if len(uniq) == 1 and keeps_outputs() else shadow_map_jit
    maps = {f: draw(light_views[f], occ, size, max_per_tile=budget, tile=lay.raster_tile,
                    chunk=lay.raster_chunk) for f in uniq}
    return [maps[f if f in maps else 0] for f in range(n)]


def gbuffers(mesh: SceneMesh | None, cams: dict, cfg: RenderConfig) -> dict:
    """The camera G-buffer (`_raster.Fragments`) of each view, {} without a mesh."""
    if mesh is None:
        return {}
    lay = cfg.layout
    tris = jnp.asarray(mesh.triangles)
    out = {}
    for v, cv in cams.items():
        budget = lay.tile_budget(tile_counts(cv, tris, cfg.width, cfg.height,
                                             tile=lay.raster_tile))
        out[v] = rasterize_jit(cv, tris, width=cfg.width, height=cfg.height,
                               max_per_tile=budget, tile=lay.raster_tile, chunk=lay.raster_chunk)
    return out


def rasters(scene: Scene, mesh: SceneMesh | None, light_views: list, cams: dict,
            cfg: RenderConfig) -> tuple[list, dict]:
    """(`shadow_maps`, `gbuffers`). Where a later run reads them back (`keeps_outputs`), a
    still light's one map and the cameras' G-buffers are one stage: one program rasterises
    them all (`rasterize_many`), so that a first run compiles the rasteriser once, not once
    for the map and once for the camera (on a 2-core CPU each compile took ~1.2 s). Its
    budgets come from the host's estimate of the tile counts (`host_tile_counts`), not from
    a compiled count (~0.5 s more on a first run); where the program says the estimate fell
    short, the images are drawn one at a time with counted budgets instead."""
    if not (cfg.has_shadow and scene.light.orbit is None and keeps_outputs() and cams):
        return shadow_maps(scene, mesh, light_views, cfg), gbuffers(mesh, cams, cfg)
    lay = cfg.layout
    occ = mesh.triangles[mesh.casts_shadow]
    size = scene.light.shadow_map_size
    images = [(light_views[0], occ, size, size, True)] + [
        (cv, mesh.triangles, cfg.width, cfg.height, False) for cv in cams.values()]

    def draw(counts):
        targets = tuple(RasterTarget(w, h, up, lay.tile_budget(c))
                        for (_, _, w, h, up), c in zip(images, counts))
        return rasterize_many_once_jit(
            tuple(im[0] for im in images), tuple(jnp.asarray(im[1]) for im in images),
            targets=targets, tile=lay.raster_tile, chunk=lay.raster_chunk, check=True)

    out, held = draw([host_tile_counts(v, t, w, h, bottom_up=up, tile=lay.raster_tile)
                      for v, t, w, h, up in images])
    if not bool(held):
        # the estimate fell short (a box it rounded narrower than the program): the images
        # one at a time, each with the budget its own count gives, as without kept outputs
        return shadow_maps(scene, mesh, light_views, cfg), gbuffers(mesh, cams, cfg)
    return [out[0].depth] * len(light_views), dict(zip(cams, out[1:]))


def measured_bound(scene: Scene, frames: int | None = None, views: tuple | None = None) -> int:
    """The splat bound "auto" resolves to for these frames (default the scene's) and camera
    views (default all): the particles are simulated, nothing else is prepared."""
    nframes = scene.render.frames if frames is None else int(frames)
    views = tuple(range(len(scene.cameras))) if views is None else tuple(views)
    smoke = simulate_smoke(scene, nframes)
    if smoke is None:
        raise SceneError(f"{scene.path}: no smoke, so no splat bound")
    cams = {v: camera_view(scene, v) for v in views}
    r = scene.render
    return auto_bound(np.stack([np.asarray(footprint_px_jit(cams[v], r.height, smoke[0][f],
                                                             smoke[1][f]))
                                for f in range(nframes) for v in views]))


def footprint_classes(scene: Scene, smoke, cams: dict, pairs: list, step: float = np.sqrt(2.0)):
    """(splat bound, buckets, classes [K, N]) for the K (frame, view) items, the classes'
    patch sizes `step` apart (`_buckets`). A bound the scene sets is checked
    (FootprintError when a particle's footprint exceeds it); "auto" is resolved from the
    particles' largest footprint over these frames and views."""
    r = scene.render
    fps = [footprint_px_jit(cams[v], r.height, smoke[0][f], smoke[1][f]) for f, v in pairs]
    if r.splat_bound == "auto":
        bound = auto_bound(np.stack([np.asarray(fp) for fp in fps]))
    else:
        bound = r.splat_bound
        for (f, v), fp in zip(pairs, fps):
            check_footprint(cams[v], r.height, bound, None, None, footprints=fp,
                            where=f"{scene.path}: frame {f}, camera {v}: ")
    buckets, classes = assign_buckets(np.stack([np.asarray(fp) for fp in fps]), bound,
                                      step=step)
    return bound, buckets, classes


def mesh_arrays(mesh: SceneMesh) -> dict:
    return {k: jnp.asarray(getattr(mesh, k)) for k in
            ("triangles", "normals", "albedo", "specular", "shininess", "rim", "scao_x")}


def frame_items(scene, cfg, mesh, smoke, classes, cams, gbuf, light_pos, light_views, maps,
                pairs, opacity=None) -> list[FrameData]:
    """One FrameData per (frame, view): the mesh layer and the smoke's coverage (and, with
    falloff on, additive blending and no shadow caster, the lit sum `falloff_sum`; with
    opacity shadow maps, O at the mesh's pixels)."""
    opacity = [None] * len(light_views) if opacity is None else opacity
    r = scene.render
    marr = mesh_arrays(mesh) if mesh is not None else None
    intensity = jnp.asarray(scene.light.intensity, jnp.float32)
    target = target_of(cfg)
    items = []
    few = len(pairs) <= ONE_SHOT_ITEMS
    layer_jit = _mesh_layer_once_jit if few else _mesh_layer_jit
    cov_jit = splat_sum_once_jit if few else splat_sum_jit
    for k, (f, v) in enumerate(pairs):
        cv = cams[v]
        layer = None
        if mesh is not None:
            layer = layer_jit(cv, r.width, r.height, gbuf[v], marr,
                              jnp.asarray(light_pos[f], jnp.float32), intensity,
                              light_views[f], maps[f], cfg.bias, cfg.background, target,
                              split_direct=cfg.has_opacity)
            if cfg.has_opacity:
                layer = _opacity.mesh_opacity(layer, gbuf[v], marr["triangles"],
                                              light_views[f], opacity[f])
        sm = None
        if smoke is not None:
            pos, rad, fade, order = bucketed(*(a[f] for a in smoke), classes[k], cfg.buckets,
                                             cv.eye)
            depth = layer.depth if layer is not None else \
                jnp.full((r.height, r.width), cv.far, jnp.float32)
            cov = cov_jit(cv, r.width, r.height, cfg.buckets, pos, rad, fade, depth,
                          cfg.soft_fade_distance, chunk_pixels=cfg.layout.splat_chunk_pixels)
            lit = None
            if target is not None and cfg.blend == "additive" and not cfg.has_shadow \
                    and not cfg.has_opacity:
                lit = falloff_sum_jit(cv, light_views[f], target, r.width, r.height,
                                      cfg.buckets, pos, rad, fade, depth,
                                      cfg.soft_fade_distance, cfg.shadow_mode,
                                      cfg.shadow_blend,
                                      chunk_pixels=cfg.layout.splat_chunk_pixels)
            sm = SmokeFrame(pos, rad, fade, order, cov, falloff_sum=lit)
        items.append(FrameData(cv, light_views[f], intensity, layer, maps[f], sm, opacity[f]))
    return items


def with_fragment_cache(items: list, cfg: RenderConfig, budget_mb):
    """Attach the fragment cache to every item when its estimate fits the budget (MB, or
    "auto"); returns (items, cfg) with cfg.cached telling which happened."""
    if not (cfg.has_shadow and cfg.has_smoke):
        return items, cfg
    if _fragcache.budget_mb(budget_mb) <= 0:
        return items, cfg     # no cache: its fragments need not be counted (nor compiled)
    args = lambda fr: _fragcache.fragment_args(fr, cfg)
    per_pixel, capacity = _fragcache.live_counts(items, cfg, len(items) <= ONE_SHOT_ITEMS)
    slab = None
    nbytes = capacity * _fragcache.bytes_per_fragment(cfg.shadow_mode)
    if per_fragment(cfg.shadow_mode) and cfg.layout.lit_sum == "slabs":
        slab = _fragcache.slab_size(per_pixel)   # (L, S)
        nbytes = _fragcache.slab_bytes(*slab)
    if len(items) * nbytes / 2**20 > _fragcache.budget_mb(budget_mb):
        return items, cfg
    out = []
    once = _fragcache.build_once(len(items), nbytes)
    build = _fragcache.build_once_jit if once else _fragcache.build_jit
    for fr in items:
        cache, lit_outside = build(*args(fr), capacity=capacity, slab=slab,
                                   one_sided=cfg.soft_weight == "one_sided",
                                   target=target_of(cfg), beta=cfg.shadow_blend)
        out.append(fr._replace(smoke=fr.smoke._replace(cache=cache, lit_outside=lit_outside)))
    return out, replace(cfg, cached=True)


# --- the entry point ---------------------------------------------------------------------------

def prepare(scene: Scene, frames: int | None = None, views: tuple | None = None,
            mesh: SceneMesh | None = None, layout: Layout | None = None,
            once: bool = False) -> Prepared:
    """Compute, once, everything that the fitted parameters do not change.

    frames: number of frames (default scene.render.frames); views: camera indices (default
    all cameras of the scene); mesh: the scene's meshes if already loaded; layout: the
    execution layout (default `resolve_layout()` for JAX's default backend). once: each
    frame will be rendered at one set of parameters (`jsmoke render`), not at many (a
    fit): with `render.fragment_cache_mb = "auto"` no fragments are cached then, since a
    cache is a pass over every fragment (and a sort) made to spare the passes of later
    renders (the default scene's first `jsmoke render`: 13.0-13.3 s against 15.0-16.2 s,
    its compiles fewer; a number set there is kept), and a prepare of few items gets
    coarser footprint classes (ONCE_CLASS_STEP). Raises SceneError / FootprintError on
    unusable input."""
    _cache.enable()
    r = scene.render
    nframes = r.frames if frames is None else int(frames)
    if nframes < 1:
        raise SceneError(f"{scene.path}: frames must be >= 1")
    views = tuple(range(len(scene.cameras))) if views is None else tuple(views)
    if mesh is None:
        mesh = load_meshes(scene.meshes, r.scao_mode, scene.path)
    cfg = render_config(scene, mesh, resolve_layout() if layout is None else layout)
    steps = tuple(int(n) for n in frame_steps(r, nframes))
    pairs = [(f, v) for f in range(nframes) for v in views]

    light_pos = np.stack([light_position(scene, n) for n in steps])
    still = scene.light.orbit is None
    light_views = [light_view(scene, light_pos[0 if still else f]) for f in range(nframes)]
    cams = {v: camera_view(scene, v) for v in views}

    smoke = simulate_smoke(scene, nframes)
    maps, gbuf = rasters(scene, mesh, light_views, cams, cfg)
    opacity, cfg = _opacity.opacity_maps(scene, smoke, light_views, cfg)
    classes = None
    if smoke is not None:
        step = ONCE_CLASS_STEP if once and len(pairs) <= ONE_SHOT_ITEMS else np.sqrt(2.0)
        bound, buckets, classes = footprint_classes(scene, smoke, cams, pairs, step)
        cfg = replace(cfg, splat_bound=bound, buckets=buckets)
    items = frame_items(scene, cfg, mesh, smoke, classes, cams, gbuf, light_pos, light_views,
                        maps, pairs, opacity)
    stage = _opacity.with_opacity_fragments if cfg.has_opacity else \
        _over.with_over_fragments if cfg.blend in ("over", "wboit") else with_fragment_cache
    budget = 0 if once and r.fragment_cache_mb == "auto" else r.fragment_cache_mb
    items, cfg = stage(items, cfg, budget)

    stacked = _stack(items)
    return Prepared(scene, cfg, stacked, tuple(f for f, _ in pairs), tuple(v for _, v in pairs),
                    mesh, steps, light_pos)
