"""Which layout of the fragment cache reads fastest: the experiment behind _fragcache's design.

    python benchmarks/profile_layouts.py --size 512 --particles 65536

Times (medians after warm-up, block_until_ready) the softness-dependent lit sum of one frame
in several layouts of the same fragments, checks each against the library's `lit_sum`, and
times the rasteriser's pieces on the 10,240-face benchmark mesh. Layouts:

  sorted+runs   fragments sorted by pixel, 36 B each (index, 4 weights, 4 margins), run
                sums inside chunks of 256, then a scatter (the design before slabs)
  slab L        each pixel's fragments padded to a multiple of L ("slabs" of one pixel):
                a fused sum over each slab, then a scatter of one value per slab; 32 B
                a fragment (4 weights, 4 margins), 4 B a slab
  slab-gather L the same slabs, 20 B a fragment (coverage, bilinear fractions, light depth,
                texel): the 4 stored depths are gathered from the (L2-resident) map
  kernel        (GPU) the library's one-pass Pallas kernel (jsmoke/_litsum_gpu.py), and
                its 20 B gather variant

H100, 512^2, 65,538 particles, 1.13e8 live fragments (2026-12-14): sorted+runs 7.2 ms; slab
16/32/64 12.8/23.3/12.5 ms; slab-gather 32 29.9 ms: XLA's fused slab reduction ran at ~0.3
TB/s, so the slabs were dropped for the kernel.
"""

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jsmoke import _fragcache as FC
from jsmoke._bench import median_seconds, scene_for
from jsmoke._fragcache import fragment_args
from jsmoke._params import Params
from jsmoke._prepare import prepare
from jsmoke._shadow import texel_coords
from jsmoke._splat import coverage, patches


