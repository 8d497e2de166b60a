"""Billboard splatting with soft particles and alpha-additive blending (thesis 4.2, 5.1).

Each particle is a camera-facing square billboard; its footprint on screen is an
axis-aligned square of side 2 r f / z pixels. It is drawn by scatter-adding a fixed B x B
patch of pixels (B = `splat_bound`) around its projected centre: cost N B^2, never a dense
pixels x particles product. Blending is SRC_ALPHA, ONE: a sum, so order does not matter.

For a pixel, `q` is the billboard coordinate where the pixel-centre ray meets the
billboard's plane (what GL's perspective-correct interpolation gives).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._camera import View, focal_px, lead, pixel_slopes, to_view_space
from ._stored_jit import stored_jit
from ._types import DepthImage, PerParticle, Positions


class FootprintError(ValueError):
    """A particle's footprint does not fit the splat bound; the message says what to raise."""


class Patches(NamedTuple):
    """index [N, B, B] flat pixel index row*W + col, H*W where off-screen or culled;
    world [N, B, B, 3] the fragment's world point w on the billboard; kernel [N, B, B] the
    sprite kernel kappa(q) (0 outside the unit disc and for culled particles); depth [N]
    view depth of each particle's plane (= the fragment view depth z_f)."""
    index: jax.Array
    world: jax.Array
    kernel: jax.Array
    depth: PerParticle


def kernel(q2):
    """kappa(q) = max(0, 1 - |q|^2)^2, from |q|^2; integral over the plane pi/3."""
    return jnp.square(jnp.maximum(1.0 - q2, 0.0))


KERNEL_INTEGRAL = np.pi / 3.0


def footprint_px(view: View, height: int, pos: Positions, radius: PerParticle):
    """Footprint diameter in pixels, 2 r f / z, per particle; 0 for particles outside
    (near, far), which are not drawn."""
    _, _, z = to_view_space(view, pos)
    visible = (z > view.near) & (z < view.far)
    zs = jnp.where(visible, z, 1.0)
    return jnp.where(visible, 2.0 * radius * focal_px(view, height) / zs, 0.0)


def required_bound(max_footprint: float) -> int:
    """Smallest splat_bound B that holds a footprint of this diameter: the patch starts at
    round(centre - B/2), so B must exceed the diameter by 2 pixels."""
    return int(np.ceil(max_footprint - 1e-6)) + 2


