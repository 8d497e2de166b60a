"""What a prepared frame is: the static config (with its execution layout), the per-frame
arrays, and the prepared scene that stacks them.

The execution layout says how the frame's heavy sums run on this device (the rasteriser's
tiling, how the cached lit sum is reduced). It is resolved once, by `resolve_layout` at
`prepare`, and carried in the static `RenderConfig`: no stage asks which device it runs on,
and `cfg.layout` (printed by `jsmoke render --verbose`) tells a reader which code runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import jax
import numpy as np

from ._camera import View
from ._raster import tile_budget
from ._shading import MeshLayer
from ._splat import SPLAT_CHUNK_PIXELS
from ._stored_jit import stored_jit
from ._tile_splat import CHUNK as TILE_CHUNK

if TYPE_CHECKING:
    from ._mesh import SceneMesh
    from ._scene import Scene

LIT_SUMS = ("scatter", "slabs", "kernel")
OVER_ORDERS = ("sort", "scan")
UNCACHED_SPLATS = ("patches", "tiles", "kernel")


@dataclass(frozen=True)
class Layout:
    """How a frame's work is laid out (static; hashable).

    platform: the JAX platform it was resolved for ("cpu", "gpu", ...).
    raster_tile: screen tile size of the rasteriser's binning (pixels).
    raster_chunk: candidates tested per step of the rasteriser's scan (unrolled in its body).
    raster_pair_slots: the binning sort gets one slot per (tile, triangle) pair instead of
      tiles x capacity.
    raster_group: None (every tile tests the largest count, one scan), or G: the tiles are
      sorted by their count and scanned G at a time, each group for as many candidates as
      its fullest tile holds (`_raster.TileBudget`): far less work where counts are uneven,
      for a loop a group.
    lit_sum: how the cached lit sum of `pixel` shadow mode is reduced: "slabs" (each pixel's
      fragments padded into slabs and summed by a vectorised reduction, then one scatter a
      slab), "kernel" (one Pallas kernel over the pixel-sorted fragments, float32 only;
      other dtypes fall back to "scatter"), "scatter" (one scatter-add a fragment).
    scatter_runs: scatter-adds are preceded by sums over runs of one pixel (a GPU's atomics
      serialise on a pixel with thousands of fragments; a CPU's scatter is a serial loop
      that runs would only add work to).
    splat_chunk_pixels: a footprint class of more patch pixels than this is splatted a chunk
      of particles at a time (`_splat.splat_sum`), bounding a frame's memory (~50 bytes a
      patch pixel while its class is summed).
    over_order: how the over rung orders a pixel's fragments where nothing is stored (the
      frame loop, a render over the cache budget; with opacity maps too): "sort"
      (`_over.build`, `_opacity.build`: every fragment sorted by pixel and depth) or "scan"
      (`_over.scan_lit_sum`: the particles sorted, their fragments drawn in that order by
      a scan).
    uncached_splat: how the frame loop sums the additive rung's coverage and lit sum:
      "patches" (`_splat.splat_sum`: every patch pixel scatter-added into the image) or
      "tiles" (`_tile_splat.tile_sums`: the particles binned to 8 x 8 screen tiles, each
      tile's pixels summed over its particles, one add per pixel per 32 particles) or
      "kernel" (the same tiles and work items summed by one Pallas kernel,
      `_tile_splat_gpu`, whose fragments stay in registers; off a GPU it runs in Pallas's
      interpreter, for tests; where it does not apply, a spot cone or opacity maps, "tiles").
    kernel_chunk: particles a work item of the tile-splat kernel holds (a power of two): one
      program loops over them, one particle's 64 fragments a step, in registers. (The
      scan's items hold `_tile_splat.CHUNK`.)
    tile_batch: work items of 32 particles x 64 pixels per step of the tile splat's scan.
    tile_one_scatter: the tile splat adds its coverage and lit sums into the tiles by one
      scatter of both (the fragments' values then have one consumer, into which XLA can
      fuse them) instead of one scatter each."""
    platform: str
    raster_tile: int
    raster_chunk: int
    raster_pair_slots: bool
    raster_group: int | None
    lit_sum: str
    scatter_runs: bool
    splat_chunk_pixels: int = SPLAT_CHUNK_PIXELS
    over_order: str = "sort"
    uncached_splat: str = "patches"
    kernel_chunk: int = TILE_CHUNK
    tile_batch: int = 2048
    tile_one_scatter: bool = False

    def __post_init__(self):
        if self.lit_sum not in LIT_SUMS:
            raise ValueError(f"lit_sum must be one of {', '.join(LIT_SUMS)}, got {self.lit_sum!r}")
        if self.over_order not in OVER_ORDERS:
            raise ValueError(f"over_order must be one of {', '.join(OVER_ORDERS)}, got "
                             f"{self.over_order!r}")
        if self.uncached_splat not in UNCACHED_SPLATS:
            raise ValueError(f"uncached_splat must be one of {', '.join(UNCACHED_SPLATS)}, "
                             f"got {self.uncached_splat!r}")
        if int(self.tile_batch) < 1:
            raise ValueError(f"tile_batch must be >= 1, got {self.tile_batch}")
        c = int(self.kernel_chunk)
        if c < 1 or c & (c - 1):
            raise ValueError(f"kernel_chunk must be a power of two, got {self.kernel_chunk}")

    def tile_budget(self, *counts):
        """The rasteriser's `TileBudget` for these `_raster.tile_counts` in this layout: its
        binning slots and its scan (one place, so that every raster a stage draws is laid
        out alike)."""
        return tile_budget(*counts, pairs=self.raster_pair_slots, group=self.raster_group)

    def describe(self, loop_splat: str | None = None) -> str:
        """One line of the layout's choices; loop_splat, what the frame loop sums its smoke
        by where that is not the layout's `uncached_splat` (a loop that has no tile splat)."""
        return (f"layout on {self.platform}: raster tile {self.raster_tile}, "
                f"{self.raster_chunk} candidates a scan step, "
                f"{'pair' if self.raster_pair_slots else 'tile x capacity'} binning slots"
                + (f", tiles scanned {self.raster_group} a group"
                   if self.raster_group else "")
                + f"; lit sum by {self.lit_sum}"
                + (" (run sums before scatters)" if self.scatter_runs else "")
                + f"; splat chunks of {self.splat_chunk_pixels:,} patch pixels"
                + f"; uncached over by {self.over_order}"
                + (f"; loop splat by {loop_splat}" if loop_splat is not None else
                   f"; loop splat by {self.uncached_splat}"
                   + (f" ({self.tile_batch} items a step"
                      + (", one scatter" if self.tile_one_scatter else "") + ")"
                      if self.uncached_splat == "tiles" else
                      f" ({self.kernel_chunk} particles an item)"
                      if self.uncached_splat == "kernel" else "")))


def resolve_layout(platform: str | None = None) -> Layout:
    """The layout for `platform` (default: JAX's default backend). The choices were measured
    (docs/bench/HISTORY.md): on a CPU 16-pixel tiles, pair slots, the grouped scan of 16
    tiles a group (the orbit scene's 512^2 shadow map: 306 -> 17 ms, the same compile time)
    with 4 candidates a step (there as fast as 8 or faster, and quicker to compile) and
    slabs; on a GPU, which is bound by the scan's steps and launches, 8-pixel tiles, 32
    candidates a step, one uniform scan, the Pallas lit-sum kernel and run sums before
    scatters. Splat chunks: 4 M patch pixels on a CPU (the 15,488-particle loop frame as
    fast as unchunked; 512^2 with 65k particles, one of whose classes took 10.9 GB whole,
    fits 24 GB); 64 M on a GPU (~3 GB live; not measured there: a bound on memory for 1024^2
    with 262k particles, 16x the patch pixels of 512^2 with 65k). The frame loop's additive
    sums by screen tiles on both: on a CPU the loop frame at 256^2 with 15k particles 778 ->
    387 ms, at 512^2 with 65k 8.4 -> 2.7 s; on a GPU what they avoid is thousands of atomics
    on one pixel. 2048 work items a step on both: on an H100 the loop frame at 512^2 with
    65k particles took 6.9 ms against 10.1 ms with 8192 (a step's fragment arrays, 16.7 MB
    against 67 MB, stay in the GPU's 50 MB L2; one process each, medians of 6 frames); one
    scatter for both sums (`tile_one_scatter`) 7.9 ms with 8192 and 10.2 ms with 2048. On a
    GPU the tiles are summed by one Pallas kernel (`uncached_splat = "kernel"`,
    `_tile_splat_gpu`): on an H200 the same frame 7.44 -> 5.67 ms, 1024^2 with 259k particles
    75 -> 39.5 ms (docs/bench/HISTORY.md). The kernel's work items hold 64 particles (the
    scan's 32), which a program loops over: on an H100 items of 32 to 128 ran alike (the
    kernel at 1024^2 18.5-18.6 ms), and fewer items mean fewer atomic adds."""
    platform = jax.default_backend() if platform is None else platform
    if platform == "gpu":
        return Layout(platform, raster_tile=8, raster_chunk=32, raster_pair_slots=False,
                      raster_group=None, lit_sum="kernel", scatter_runs=True,
                      splat_chunk_pixels=1 << 26, uncached_splat="kernel", kernel_chunk=64)
    return Layout(platform, raster_tile=16, raster_chunk=4, raster_pair_slots=True,
                  raster_group=16,
                  lit_sum="slabs" if platform == "cpu" else "scatter", scatter_runs=False,
                  over_order="scan" if platform == "cpu" else "sort",
                  uncached_splat="tiles")


@dataclass(frozen=True)
class RenderConfig:
    """The static part of a frame: sizes, modes, scene constants and the execution layout
    (hashable; a change recompiles, a change of Params never does)."""
    width: int
    height: int
    splat_bound: int | str   # an int once prepare has resolved "auto"
    shadow_mode: str
    background: tuple
    smoke_albedo: tuple
    bias: float
    soft_fade_distance: float
    has_mesh: bool
    has_smoke: bool
    has_shadow: bool
    layout: Layout
    buckets: tuple = ()   # ((B, capacity), ...): splat patch size and particle slots per class
    cached: bool = False  # the smoke's fragments are cached (see _fragcache, or _over)
    blend: str = "additive"  # additive (the thesis) | over (absorbing; see _over) | wboit
    over_capacity: int = 0   # blend = over with a shadow, or wboit: fragment slots a frame
    soft_weight: str = "centred"  # the external shadow's weight: centred | one_sided
    falloff: str = "none"    # none (constant I_L, the thesis) | inverse_square (see _falloff)
    light_target: tuple | None = None   # the light's target, when F is formed (see _falloff)
    spot: tuple | None = None   # (cutoff, beam) degrees of the light's spot cone, else None
    has_opacity: bool = False   # [smoke] shadows = "opacity" (see _opacity)
    opacity_layers: int = 0     # K
    opacity_size: int = 0       # S, texels a side
    opacity_deep: bool = False  # [smoke] opacity_maps = "deep": layers start at each texel's smoke
    opacity_buckets: tuple = ()  # the light view's footprint classes ((B, capacity), ...)
    opacity_capacity: int = 0   # smoke fragment slots a frame (see _opacity)
    # beta of shadow_mode = blend (`_shadow.shadow_point`); None in the other modes, which
    # ignore it, so that a beta they don't use never recompiles them
    shadow_blend: float | None = None
    # [smoke] bounce (MODEL.md 8.7): the blur's standard deviation in pixels, 0 when off
    bounce_px: float = 0.0


def render_config(scene: Scene, mesh: SceneMesh | None, layout: Layout) -> RenderConfig:
    """The scene's static config, before footprint classes and the cache are known."""
    r = scene.render
    sm = scene.smoke
    return RenderConfig(
        # "auto" until prepare has measured the footprints (footprint_classes)
        width=r.width, height=r.height, splat_bound=r.splat_bound, shadow_mode=r.shadow_mode,
        background=tuple(r.background),
        smoke_albedo=tuple(sm.albedo) if sm else (0.0, 0.0, 0.0), bias=scene.light.bias,
        soft_fade_distance=sm.soft_fade_distance if sm else 1.0,
        has_mesh=mesh is not None, has_smoke=sm is not None,
        has_shadow=mesh is not None and bool(np.any(mesh.casts_shadow)), layout=layout,
        blend=sm.blend if sm else "additive", falloff=scene.light.falloff,
        light_target=(tuple(float(c) for c in scene.light.target)
                      if scene.light.forms_factor else None),
        spot=scene.light.spot_angles(),
        soft_weight=r.soft_weight,
        shadow_blend=r.shadow_blend if r.shadow_mode == "blend" else None,
        has_opacity=sm is not None and sm.shadows == "opacity",
        opacity_layers=sm.opacity_layers if sm else 0,
        opacity_size=sm.opacity_map_size if sm else 0,
        opacity_deep=sm is not None and sm.opacity_maps == "deep",
        bounce_px=float(sm.bounce) * r.height if sm else 0.0)


class SmokeFrame(NamedTuple):
    """Particles sorted into footprint classes (`RenderConfig.buckets`): class k holds the
    slots [sum of earlier capacities, + capacity_k), padded with invisible particles.

    pos [M, 3] world; radius [M] billboard half-size (scene units); fade [M] life fade f(a);
    order [M] int32 index of the particle in the system (-1 for padding); coverage_sum
    [H, W] sum over fragments of kappa*f*phi (alpha / density), which the ambient part of
    the smoke's colour needs and no parameter but density scales. cache, lit_outside: the
    fragment cache (see `_fragcache`), when `RenderConfig.cached`. over: the depth-sorted
    fragments of `blend = "over"` (`_over.OverCache`), when cached and the scene has a
    shadow, or when falloff is on (see `_falloff`); for `blend = "wboit"` the same cache
    grouped by pixel with each fragment's depth weight (`_wboit`), whenever cached.
    falloff_sum [H, W]: with falloff on, additive blending and no shadow caster, the sum
    over fragments of kappa f phi F (the lit sum, lit being 1), else None. opacity: the
    smoke's fragments with their opacity (`_opacity.OpacityFragments`), when
    `RenderConfig.has_opacity` (None over the budget). lit_sum [H, W]: the lit sum (sum of
    kappa f phi F lit; for blend = over, of T_f alpha_f F lit) at the parameters of the
    frame it is rendered with, formed beside the coverage in one pass over the patches by
    the frame loop (`_loop`: additive blending, and over with the "scan" order), else
    None."""
    pos: jax.Array
    radius: jax.Array
    fade: jax.Array
    order: jax.Array
    coverage_sum: jax.Array
    cache: tuple | None = None
    lit_outside: jax.Array | None = None
    over: tuple | None = None
    falloff_sum: jax.Array | None = None
    opacity: tuple | None = None
    lit_sum: jax.Array | None = None


class FrameData(NamedTuple):
    """Everything about one frame seen from one camera that the fit does not change."""
    view: View
    light_view: View
    light_intensity: jax.Array        # [3] linear RGB
    mesh: MeshLayer | None
    shadow_map: jax.Array | None      # [S, S] linear light depth, row 0 at t = 0
    smoke: SmokeFrame | None
    opacity: tuple | None = None      # `_opacity.OpacityMaps` of the frame (shadows = opacity)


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
        if not 0 <= k < self.count:   # a traced index would be clamped, not refused
            raise IndexError(f"frame {k} of a prepared scene of {self.count}")
        return _item(self.frames, k)


@stored_jit
def _item(frames, k):
    # one program for all the arrays of a frame: indexed one by one, each shape and dtype
    # would compile a program of its own (a few dozen, ~1 s on a 2-core CPU)
    return jax.tree.map(lambda a: a[k], frames)