def slab_layout(index, hw, L, cap):
    """dest [C] slot of each fragment in the slab layout (cap*L: dropped), slab_pixel [cap]."""
    live = index < hw
    ci = jnp.minimum(index, hw - 1)
    cnt = jnp.zeros(hw + 1, jnp.int32).at[index].add(1)[:hw]
    first = jnp.cumsum(cnt) - cnt
    ns = (cnt + L - 1) // L
    sstart = jnp.cumsum(ns) - ns
    rank = jnp.arange(index.shape[0], dtype=jnp.int32) - first[ci]
    dest = jnp.where(live, sstart[ci] * L + rank, cap * L)
    slab_pixel = jnp.full(cap, hw, jnp.int32).at[dest // L].set(index, mode="drop")
    return dest, slab_pixel, jnp.sum(ns)


def gather_record(fr, cfg, capacity):
    """Per fragment (cov, fu, fv, z - bias, texel base into the edge-padded map), sorted as
    the library's cache is."""
    sm = fr.smoke
    smap = fr.shadow_map
    size = smap.shape[0]
    recs = []
    start = 0
    for bound, cap in cfg.buckets:
        sl = slice(start, start + cap)
        pt = patches(fr.view, cfg.width, cfg.height, bound, sm.pos[sl], sm.radius[sl])
        c = coverage(pt, sm.fade[sl], fr.mesh.depth, cfg.soft_fade_distance)
        tc = texel_coords(fr.light_view, size, pt.world)
        # the edge-padded map's index of the lower-left tap (clamping = the padding)
        base = (jnp.clip(tc.j0, -1, size - 1) + 1) * (size + 2) + \
            jnp.clip(tc.i0, -1, size - 1) + 1
        recs.append((pt.index.reshape(-1), jnp.where(tc.inside, c, 0.0).reshape(-1),
                     tc.fu.reshape(-1), tc.fv.reshape(-1),
                     (tc.z - cfg.bias).reshape(-1), base.reshape(-1)))
        start += cap
    idx, cov, fu, fv, zb, base = (jnp.concatenate(x) for x in zip(*recs))
    hw = cfg.width * cfg.height
    key = jnp.where(cov > 0, idx, hw)
    order = jnp.argsort(key, stable=True)[:capacity]
    padded = jnp.pad(smap, 1, mode="edge").reshape(-1)
    return key[order], cov[order], fu[order], fv[order], zb[order], base[order], padded


def gather_kernel(softness, cov, fu, fv, zb, base, index, padded, hw):
    """The lit-sum kernel of _litsum_gpu reading 20 B a fragment and gathering the 4 stored
    depths from the edge-padded map (an experiment: is L2 cheaper than DRAM here?)."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plgpu

    from jsmoke._litsum_gpu import run_emitter
    block = 1024
    count = cov.shape[0]
    s2 = int(round(padded.shape[0] ** 0.5))

    def kern(s_ref, cov_ref, fu_ref, fv_ref, zb_ref, base_ref, idx_ref, map_ref, _, out_ref):
        start = pl.program_id(0) * block
        s = s_ref[0]
        sl = pl.ds(start, block)
        cv, u, v, zz, b = cov_ref[sl], fu_ref[sl], fv_ref[sl], zb_ref[sl], base_ref[sl]
        sig = lambda z: 1.0 / (1.0 + jnp.exp(-(z - zz) / s))
        val = cv * ((1 - u) * (1 - v) * sig(map_ref[b]) + u * (1 - v) * sig(map_ref[b + 1])
                    + (1 - u) * v * sig(map_ref[b + s2]) + u * v * sig(map_ref[b + s2 + 1]))
        run_emitter(idx_ref, start, block, count, hw)(out_ref, val)

    call = pl.pallas_call(kern, out_shape=jax.ShapeDtypeStruct((hw,), jnp.float32),
                          grid=(count // block,), input_output_aliases={8: 0},
                          compiler_params=plgpu.CompilerParams(num_warps=8, num_stages=1))
    return call(jnp.reshape(softness, (1,)).astype(jnp.float32), cov, fu, fv, zb, base, index,
                padded, jnp.zeros(hw, jnp.float32))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--particles", type=int, default=65536)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--raster", action="store_true", help="also time the rasteriser's pieces")
    a = ap.parse_args()
    out = {"device": jax.devices()[0].device_kind}
    t0 = time.perf_counter()
    scene = scene_for((), particles=a.particles, size=a.size, shadow_map=512, bound_scale=1.0,
                      shadow_mode="pixel", scao_mode="flat")
    prep = prepare(scene)
    fr, cfg = prep.frame(0), prep.cfg
    jax.block_until_ready(fr)
    out["prepare_s"] = time.perf_counter() - t0
    assert cfg.cached
    lib, lo = fr.smoke.cache, fr.smoke.lit_outside   # the library's layout (slabs on a CPU)
    args = fragment_args(fr, cfg)
    live = int(FC.count_jit(*args).sum())
    # the flat pixel-sorted layout, which the other variants start from
    c, _ = FC.build_jit(*args, capacity=-(-live // 1024) * 1024)
    s = Params.from_scene(scene).softness
    w, h = cfg.width, cfg.height
    hw = w * h
    out["live_fragments"] = live
    out["capacity"] = int(c.index.shape[0])
    cnt = np.bincount(np.asarray(c.index), minlength=hw + 1)[:hw]
    out["covered_px"] = int((cnt > 0).sum())
    out["max_per_px"] = int(cnt.max())
    lay = cfg.layout
    ref = jax.jit(lambda s, c, lo: FC.lit_sum(c, lo, s, w, h, lay))
    want = np.asarray(ref(s, lib, lo))
    times = {}
    errs = {}

    def record(name, fn, args):
        got = np.asarray(fn(*args))
        errs[name] = float(np.abs(got - want).max() / np.abs(want).max())
        times[name] = 1e3 * median_seconds(lambda: fn(*args), a.repeats)

    record("library lit_sum (the kernel on a GPU, slabs on a CPU)", ref, (s, lib, lo))
    xla = jax.jit(lambda s, c, lo: lo + FC._scatter(FC._fragment_values(c, s)[0], c.index, w, h,
                                                                 lay))
    record("sorted+runs (XLA)", xla, (s, c, lo))

    def jvp_of(f):
        return jax.jit(lambda s, *xs: jax.jvp(lambda t: f(t, *xs), (s,), (jnp.ones_like(s),)))

    jv = jvp_of(lambda t, c, lo: FC.lit_sum(c, lo, t, w, h, lay))
    record("library lit_sum jvp", lambda *xs: jv(*xs)[0], (s, lib, lo))
    dgot = np.asarray(jv(s, lib, lo)[1])
    dwant = np.asarray(jax.jit(lambda s, c: FC._scatter(FC._fragment_values(c, s)[1], c.index,
                                                        w, h, lay))(s, c))
    errs["library d/dsoftness vs XLA"] = float(np.abs(dgot - dwant).max() / np.abs(dwant).max())

    for L in (16, 32, 64):
        cap0 = -(-(live // L + out["covered_px"]) // 1024) * 1024
        dest, spix, nslab = jax.jit(slab_layout, static_argnums=(1, 2, 3))(c.index, hw, L, cap0)
        nslab = int(nslab)
        out[f"slabs_{L}"] = nslab
        cap = nslab
        spix = spix[:cap]
        W = jnp.zeros((cap * L, 4)).at[dest].set(c.weight, mode="drop").reshape(cap, L, 4)
        M = jnp.zeros((cap * L, 4)).at[dest].set(c.margin, mode="drop").reshape(cap, L, 4)

        def slab_sum(s, W, M, spix, lo):
            v = jnp.sum(W * FC.soft_step(M, s), axis=(1, 2))
            return lo.reshape(-1) + jnp.zeros(hw).at[spix].add(
                v, mode="drop", indices_are_sorted=True)

        def slab_both(s, W, M, spix, lo):
            sig = FC.soft_step(M, s)
            v = jnp.sum(W * sig, axis=(1, 2))
            dv = jnp.sum(W * (-sig * (1 - sig) * M / (s * s)), axis=(1, 2))
            z = jnp.zeros(hw)
            return (lo.reshape(-1) + z.at[spix].add(v, mode="drop", indices_are_sorted=True),
                    z.at[spix].add(dv, mode="drop", indices_are_sorted=True))

        f1 = jax.jit(lambda *xs: slab_sum(*xs).reshape(h, w))
        record(f"slab {L}", f1, (s, W, M, spix, lo))
        f2 = jax.jit(lambda *xs: slab_both(*xs)[0].reshape(h, w))
        record(f"slab {L} value+dsoftness", f2, (s, W, M, spix, lo))
        if L == 32:
            key, cov, fu, fv, zb, base, padded = jax.jit(
                gather_record, static_argnums=(1, 2))(fr, cfg, int(c.index.shape[0]))
            put = lambda x: jnp.zeros((cap * L,), x.dtype).at[dest].set(x, mode="drop") \
                .reshape(cap, L)
            G = [put(x) for x in (cov, fu, fv, zb, base)]
            S2 = fr.shadow_map.shape[0] + 2
            offs = jnp.array([0, 1, S2, S2 + 1], jnp.int32)

            def gsum(s, cov, fu, fv, zb, base, padded, spix, lo):
                z4 = padded[base[..., None] + offs]
                sig = FC.soft_step(z4 - zb[..., None], s)
                b = jnp.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], -1)
                v = jnp.sum(cov * jnp.sum(b * sig, -1), axis=1)
                return (lo.reshape(-1) + jnp.zeros(hw).at[spix].add(
                    v, mode="drop", indices_are_sorted=True)).reshape(h, w)

            record("slab-gather 32", jax.jit(gsum), (s, *G, padded, spix, lo))
            del G
            if lay.platform == "gpu":
                assert bool(jnp.all(key == c.index))
                gk = jax.jit(lambda *xs: (lo.reshape(-1) + gather_kernel(*xs, hw)).reshape(h, w))
                record("kernel-gather (20 B + 4 taps from L2)", gk,
                       (s, cov, fu, fv, zb, base, key, padded))
            del cov, fu, fv, zb, base, key
        del W, M

    out["lit_sum_ms"] = times
    out["rel_err_vs_library"] = errs
    out["cache_bytes_36B_gb"] = live * 36 / 1e9

    if a.raster:
        import trimesh

        from jsmoke._bench import bench_raster
        from jsmoke._camera import make_view
        from jsmoke._raster import _bin, _tile_ranges, tile_capacity, tile_grid

        m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
        av = np.asarray(m.vertices)[np.asarray(m.faces)]
        tris = jnp.asarray(np.concatenate([av + [-0.6, 0, 0], av * 0.6 + [0.9, 0.2, 0.3]]),
                           jnp.float32)
        cam = make_view((0, 0.5, 4.5), (0, 0, 0), (0, 1, 0), 45.0, 1.0, 0.1, 20.0)
        rast = {}
        for tile in (8, 16, 32):
            k = tile_capacity(cam, tris, 512, 512, tile=tile)
            ntx, nty = tile_grid(512, 512, tile)
            rng = jax.jit(_tile_ranges, static_argnums=(2, 3, 4, 5))(cam, tris, 512, 512,
                                                                     False, tile)
            tx0, tx1, ty0, ty1, lv = (np.asarray(x) for x in rng)
            per = np.zeros((nty + 1, ntx + 1))
            for i in np.nonzero(lv)[0]:
                per[ty0[i]:ty1[i] + 1, tx0[i]:tx1[i] + 1] += 1
            binj = jax.jit(lambda *r: _bin(*r, ntx, nty, -(-k // 8) * 8))
            from jsmoke._raster import rasterize
            rj = jax.jit(lambda t: rasterize(cam, t, 512, 512, max_per_tile=k, tile=tile).depth)
            rast[tile] = dict(k=k, mean_per_tile=float(per[:nty, :ntx].mean()),
                              p90=float(np.percentile(per[:nty, :ntx], 90)),
                              bin_ms=1e3 * median_seconds(lambda: binj(*rng), a.repeats),
                              gbuffer_ms=1e3 * median_seconds(lambda: rj(tris), a.repeats))
        out["raster"] = rast
        from dataclasses import replace

        out["bench_raster"] = [bench_raster(repeats=a.repeats,
                                            layout=replace(lay, raster_tile=t,
                                                           raster_pair_slots=pr))
                               for t in (8, 16) for pr in (False, True)]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