def auto_bound(footprints) -> int:
    """The splat bound `render.splat_bound = "auto"` resolves to: the smallest B that holds
    the largest footprint (px) of these particles (`required_bound`), rounded up to a
    multiple of 8 (at least 8), so that scenes of similar footprints share one compile."""
    fp = np.asarray(footprints)
    b = required_bound(float(fp.max()) if fp.size else 0.0)
    return max(8, -(-b // 8) * 8)


def check_footprint(view: View, height: int, bound: int, pos, radius, where: str = "",
                    footprints=None):
    """Raise FootprintError when some particle's footprint would not fit the B x B patch.
    `footprints` (from `footprint_px`) may be passed when already computed."""
    if footprints is None:
        footprints = footprint_px(view, height, pos, radius)
    fp = np.asarray(jax.device_get(footprints))
    worst = float(fp.max()) if fp.size else 0.0
    if worst > bound - 2:
        n = int(np.sum(fp > bound - 2))
        raise FootprintError(
            f"{where}{n} particle(s) have a footprint of up to {worst:.1f} px, larger than "
            f"[render] splat_bound = {bound} allows; raise splat_bound to at least "
            f"{required_bound(worst)} (or shrink the particles / move the camera back)")


def patches(view: View, width: int, height: int, bound: int, pos: Positions,
            radius: PerParticle) -> Patches:
    """The B x B pixel patch of every billboard. Assumes `check_footprint` passed."""
    # (a static int, whatever integer type the classes carry: the whole patch, unclipped)
    return window_patches(view, width, height, int(bound), pos, radius, 0, 0, int(bound))


def screen_centres(view: View, width: int, height: int, pos: Positions):
    """Per particle [N]: view-space x and y, the view depth zs (1 where not visible, so that
    what divides by it stays finite), visible (near < z < far), and the continuous pixel
    coordinates (cx, cy) of the centre: x to the right, y down, pixel (i, j) centred at
    (i + 0.5, j + 0.5)."""
    xv, yv, z = to_view_space(view, pos)
    visible = (z > view.near) & (z < view.far)
    zs = jnp.where(visible, z, 1.0)
    cx = (xv / (zs * (view.tan_half_fov * view.aspect)) + 1.0) * 0.5 * width
    cy = (1.0 - yv / (zs * view.tan_half_fov)) * 0.5 * height
    return xv, yv, zs, visible, cx, cy


def window_patches(view: View, width: int, height: int, bound, pos: Positions,
                   radius: PerParticle, du, dv, size: int) -> Patches:
    """The size x size window at offset (du, dv) (columns, rows; ints or int32 [N]) of each
    billboard's bound x bound patch (bound: an int or int32 [N]), as `Patches` [N, size,
    size]: the same values as those pixels of `patches`; a window pixel outside the patch
    is dropped (index H*W, kernel 0), as are the patch's pixels off screen."""
    dtype = pos.dtype
    xv, yv, zs, visible, cx, cy = screen_centres(view, width, height, pos)
    tx = view.tan_half_fov * view.aspect
    ty = view.tan_half_fov
    whole = isinstance(bound, int) and isinstance(du, int) and isinstance(dv, int) and \
        du == dv == 0 and size == bound
    b = bound if isinstance(bound, int) else jnp.asarray(bound)[:, None, None]
    half = bound / 2.0 if isinstance(bound, int) else jnp.asarray(bound).astype(dtype) / 2.0
    col0 = jnp.floor(cx - half + 0.5).astype(jnp.int32)
    row0 = jnp.floor(cy - half + 0.5).astype(jnp.int32)
    k = jnp.arange(size, dtype=jnp.int32)
    offset = lambda d: d if isinstance(d, int) else jnp.asarray(d)[:, None, None]
    cols = col0[:, None, None] + offset(du) + k[None, None, :]         # [N, 1, size]
    rows = row0[:, None, None] + offset(dv) + k[None, :, None]         # [N, size, 1]
    # the pixel-centre ray eye + z d (dot(d, forward) = 1) meets the billboard's plane,
    # which faces the camera, at view depth z: lateral offsets scale linearly with z
    sx, sy = pixel_slopes(cols.astype(dtype), rows.astype(dtype), width, height, tx, ty)
    zz = zs[:, None, None]
    qx = (zz * sx - xv[:, None, None]) / radius[:, None, None]
    qy = (zz * sy - yv[:, None, None]) / radius[:, None, None]
    kap = kernel(qx * qx + qy * qy)
    on = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height) & visible[:, None, None]
    if not whole:
        on = on & (cols - col0[:, None, None] < b) & (rows - row0[:, None, None] < b)
    kap = jnp.where(on, kap, 0.0)
    index = jnp.where(on, rows * width + cols, height * width)
    world = (lead(view.eye, 4) + zz[..., None] * (lead(view.forward, 4)
                                                  + sx[..., None] * lead(view.right, 4)
                                                  + sy[..., None] * lead(view.up, 4)))
    return Patches(index, world, kap, zs)


def soft_particle(scene_depth_at, frag_depth, fade_distance, p: float = 2.0):
    """Lorach's contrast curve C((z_s - z_f) / delta, p): 0 where the fragment is behind the
    opaque scene, rising smoothly to 1 over `fade_distance` in front of it."""
    x = jnp.clip((scene_depth_at - frag_depth) / fade_distance, 0.0, 1.0)
    lo = 0.5 * jnp.power(2.0 * x, p)
    hi = 1.0 - 0.5 * jnp.power(2.0 * (1.0 - x), p)
    return jnp.where(x <= 0.5, lo, hi)


def coverage(pt: Patches, fade: PerParticle, scene_depth: DepthImage, fade_distance):
    """alpha / density = kappa(q) f(a) phi per patch pixel [N, B, B]: everything of the
    particle's alpha that does not depend on the fitted parameters."""
    flat = scene_depth.reshape(-1)
    zs = flat[jnp.minimum(pt.index, flat.shape[0] - 1)]
    phi = soft_particle(zs, pt.depth[:, None, None], fade_distance)
    return pt.kernel * fade[:, None, None] * phi


def accumulate(values, index, width: int, height: int):
    """Alpha-additive blend: scatter-add per-fragment values [N, B, B, C] (or [N, B, B])
    into an [H, W, C] (or [H, W]) image; index H*W is dropped."""
    tail = values.shape[3:]
    flat = values.reshape((-1,) + tail)
    out = jnp.zeros((height * width,) + tail, values.dtype)
    out = out.at[index.reshape(-1)].add(flat, mode="drop")
    return out.reshape((height, width) + tail)


#: A footprint class of more patch pixels than this is splatted a chunk of particles at a
#: time (under lax.scan), so that a frame's live memory is bounded whatever its particle
#: count: each patch pixel holds ~50 bytes of intermediates (world point, taps, weights)
#: while its class is summed, and at 512^2 with 65k particles one class alone was 10.9 GB.
SPLAT_CHUNK_PIXELS = 1 << 22


def splat_sum(view: View, width: int, height: int, buckets: tuple, pos: Positions,
              radius: PerParticle, fade: PerParticle, depth: DepthImage, fade_distance,
              weight=None, chunk_pixels: int = SPLAT_CHUNK_PIXELS, values=None):
    """Sum over particles and fragments of kappa*f*phi [* weight(patches, sel)] as an
    [H, W] image, one footprint class ((B, capacity), see `_buckets`) at a time, each with
    its own patch size B. weight(pt, sel) -> [n, B, B] for the particles `sel` of a class
    (a slice, or an int32 [n] index array for a class summed in chunks: index per-particle
    arrays with it, arr[sel]). values(cov, pt, sel), in place of weight: the fragments'
    values as any function of their coverage, [n, B, B, k] summed into [H, W, k], or a
    tuple of [n, B, B] summed into a tuple of [H, W] images, each by its own scatter (one
    pass over the patches for several sums: two sums this way cost 0.43 s where two passes
    cost 0.62 s, and one [n, B, B, 2] stack 0.76-0.89 s, for a 15k-particle frame at 256^2
    on a 2-core CPU). A class of more than chunk_pixels patch pixels is summed in chunks of
    chunk_pixels // B^2 particles (the same sum, in another order)."""
    def class_sum(bound, sel, keep=None):
        pt = patches(view, width, height, bound, pos[sel], radius[sel])
        cov = coverage(pt, fade[sel], depth, fade_distance)
        if weight is not None:
            cov = cov * weight(pt, sel)
        if values is not None:
            cov = values(cov, pt, sel)

        def one(v):
            if keep is not None:     # a chunk's padding slots (repeats of a real particle)
                zero = jnp.zeros((), v.dtype)       # (an int count stays int)
                v = jnp.where(keep.reshape(keep.shape + (1,) * (v.ndim - 1)), v, zero)
            return accumulate(v, pt.index, width, height)
        return jax.tree.map(one, cov)

    total = None     # the first class's sums give the images' shapes and dtypes
    start = 0
    for bound, cap in buckets:
        per = max(1, int(chunk_pixels) // (bound * bound))
        if cap <= per:
            part = class_sum(bound, slice(start, start + cap))
            total = part if total is None else jax.tree.map(jnp.add, total, part)
        else:
            chunks = -(-cap // per)
            idx = start + jnp.arange(chunks * per, dtype=jnp.int32).reshape(chunks, per)
            keep = idx < start + cap
            idx = jnp.minimum(idx, start + cap - 1)

            # the carry in the chunks' dtype (a float64 weight promotes, as a whole class
            # does); each chunk rematerialised under reverse mode, so that a gradient
            # does not keep every chunk's intermediates either
            part = jax.eval_shape(lambda: class_sum(bound, idx[0], keep[0]))
            if total is None:
                total = jax.tree.map(lambda p: jnp.zeros(p.shape, p.dtype), part)
            else:
                total = jax.tree.map(
                    lambda t, p: t.astype(jnp.promote_types(t.dtype, p.dtype)), total, part)

            @jax.checkpoint
            def body(acc, xs, bound=bound):
                return jax.tree.map(jnp.add, acc, class_sum(bound, *xs)), None
            total, _ = jax.lax.scan(body, total, (idx, keep))
        start += cap
    # no classes: the sums of no particles, in the shapes and dtypes they would have
    return class_sum(1, slice(0, 0)) if total is None else total


splat_sum_jit = stored_jit(splat_sum, static_argnames=("width", "height", "buckets",
                           "chunk_pixels"), keep=True)
# for a prepare of few items (`_prepare.ONE_SHOT_ITEMS`): compiled at level 0 on a CPU
splat_sum_once_jit = splat_sum_jit.one_shot_twin()
footprint_px_jit = stored_jit(footprint_px, static_argnames=("height",), one_shot=True,
                              keep=True)
