"""The screen-tile splat (`_tile_splat`) as one GPU kernel (Pallas, Triton back end).

`_tile_splat.tile_sums` scans batches of work items, each a tile's chunk of 32 particles:
XLA forms a batch's [batch, 32, 64] fragment values in memory, reduces them over the chunk
and scatters the [batch, 64] partial sums into the tiles (on an H200 at 512^2 with 65k
particles and 8192 items a step, 3.4 of a frame's ~8 ms went to the lit sum's fused
reduction and scatter, 1.2 ms to writing the fragment arrays, 1.5 ms to gaps between the
scan's kernels; the loop frame there 7.44 ms with 2048 items a step, 5.67 ms with this
kernel, which takes 2.56 ms of it, as on an H100: not bound by memory). Here one program
is one work item: it loads its chunk's particles and its tile's depths, forms the chunk x
t^2 fragments' coverage (and lit side) in registers, sums them over the chunk and adds the
t^2 sums into its tile's pixels (atomic adds: a tile's items may run at once). Nothing per
fragment touches memory but the shadow map's taps. An unused item (the budget's slack)
returns at once, and the divisors that a particle's or the frame's fragments share go in
as reciprocals (1 / r, 1 / the fade distance, 1 / the softness, 1 / the light's tangents;
one division a fragment is left for the light's depth): on an H100 at 512^2 the kernel
2.58 -> 2.40 ms (one machine). Cutting further made it slower, on another 2.62 -> 3.23
ms (one denominator for the 4 taps' soft weights, the light coordinates affine in the
pixel's slopes with 9 coefficients a particle; 2.86 ms with 8 warps): more values live a
thread, not fewer operations, set the kernel's pace.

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
of two (Triton's blocks); float32 throughout. A GPU's layout cuts the items at 16 particles
(`Layout.kernel_chunk`; the scan's hold 32): on an H100 the kernel 2.37 -> 1.92 ms at 512^2
against 32.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from ._camera import View
from ._falloff import DIST2_FLOOR, LightFactor, lit_and_falloff
from ._shadow import SOFTNESS_FLOOR, per_fragment
from ._tile_splat import TileSplatBudget, binned, pad_empty, tile_grid, to_tiles, untile

#: the scalars' slots in the kernel's one float32 vector
_CAM, _LIGHT = 0, 16
_S = dict(tx=12, ty=13, inv_fade=14, beta=15,
          l_inv_t=28, l_inv_ta=29, l_near=30, l_far=31, bias=32, inv_soft=33, d02=34)
_NSCAL = 36


def supports(target, dtype) -> bool:
    """Whether the kernel computes this lit side: no spot cone (target a `LightFactor` whose
    cone is None, or None) and float32 particles."""
    cone = target.cone if isinstance(target, LightFactor) else None
    return cone is None and jnp.dtype(dtype) == jnp.float32


def _scalars(view: View, light: View | None, fade_distance, beta, bias, softness, target):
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
               f(light.near), f(light.far), f(bias),
               f(1.0 / jnp.maximum(softness, SOFTNESS_FLOOR)), f(d02), f(0.0)]
    out = jnp.concatenate(cam + lit)
    assert out.shape == (_NSCAL,), out.shape
    return out


def _soft(margin, inv_s, one_sided: bool):
    """`_shadow.soft_step` written out: sigma(margin / s), one-sided 2 sigma(min(m, 0) / s),
    with inv_s = 1 / s."""
    if one_sided:
        return 2.0 / (1.0 + jnp.exp(-jnp.minimum(margin, 0.0) * inv_s))
    return 1.0 / (1.0 + jnp.exp(-margin * inv_s))


def _kernel(scal_ref, item_ref, cand_ref, x_ref, y_ref, z_ref, r_ref, f_ref, depth_ref,
            *refs, width: int, height: int, tile: int, chunk: int, lit: str, falloff: bool,
            one_sided: bool, map_size: int):
    # refs: [centre x, y, z (blend) | lit per particle (center)], [shadow map], then the
    # outputs' aliased inputs and the outputs (cov, [lit])
    n_out = 1 if lit == "none" else 2
    outs = refs[len(refs) - n_out:]
    refs = refs[:len(refs) - 2 * n_out]
    ntx, nty = tile_grid(width, height, tile)
    i = pl.program_id(0)
    it = item_ref[i]                                      # this item's tile (NT: unused)

    # an unused item (the budget's slack) adds nothing: its program returns at once
    @pl.when(it < ntx * nty)
    def _():
        _item(i, it, scal_ref, cand_ref, x_ref, y_ref, z_ref, r_ref, f_ref, depth_ref, refs,
              outs, width=width, height=height, tile=tile, chunk=chunk, lit=lit,
              falloff=falloff, one_sided=one_sided, map_size=map_size)


def _item(i, it, scal_ref, cand_ref, x_ref, y_ref, z_ref, r_ref, f_ref, depth_ref, refs, outs,
          *, width, height, tile, chunk, lit, falloff, one_sided, map_size):
    """One work item's sums added into its tile (the body of `_kernel`)."""
    sc = lambda k: scal_ref[k]
    ntx, _ = tile_grid(width, height, tile)
    npx = tile * tile
    cd = cand_ref[pl.ds(i * chunk, chunk)]                # [C] its particles (M: none)
    lane = lax.broadcasted_iota(jnp.int32, (npx,), 0)
    col = (it % ntx) * tile + lane % tile
    row = (it // ntx) * tile + lane // tile
    on = (col < width) & (row < height)
    sx = ((col.astype(jnp.float32) + 0.5) / width * 2.0 - 1.0) * sc(_S["tx"])
    sy = (1.0 - (row.astype(jnp.float32) + 0.5) / height * 2.0) * sc(_S["ty"])
    zscene = depth_ref[pl.ds(it * npx, npx)]

    zz = z_ref[cd][:, None]                               # [C, 1]
    ir = 1.0 / r_ref[cd][:, None]                         # [C, 1] one division a particle
    qx = (zz * sx[None, :] - x_ref[cd][:, None]) * ir     # [C, P]
    qy = (zz * sy[None, :] - y_ref[cd][:, None]) * ir
    k1 = jnp.maximum(1.0 - (qx * qx + qy * qy), 0.0)
    kap = jnp.where(on[None, :], k1 * k1, 0.0)
    # Lorach's contrast curve of `_splat.soft_particle` (p = 2)
    u = jnp.clip((zscene[None, :] - zz) * sc(_S["inv_fade"]), 0.0, 1.0)
    lo, hi = 2.0 * u, 2.0 * (1.0 - u)
    phi = jnp.where(u <= 0.5, 0.5 * lo * lo, 1.0 - 0.5 * hi * hi)
    cov = kap * f_ref[cd][:, None] * phi
    at = it * npx + lane
    _add(outs[0], at, jnp.sum(cov, axis=0))
    if lit == "none":
        return
    if lit == "center":
        w = refs[0][cd][:, None]
        _add(outs[1], at, jnp.sum(cov * w, axis=0))
        return

    # the fragment's world point on the pixel's ray at the particle's depth
    e = [sc(_CAM + k) for k in range(3)]
    rt = [sc(_CAM + 3 + k) for k in range(3)]
    up = [sc(_CAM + 6 + k) for k in range(3)]
    fw = [sc(_CAM + 9 + k) for k in range(3)]
    world = [e[k] + zz * (fw[k] + sx[None, :] * rt[k] + sy[None, :] * up[k]) for k in range(3)]
    if lit == "blend":                                    # w (1 - b) + c b
        b = sc(_S["beta"])
        world = [world[k] * (1.0 - b) + refs[k][cd][:, None] * b for k in range(3)]
    le = [sc(_LIGHT + k) for k in range(3)]
    d = [world[k] - le[k] for k in range(3)]
    val = jnp.ones_like(cov)
    if map_size:
        smap = refs[-1]
        dot = lambda o: d[0] * sc(_LIGHT + o) + d[1] * sc(_LIGHT + o + 1) + \
            d[2] * sc(_LIGHT + o + 2)
        lx, ly, lz = dot(3), dot(6), dot(9)
        iz = 1.0 / jnp.where(jnp.abs(lz) > 1e-12, lz, 1e-12)
        s_ = 0.5 * (lx * iz * sc(_S["l_inv_ta"]) + 1.0)
        t_ = 0.5 * (ly * iz * sc(_S["l_inv_t"]) + 1.0)
        inside = (lz > sc(_S["l_near"])) & (lz < sc(_S["l_far"])) & (s_ >= 0) & (s_ <= 1) & \
            (t_ >= 0) & (t_ <= 1)
        s_ = jnp.where(inside, s_, 0.5)
        t_ = jnp.where(inside, t_, 0.5)
        uu = s_ * map_size - 0.5
        vv = t_ * map_size - 0.5
        i0, j0 = jnp.floor(uu), jnp.floor(vv)
        fu, fv = uu - i0, vv - j0
        i0, j0 = i0.astype(jnp.int32), j0.astype(jnp.int32)
        ci = lambda q: jnp.clip(q, 0, map_size - 1)
        ia, ib, ja, jb = ci(i0), ci(i0 + 1), ci(j0), ci(j0 + 1)
        bias, inv_s = sc(_S["bias"]), sc(_S["inv_soft"])
        tap = lambda jj, ii: _soft(smap[jj * map_size + ii] + bias - lz, inv_s, one_sided)
        lit_v = ((1 - fu) * (1 - fv) * tap(ja, ia) + fu * (1 - fv) * tap(ja, ib)) + \
            ((1 - fu) * fv * tap(jb, ia) + fu * fv * tap(jb, ib))
        val = jnp.where(inside, lit_v, 1.0)
    if falloff:
        dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        val = val * (sc(_S["d02"]) / jnp.maximum(dd, DIST2_FLOOR))
    _add(outs[1], at, jnp.sum(cov * val, axis=0))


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
                extra.append(shadow_map.reshape(-1).astype(jnp.float32))
    map_size = int(shadow_map.shape[0]) if (lit in ("pixel", "blend")
                                            and shadow_map is not None) else 0
    scal = _scalars(view, light if with_lit else None, fade_distance, beta, bias, softness,
                    target if with_lit else None)
    n_out = 2 if with_lit else 1
    size = (nt + 1) * npx
    ins = [scal, b.item_tile, b.cand.reshape(-1), b.x, b.y, b.z, b.radius, b.fade, dp] + extra
    zeros = jnp.zeros((size,), jnp.float32)
    call = pl.pallas_call(
        partial(_kernel, width=width, height=height, tile=tile, chunk=chunk, lit=lit,
                falloff=with_lit and target is not None, one_sided=one_sided,
                map_size=map_size),
        out_shape=[jax.ShapeDtypeStruct((size,), jnp.float32)] * n_out,
        grid=(budget.items,),
        input_output_aliases={len(ins) + k: k for k in range(n_out)},
        interpret=interpret,
        compiler_params=None if interpret else plgpu.CompilerParams(num_warps=4,
                                                                    num_stages=1),
        name="jsmoke_tile_splat",
    )
    acc = call(*ins, *([zeros] * n_out))
    out = tuple(untile(a[:nt * npx].reshape(nt, npx), width, height, tile) for a in acc)
    out = out if with_lit else out[0]
    return (out, b.overflow) if with_overflow else out
