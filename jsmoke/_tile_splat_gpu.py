"""The screen-tile splat (`_tile_splat`) as one GPU kernel (Pallas, Triton back end).

`_tile_splat.tile_sums` scans batches of work items, each a tile's chunk of 32 particles:
XLA forms a batch's [batch, 32, 64] fragment values in memory, reduces them over the chunk
and scatters the [batch, 64] partial sums into the tiles (on an H200 at 512^2 with 65k
particles and 8192 items a step, 3.4 of a frame's ~8 ms went to the lit sum's fused
reduction and scatter, 1.2 ms to writing the fragment arrays, 1.5 ms to gaps between the
scan's kernels; the loop frame there 7.44 ms with 2048 items a step, 5.67 ms with this
kernel's first form, which took 2.56 ms of it, as on an H100: not bound by memory). Here one program
is one work item: it loads its tile's depths and loops over its chunk's particles, one
particle's t^2 fragments a step (a thread a pixel, one warp for each 32 of the tile's
pixels), forming their coverage and lit side in registers and summing them there; then it
adds the t^2 sums into its tile's pixels (atomic adds: a tile's items may run at once).
Nothing per fragment touches memory but the shadow map's taps. An unused item (the budget's
slack) returns at once, and the loop stops after an item's live particles.

A fragment's arithmetic sets the kernel's pace (its time has followed the loop step's
instruction count), so what fragments share is formed once: per pixel, outside the loop, the
ray and its light-space slopes (the fragment's world point lies on the pixel's ray at the
particle's depth, so each light-space coordinate is one multiply-add a fragment); per
particle, the centre divided by the radius (by XLA, before the kernel) and the blend point's
offset; the frame's divisors go in as reciprocals, and the shadow map comes scaled by
log2(e) / s, negated, with the bias added, so that a tap's soft weight is one multiply-add,
one exp2 and one reciprocal. A reciprocal and a floor-to-int are single PTX instructions
(`_rcp`, `_floor_int`: Triton's division adds 7 of range checks and scalings). These and the
rest above took the pixel mode's loop step from 156 to 113 SASS instructions and the kernel
at 1024^2 with 259k particles from 18.7 to 14.2 ms on an H100 (the binning's corner-tile
cut, `_tile_splat._disc_meets_tile`, then 11.2 ms). The map then came with a border of its
edge texels, so that the 4 taps are one index and constant offsets without clamps, and x/r,
y/r negated (the subtraction compiled to a sign flip and a multiply-add): 113 -> 107, the
kernel 11.19 -> 10.88 ms on an H200 (`docs/bench/loop/profile_gpu_kernel_pad_h200.log`).
Before that, this loop had taken the kernel 24.8 -> 18.6 ms at 1024^2 and 1.79 -> 1.36 ms at
512^2 with 65k, against the earlier form, a [chunk, t^2] block of fragments a program (16
particles, 4 warps) with its formulas written per fragment; the loop with those per-fragment
formulas was 24.0-24.4 ms, so the shared terms, not the loop, were the gain. Items of 32 to
128 particles ran alike (18.5-18.6 ms; 64 kept), one warp for 64 pixels took 20.4 ms; on an
H200, 256 particles ran alike too, and skipping a particle whose disc misses the tile inside
the loop (a branch around the step) gained nothing, 18.68 against 18.63 ms, where leaving
those pairs out of the binning gains 21%; skipping a particle's lit side where its coverage
is 0 over the whole tile (a max over the tile a step) cost more than it saved (27.0 against
24.2 ms, the earlier formulas; `docs/bench/loop/profile_gpu_kernel_loop_h100.log`).

The lit side is the uncached additive rung's, `_falloff.lit_and_falloff` at the point the
shadow mode looks up (`_shadow.shadow_point`): the soft weight of the 4 bilinear taps of the
shadow map (one-sided or centred) times the inverse-square falloff; in "center" mode it is
evaluated once per particle by XLA and read per fragment. The kernel writes these formulas
out (a Pallas kernel reads arrays through refs, not through the closures the XLA path takes);
`tests/test_tile_splat.py` holds them to `tile_sums`, which holds them to the patch splat.
What it does not cover, a spot cone and float64 (`supports`) and opacity maps (whose lit
side the loop forms otherwise), the caller sums by `tile_sums`. `interpret=True` runs the
kernel in Pallas's interpreter (the tests, on a CPU).

Shapes: the budget's work items [items] and candidates [items, chunk]; chunk and t^2 powers
of two (Triton's blocks); float32 throughout. A GPU's layout cuts the items at 64 particles
(`Layout.kernel_chunk`; the scan's hold 32).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from ._camera import View, pixel_slopes
from ._falloff import DIST2_FLOOR, LightFactor, lit_and_falloff
from ._shadow import SOFTNESS_FLOOR, per_fragment
from ._tile_splat import TileSplatBudget, binned, pad_empty, tile_grid, to_tiles, untile

LOG2E = 1.4426950408889634

#: the scalars' slots in the kernel's one float32 vector
_CAM, _LIGHT = 0, 16
_S = dict(tx=12, ty=13, inv_fade=14, beta=15,
          l_inv_t=28, l_inv_ta=29, l_near=30, l_far=31, l2_inv_soft=32, d02=33)
_NSCAL = 34


def supports(target, dtype) -> bool:
    """Whether the kernel computes this lit side: no spot cone (target a `LightFactor` whose
    cone is None, or None) and float32 particles."""
    cone = target.cone if isinstance(target, LightFactor) else None
    return cone is None and jnp.dtype(dtype) == jnp.float32


def _scalars(view: View, light: View | None, fade_distance, beta, log2e_over_s, target):
    f = lambda v: jnp.asarray(v, jnp.float32).reshape(-1)
    # the divisors the fragments share go in as reciprocals: a division is a slow
    # special-function op on a GPU, a product is not
    cam = [f(view.eye), f(view.right), f(view.up), f(view.forward),
           f(view.tan_half_fov * view.aspect), f(view.tan_half_fov), f(1.0 / fade_distance),
           f(0.0 if beta is None else beta)]
    if light is None:
        lit = [jnp.zeros(_NSCAL - _LIGHT, jnp.float32)]
    else:
        d02 = 1.0
        if target is not None:
            t = target.target if isinstance(target, LightFactor) else target
            d0 = jnp.asarray(t, jnp.float32) - light.eye
            d02 = jnp.sum(d0 * d0)
        lit = [f(light.eye), f(light.right), f(light.up), f(light.forward),
               f(1.0 / light.tan_half_fov), f(1.0 / (light.tan_half_fov * light.aspect)),
               f(light.near), f(light.far), f(log2e_over_s),
               f(d02)]
    out = jnp.concatenate(cam + lit)
    assert out.shape == (_NSCAL,), out.shape
    return out


def _kernel(scal_ref, item_ref, cand_ref, xr_ref, yr_ref, z_ref, zr_ref, f_ref, depth_ref,
            *refs, width: int, height: int, tile: int, chunk: int, lit: str, falloff: bool,
            one_sided: bool, map_size: int, approx: bool):
    # refs: [centre x, y, z (blend) | lit per particle (center)], [scaled, negated, padded
    # shadow map, [(n + 2)^2]], then the outputs' aliased inputs and the outputs (cov, [lit])
    n_out = 1 if lit == "none" else 2
    outs = refs[len(refs) - n_out:]
    refs = refs[:len(refs) - 2 * n_out]
    ntx, nty = tile_grid(width, height, tile)
    i = pl.program_id(0)
    it = item_ref[i]                                      # this item's tile (NT: unused)

    # an unused item (the budget's slack) adds nothing: its program returns at once
    @pl.when(it < ntx * nty)
    def _():
        sc = lambda k: scal_ref[k]
        npx = tile * tile
        lane = lax.broadcasted_iota(jnp.int32, (npx,), 0)
        col = (it % ntx) * tile + lane % tile
        row = (it // ntx) * tile + lane // tile
        sx, sy = pixel_slopes(col.astype(jnp.float32), row.astype(jnp.float32), width, height,
                              sc(_S["tx"]), sc(_S["ty"]))
        zscene = depth_ref[pl.ds(it * npx, npx)]
        sums = _item_sums(i, chunk, sc, cand_ref, xr_ref, yr_ref, z_ref, zr_ref, f_ref, refs,
                          sx, sy, zscene, lit=lit, falloff=falloff, one_sided=one_sided,
                          map_size=map_size, approx=approx)
        on = (col < width) & (row < height)               # the tile's pixels on screen
        for ref, v in zip(outs, sums):
            _add(ref, it * npx + lane, jnp.where(on, v, 0.0))


def _item_sums(i, chunk, sc, cand_ref, xr_ref, yr_ref, z_ref, zr_ref, f_ref, refs, sx, sy,
               zscene, *, lit, falloff, one_sided, map_size, approx):
    """Item i's sums over its tile's pixels [P] (coverage, [lit]), a loop over its
    particles, one particle's P fragments a step; sx, sy, zscene [P] the pixels' slopes and
    the opaque scene's depth; a particle's x, y and z come divided by its radius, x and y
    negated (xr = -x/r, yr = -y/r, zr = z/r: q = zr s + (xr, yr)), its depth z too. What a
    fragment's formulas share with its pixel (its ray and the ray's light-space slopes) is
    formed once, outside the loop, and what they share with its particle once a step: the
    fragment's world point, on the pixel's ray at the particle's depth, is affine in that
    depth, so each light-space coordinate is one multiply-add a fragment; the shadow map
    comes scaled and negated, -(depth + bias) log2(e) / s, so that a tap's soft weight is
    one multiply-add, one exp2 and one reciprocal."""
    inv_fade = sc(_S["inv_fade"])
    zsf = zscene * inv_fade                               # [P] the scene's depth / fade
    dot3 = lambda a, b: a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    if lit in ("pixel", "blend"):
        e, rt, up, fw = ([sc(_CAM + o + k) for k in range(3)] for o in (0, 3, 6, 9))
        le = [sc(_LIGHT + k) for k in range(3)]
        lrt, lup, lfw = ([sc(_LIGHT + o + k) for k in range(3)] for o in (3, 6, 9))
        dirn = [fw[k] + sx * rt[k] + sy * up[k] for k in range(3)]   # [P] the ray a unit depth
        d_eye = [e[k] - le[k] for k in range(3)]
        ms = float(map_size)
        # texel coordinates u = s n - 1/2 = (l_x / l_z) (n / 2) / tan_a + (n - 1) / 2
        cu = 0.5 * ms * sc(_S["l_inv_ta"])
        cv = 0.5 * ms * sc(_S["l_inv_t"])
        bx, by, bz = dot3(dirn, lrt) * cu, dot3(dirn, lup) * cv, dot3(dirn, lfw)
        beta = sc(_S["beta"])

    m = f_ref.shape[0] - 1
    # the item's live candidates come first (the rest are M, the empty one): the loop stops
    # after them, a padded item's slack costing nothing
    n = jnp.sum((cand_ref[pl.ds(i * chunk, chunk)] < m).astype(jnp.int32))

    def step(j, acc):
        c = cand_ref[i * chunk + j]
        zz, zr = z_ref[c], zr_ref[c]
        qx = zr * sx + xr_ref[c]
        qy = zr * sy + yr_ref[c]
        k1 = jnp.maximum(1.0 - (qx * qx + qy * qy), 0.0)
        # Lorach's contrast curve of `_splat.soft_particle` (p = 2): 2 u^2 up to u = 1/2,
        # then 1 - 2 (1 - u)^2, written 4 u - 1 - 2 u^2 so that both share u^2
        u = jnp.clip(zsf - zz * inv_fade, 0.0, 1.0)
        a = 2.0 * (u * u)
        phi = jnp.where(u <= 0.5, a, 4.0 * u - 1.0 - a)
        cov = (k1 * k1) * f_ref[c] * phi
        if lit == "none":
            return (acc[0] + cov,)
        if lit == "center":
            return acc[0] + cov, acc[1] + cov * refs[0][c]
        # the fragment's offset from the light, d = d0 + zp dirn: the eye's offset and the
        # particle's depth, or blended toward its centre p, (1 - b)(e - l) + b (p - l) and
        # (1 - b) z (`_shadow.shadow_point`'s w (1 - b) + p b)
        if lit == "blend":
            d0 = [(1.0 - beta) * d_eye[k] + beta * (refs[k][c] - le[k]) for k in range(3)]
            zp = (1.0 - beta) * zz
        else:
            d0, zp = d_eye, zz
        val = 1.0
        if map_size:
            val = _shadow_taps(refs[-1], dot3(d0, lrt) * cu + zp * bx,
                               dot3(d0, lup) * cv + zp * by, dot3(d0, lfw) + zp * bz, sc,
                               map_size, one_sided, approx)
        if falloff:
            # |d|^2 of d itself: expanded in zp it would be a difference of large terms
            # where the light is near the smoke and the eye far from both
            d = [d0[k] + zp * dirn[k] for k in range(3)]
            val = val * sc(_S["d02"]) * _rcp(jnp.maximum(dot3(d, d), DIST2_FLOOR), approx)
        return acc[0] + cov, acc[1] + cov * val

    zero = jnp.zeros_like(sx)
    return lax.fori_loop(0, n, step, (zero,) * (1 if lit == "none" else 2))


def _shadow_taps(nmap, lu, lv, lz, sc, map_size: int, one_sided: bool, approx: bool):
    """`_shadow.shadow_factor` written out for fragments [P]: the soft weights of the 4
    bilinear taps of the shadow map around light-space point (x, y, z), given as lu = x (n /
    2) / tan_a, lv = y (n / 2) / tan, lz = z (n the map's side); 1 outside the light's
    frustum. nmap the map scaled and negated as `_item_sums` says, with a border of its edge
    texels, [(n + 2) * (n + 2)]."""
    ms = float(map_size)
    off = 0.5 * ms - 0.5
    # lz = 0 gives inf or nan below, but lies outside (lz > near > 0), where uu, vv are 0
    iz = _rcp(lz, approx)
    uu, vv = lu * iz + off, lv * iz + off                 # texel coordinates
    inside = (lz > sc(_S["l_near"])) & (lz < sc(_S["l_far"])) & (uu >= -0.5) & \
        (uu <= ms - 0.5) & (vv >= -0.5) & (vv <= ms - 0.5)
    uu, vv = jnp.where(inside, uu, 0.0), jnp.where(inside, vv, 0.0)
    i0, j0 = _floor_int(uu, approx), _floor_int(vv, approx)   # in [-1, n - 1] inside
    fu, fv = uu - i0.astype(jnp.float32), vv - j0.astype(jnp.float32)
    # the map comes with a border of its edge texels, [(n + 2) * (n + 2)]: the taps (i0, j0)
    # to (i0 + 1, j0 + 1) are then padded texels (i0 + 1, j0 + 1) to (i0 + 2, j0 + 2), one
    # index and three constant offsets, no clamps
    n2 = map_size + 2
    at = j0 * n2 + i0 + (n2 + 1)
    # sigma(m / s) = 1 / (1 + 2^(-m log2(e) / s)), m = depth + bias - z; one-sided
    # 2 sigma(min(m, 0) / s) (`_shadow.soft_step`), its factor 2 taken once after the taps'
    # bilinear blend
    lz2 = lz * sc(_S["l2_inv_soft"])
    if one_sided:
        tap = lambda at: _rcp(1.0 + jnp.exp2(jnp.maximum(lz2 + nmap[at], 0.0)), approx)
    else:
        tap = lambda at: _rcp(1.0 + jnp.exp2(lz2 + nmap[at]), approx)
    ta = tap(at)
    ta = ta + fu * (tap(at + 1) - ta)
    tb = tap(at + n2)
    tb = tb + fu * (tap(at + n2 + 1) - tb)
    blend = ta + fv * (tb - ta)
    return jnp.where(inside, 2.0 * blend if one_sided else blend, 1.0)


def _rcp(x, approx: bool):
    """1 / x. Compiled, PTX's rcp.approx.ftz.f32 (one special-function op, within 1 ulp):
    Triton writes a float32 division as div.full.f32, which adds range checks and scalings,
    8 instructions of the pixel mode's loop step (156 of them with its 6 divisions, 1 / r,
    the light-space depth's and the 4 taps'; 1 / r now comes from XLA). The divisors here
    are a tap's 1 + 2^x >= 1, the light-space depth (0 only outside the light's frustum,
    where the result is not used) and the falloff's squared distance (floored at
    `DIST2_FLOOR`), so flushing subnormals changes nothing. In Pallas's interpreter
    (`interpret=True`, a CPU, which runs no PTX) a plain division."""
    return _ptx("rcp.approx.ftz.f32", x, jnp.float32) if approx else 1.0 / x


def _floor_int(x, approx: bool):
    """floor(x) as int32 for |x| well inside int32's range (texel coordinates). Compiled, one
    PTX cvt.rmi.s32.f32 instead of a floor and a conversion that clamps to int32's range
    first (4 instructions); in the interpreter, floor and convert."""
    return _ptx("cvt.rmi.s32.f32", x, jnp.int32) if approx else jnp.floor(x).astype(jnp.int32)


def _ptx(instruction: str, x, dtype):
    """One PTX instruction `instruction out, x;` applied to float32 x elementwise, its
    result of dtype (float32 or int32)."""
    out = "f" if dtype == jnp.float32 else "r"
    [y] = plgpu.elementwise_inline_asm(f"{instruction} $0, $1;", args=[x],
                                       constraints=f"={out},f", pack=1,
                                       result_shape_dtypes=[jax.ShapeDtypeStruct(x.shape, dtype)])
    return y


def _add(ref, at, v):
    """ref[at] += v, atomically (another item of the same tile may add at once)."""
    plgpu.atomic_add(ref, (at,), v)


def kernel_sums(view: View, width: int, height: int, budget: TileSplatBudget, pos, radius,
                fade, depth, fade_distance, *, light: View | None = None, shadow_map=None,
                bias=0.0, softness=1.0, one_sided: bool = False, target=None,
                mode: str = "pixel", beta=None, with_lit: bool = False,
                with_overflow: bool = False, interpret: bool = False):
    """`_tile_splat.tile_sums` by the kernel: the coverage sum [H, W] and, with_lit, the lit
    sum [H, W] of the lit side `lit_and_falloff(light, shadow_map, bias, softness, one_sided,
    target)` (shadow_map None: no shadow; target None: no falloff) evaluated where `mode`
    says; `(sums, bits)` with_overflow, as `tile_sums`. pos [M, 3], radius [M], fade [M]
    float32; depth [H, W] the opaque scene's view depth."""
    if not supports(target, pos.dtype):
        raise ValueError("the tile-splat kernel takes float32 and no spot cone "
                         "(`_tile_splat_gpu.supports`); use `_tile_splat.tile_sums`")
    tile, chunk = budget.tile, budget.chunk
    if chunk & (chunk - 1) or tile & (tile - 1):
        raise ValueError(f"the tile-splat kernel needs a chunk and a tile side that are powers "
                         f"of two (Triton's blocks), got chunk {chunk}, tile {tile}")
    if with_lit and light is None and (shadow_map is not None or target is not None):
        raise ValueError("kernel_sums: a shadow map or a falloff needs the light's view")
    ntx, nty = tile_grid(width, height, tile)
    nt, npx = ntx * nty, tile * tile
    b = binned(view, width, height, budget, pos, radius, fade)
    # the scene's depth by tiles [(NT + 1) * P]: one row per tile, one more for unused items
    dp = pad_empty(to_tiles(depth, tile), 0.0).reshape(-1)
    lit = "none"
    extra = []
    # log2(e) / s: the soft weight's exponent in base 2 (the map's scale and the kernel's)
    log2e_over_s = LOG2E / jnp.maximum(softness, SOFTNESS_FLOOR)
    if with_lit:
        if not per_fragment(mode):
            lit = "center"
            extra = [pad_empty(lit_and_falloff(light, shadow_map, bias, softness, one_sided,
                                          target)(pos), 0.0)]
        else:
            lit = mode
            if mode == "blend":
                if beta is None:
                    raise ValueError("blend mode needs beta (render.shadow_blend)")
                extra = [pad_empty(pos[:, k], 0.0) for k in range(3)]
            if shadow_map is not None:
                smap = jnp.pad(shadow_map.astype(jnp.float32), 1, mode="edge").reshape(-1)
                # -(depth + bias) log2(e) / s: a tap's exponent is one multiply-add
                extra.append(-(smap + bias) * log2e_over_s)
    map_size = int(shadow_map.shape[0]) if (lit in ("pixel", "blend")
                                            and shadow_map is not None) else 0
    scal = _scalars(view, light if with_lit else None, fade_distance, beta, log2e_over_s,
                    target if with_lit else None)
    n_out = 2 if with_lit else 1
    size = (nt + 1) * npx
    # x, y, z over the radius, x and y negated: a fragment's q is then one multiply-add an
    # axis, q = z/r s + (-x/r)
    ins = [scal, b.item_tile, b.cand.reshape(-1), -b.x / b.radius, -b.y / b.radius, b.z,
           b.z / b.radius, b.fade, dp] + extra
    zeros = jnp.zeros((size,), jnp.float32)
    call = pl.pallas_call(
        partial(_kernel, width=width, height=height, tile=tile, chunk=chunk, lit=lit,
                falloff=with_lit and target is not None, one_sided=one_sided,
                map_size=map_size, approx=not interpret),
        out_shape=[jax.ShapeDtypeStruct((size,), jnp.float32)] * n_out,
        grid=(budget.items,),
        input_output_aliases={len(ins) + k: k for k in range(n_out)},
        interpret=interpret,
        # one warp for each 32 of the tile's pixels: a thread holds one pixel's sums
        compiler_params=None if interpret else plgpu.CompilerParams(
            num_warps=max(1, npx // 32), num_stages=1),
        name="jsmoke_tile_splat",
    )
    acc = call(*ins, *([zeros] * n_out))
    out = tuple(untile(a[:nt * npx].reshape(nt, npx), width, height, tile) for a in acc)
    out = out if with_lit else out[0]
    return (out, b.overflow) if with_overflow else out
