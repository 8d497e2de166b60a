"""The whole frame: prepare once, render per parameter set; the default scene's shadow."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsmoke
from jsmoke._buckets import assign_buckets, bucket_sizes
from jsmoke._params import Params
from jsmoke._render import smoke_layer
from jsmoke._splat import splat_sum

SMALL = ["render.width=64", "render.height=48", "smoke.per_slot=16", "light.shadow_map_size=128",
         "render.warmup_steps=20", "render.splat_bound=32"]


@pytest.fixture(scope="module")
def prepared():
    scene = jsmoke.load_scene(None, SMALL)
    return scene, jsmoke.prepare(scene)


def test_buckets():
    assert bucket_sizes(96) == (96, 68, 48, 34, 24, 16, 12, 8)
    assert bucket_sizes(9) == (9,)
    fp = np.array([[1.0, 9.0, 10.0, 11.0, 30.0, 94.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    buckets, cls = assign_buckets(fp, 96)
    # a class of size B holds footprints up to B - 2 px: 1 -> 8, 9 and 10 -> 12, 11 -> 16,
    # 30 -> 34, 94 -> 96; classes nobody needs are not built
    assert buckets == ((96, 8), (34, 8), (16, 8), (12, 8), (8, 8))
    np.testing.assert_array_equal(cls[0], [4, 3, 3, 2, 1, 0])
    buckets, cls = assign_buckets(fp[1:], 96)
    assert buckets == ((8, 8),) and np.all(cls == 0)


def test_bucketed_splat_equals_one_class(prepared):
    scene, prep = prepared
    fr = prep.frame(0)
    sm, cfg = fr.smoke, prep.cfg
    assert len(cfg.buckets) >= 2
    real = np.asarray(sm.order) >= 0
    assert real.sum() == scene.smoke.count
    # every particle appears exactly once
    assert sorted(np.asarray(sm.order)[real].tolist()) == list(range(scene.smoke.count))
    pos, rad, fade = (jnp.asarray(np.asarray(a)[real]) for a in (sm.pos, sm.radius, sm.fade))
    one = splat_sum(fr.view, cfg.width, cfg.height, ((cfg.splat_bound, int(real.sum())),),
                    pos, rad, fade, fr.mesh.depth, cfg.soft_fade_distance)
    np.testing.assert_allclose(np.asarray(sm.coverage_sum), np.asarray(one), rtol=1e-5,
                               atol=1e-6)


@pytest.mark.parametrize("chunk", [1, 500, 4096])
def test_chunked_splat_equals_the_whole_class(prepared, chunk):
    """A class of more patch pixels than chunk_pixels is summed a chunk of particles at a
    time (lax.scan; the last chunk padded): the same sum, with a weight that reads the
    particles by the chunk's indices. chunk 1: one particle a chunk; 500: chunks that do not
    divide the classes; 4096: some classes whole, some chunked."""
    scene, prep = prepared
    fr, cfg = prep.frame(0), prep.cfg
    sm = fr.smoke
    # a weight that differs per particle and per fragment (and reads both by `sel`)
    weight = lambda pt, sel: (1.0 + sm.radius[sel])[:, None, None] * pt.world[..., 1]
    args = (fr.view, cfg.width, cfg.height, cfg.buckets, sm.pos, sm.radius, sm.fade,
            fr.mesh.depth, cfg.soft_fade_distance)
    whole = splat_sum(*args, weight=weight)
    assert any(b * b * cap > chunk for b, cap in cfg.buckets)
    assert any(cap % max(1, chunk // (b * b)) for b, cap in cfg.buckets) or chunk == 1
    got = jax.jit(lambda: splat_sum(*args, weight=weight, chunk_pixels=chunk))()
    np.testing.assert_allclose(np.asarray(got), np.asarray(whole), rtol=2e-6, atol=1e-6)
    assert float(jnp.abs(whole).max()) > 1.0
    # the coverage alone too (no weight)
    np.testing.assert_allclose(np.asarray(splat_sum(*args, chunk_pixels=chunk)),
                               np.asarray(sm.coverage_sum), rtol=2e-6, atol=1e-6)
    # values of two channels, a function of the coverage, the fragment and the particle
    # (as wboit's direct sums: a padding slot would count its particle twice in each)
    values = lambda cov, pt, sel: jnp.stack([cov * cov, cov * weight(pt, sel)], -1)
    whole = splat_sum(*args, values=values)
    got = jax.jit(lambda: splat_sum(*args, chunk_pixels=chunk, values=values))()
    assert whole.shape == (cfg.height, cfg.width, 2)
    np.testing.assert_allclose(np.asarray(got), np.asarray(whole), rtol=2e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(whole[..., 1]), np.asarray(
        splat_sum(*args, weight=weight)), rtol=2e-6, atol=1e-6)
    # a tuple of values: each summed by its own scatter (the frame loop's coverage and lit
    # sum in one pass), the stacked channels' sums, whole and chunked
    pair = lambda cov, pt, sel: (cov * cov, cov * weight(pt, sel))
    for got in (splat_sum(*args, values=pair),
                jax.jit(lambda: splat_sum(*args, chunk_pixels=chunk, values=pair))()):
        assert isinstance(got, tuple) and len(got) == 2
        for k in range(2):
            np.testing.assert_allclose(np.asarray(got[k]), np.asarray(whole[..., k]),
                                       rtol=2e-6, atol=1e-6)
    # no classes: the sums of no particles, zero images of the sums' shapes
    none = splat_sum(*args[:3], (), *args[4:], values=pair)
    assert [a.shape for a in none] == [(cfg.height, cfg.width)] * 2
    assert not any(np.any(np.asarray(a)) for a in none)


def test_chunked_splat_takes_the_weights_dtype(prepared, x64):
    """A float64 weight over a float32 frame promotes the sum, chunked as whole, and a
    reverse-mode gradient through the chunks is the whole class's."""
    scene, prep = prepared
    fr, cfg = prep.frame(0), prep.cfg
    sm = fr.smoke
    args = (fr.view, cfg.width, cfg.height, cfg.buckets, sm.pos, sm.radius, sm.fade,
            fr.mesh.depth, cfg.soft_fade_distance)

    def total(g, chunk):
        weight = lambda pt, sel: jnp.exp(-g * pt.world[..., 1].astype(jnp.float64))
        return jnp.sum(splat_sum(*args, weight=weight, chunk_pixels=chunk))

    g = jnp.float64(0.7)
    whole, chunked = total(g, 1 << 22), total(g, 500)
    assert whole.dtype == chunked.dtype == jnp.float64
    np.testing.assert_allclose(float(chunked), float(whole), rtol=1e-6)
    dw, dc = jax.grad(total)(g, 1 << 22), jax.grad(total)(g, 500)
    assert abs(float(dw)) > 1e-3
    np.testing.assert_allclose(float(dc), float(dw), rtol=1e-6)


def test_layout_splat_chunks_give_the_same_frame():
    """The layout's splat chunk reaches prepare's coverage sums and the uncached lit sum:
    tiny chunks (every class summed a few particles at a time) give the same frame."""
    from dataclasses import replace

    from jsmoke._frame import resolve_layout
    from jsmoke._render import render_jit
    scene = jsmoke.load_scene(None, SMALL + ["render.fragment_cache_mb=0"])
    lay = resolve_layout()
    frames = {}
    for chunk in (lay.splat_chunk_pixels, 500):
        prep = jsmoke.prepare(scene, layout=replace(lay, splat_chunk_pixels=chunk))
        assert not prep.cfg.cached
        assert any(b * b * cap > 500 for b, cap in prep.cfg.buckets)
        frames[chunk] = np.asarray(render_jit(Params.from_scene(scene), prep.frame(0),
                                              prep.cfg))
    a, b = frames.values()
    np.testing.assert_allclose(b, a, rtol=2e-6, atol=2e-6)
    assert a.max() > 0.5


def test_figure_shadow_falls_through_smoke_and_on_wall(prepared):
    scene, prep = prepared
    fr, cfg = prep.frame(0), prep.cfg
    # a hard-ish shadow (the scene's own softness, 0.6, lets light into the shadow's core)
    p = Params.from_scene(scene)._replace(softness=jnp.float32(0.04))
    smoke = np.asarray(smoke_layer(p, fr, cfg))
    cov = np.asarray(fr.smoke.coverage_sum)
    # lit fraction of the smoke, per pixel: (smoke / (density rho_s) - A_s cov) / (I_L cov)
    rho = np.asarray(scene.smoke.albedo)
    lit = (smoke[..., 0] / (p.density * rho[0]) - p.smoke_ambient * cov) / \
        (scene.light.intensity[0] * np.maximum(cov, 1e-9))
    dense = cov > 0.01 * cov.max()
    assert lit[dense].min() < 0.2, "some smoke is in the figure's shadow"
    assert lit[dense].max() > 0.9, "some smoke is lit"
    # and the wall behind the smoke holds the figure's shadow (PCF factor 0 somewhere)
    sh = np.asarray(fr.mesh.shadow)
    assert (sh < 0.05).mean() > 0.02 and (sh > 0.95).mean() > 0.3


def test_new_params_do_not_recompile(prepared):
    scene, prep = prepared
    f = jax.jit(jsmoke.render, static_argnames=("cfg",))
    p = Params.from_scene(scene)
    img = f(p, prep.frame(0), prep.cfg)
    n = f._cache_size()
    img2 = f(p._replace(density=p.density * 2, softness=p.softness * 0.5), prep.frame(0),
             prep.cfg)
    assert f._cache_size() == n
    assert img.shape == (48, 64, 3) and np.all(np.isfinite(np.asarray(img2)))
    assert float(jnp.abs(img2 - img).max()) > 1e-3


def test_density_is_linear_in_smoke(prepared):
    scene, prep = prepared
    p = Params.from_scene(scene)
    a = np.asarray(smoke_layer(p, prep.frame(0), prep.cfg))
    b = np.asarray(smoke_layer(p._replace(density=p.density * 3), prep.frame(0), prep.cfg))
    np.testing.assert_allclose(b, 3 * a, rtol=1e-5, atol=1e-7)


def test_smoke_only_scene_builds_no_mesh_pass():
    scene = jsmoke.load_scene(None, SMALL)
    from dataclasses import replace
    scene = replace(scene, meshes=())
    prep = jsmoke.prepare(scene)
    assert not prep.cfg.has_mesh and not prep.cfg.has_shadow
    fr = prep.frame(0)
    assert fr.mesh is None and fr.shadow_map is None
    p = Params.from_scene(scene)
    img = np.asarray(jsmoke.render(p, fr, prep.cfg))
    assert np.all(img >= np.asarray(scene.render.background) - 1e-7)
    # nothing casts a shadow: every fragment is lit, smoke = density rho_s (A_s + I_L) cov
    # over the background (a dropped smoke layer or a stray shadow term fails it)
    cov = np.asarray(fr.smoke.coverage_sum)
    want = p.density * scene.smoke.albedo[0] * (p.smoke_ambient + scene.light.intensity[0]) * cov
    assert want.max() > 1e-2
    np.testing.assert_allclose(img[..., 0] - scene.render.background[0], want, rtol=1e-4,
                               atol=1e-6)


def test_params_validation():
    for bad, needle in [(dict(density=float("nan")), "finite"), (dict(softness=0.0), "> 0"),
                        (dict(scao_gain=-1.0), ">= 0")]:
        vals = dict(density=0.1, softness=0.1, smoke_ambient=0.1, scao_ambient=0.1,
                    scao_gain=1.0, scao_ridge=1.0)
        vals.update(bad)
        with pytest.raises(ValueError, match=needle):
            Params.make(**vals)
    with pytest.raises(ValueError, match="unknown parameter"):
        Params.make(density=1, softness=1, smoke_ambient=1, scao_ambient=1, scao_gain=1,
                    scao_ridge=1, colour=1)


@pytest.mark.parametrize("mode", ["pixel", "center"])
def test_fragment_cache_equals_direct_path(mode):
    over = SMALL + [f"render.shadow_mode={mode}"]
    cached = jsmoke.load_scene(None, over)
    direct = jsmoke.load_scene(None, over + ["render.fragment_cache_mb=0"])
    pc, pd = jsmoke.prepare(cached), jsmoke.prepare(direct)
    assert pc.cfg.cached and not pd.cfg.cached
    p = Params.from_scene(cached)
    for soft in (p.softness, p.softness * 0.1):
        q = p._replace(softness=soft)
        a = np.asarray(smoke_layer(q, pc.frame(0), pc.cfg))
        b = np.asarray(smoke_layer(q, pd.frame(0), pd.cfg))
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    # and their gradients with respect to softness agree
    g = lambda prep: jax.grad(lambda s: jnp.sum(smoke_layer(p._replace(softness=s), prep.frame(0),
                                                            prep.cfg)))(p.softness)
    np.testing.assert_allclose(float(g(pc)), float(g(pd)), rtol=1e-3)


def test_run_sums_equal_plain_scatter():
    # the GPU's pre-summed scatter (jsmoke._fragcache.run_sums), checked here on the CPU
    from jsmoke import _fragcache as FC
    rng = np.random.default_rng(1)
    hw = 50
    index = np.sort(rng.integers(0, hw + 1, 4 * FC.CHUNK)).astype(np.int32)  # hw: padding
    val = rng.uniform(0, 1, index.shape).astype(np.float32)
    runs, idx = FC.run_sums(jnp.asarray(val), jnp.asarray(index), hw)
    a = jnp.zeros(hw).at[idx].add(runs, mode="drop")
    b = np.zeros(hw + 1)
    np.add.at(b, index, val)
    np.testing.assert_allclose(np.asarray(a), b[:hw], rtol=1e-5)
    assert int(jnp.sum(idx < hw)) <= len(np.unique(index[index < hw])) + 4


def test_gpu_lit_sum_kernel_matches_the_scatter(prepared):
    # The Pallas kernel that a GPU runs for the cached lit sum (jsmoke._litsum_gpu), here in
    # Pallas's interpreter: value and d/d softness against the XLA path, on the SMALL
    # scene's real cache and on fragments built to have runs across block boundaries,
    # one-fragment runs and a whole block of one pixel.
    from jsmoke import _fragcache as FC
    from jsmoke import _litsum_gpu as K
    from jsmoke._fragcache import fragment_args
    scene, prep = prepared
    fr, cfg = prep.frame(0), prep.cfg
    assert cfg.cached and fr.smoke.cache.taps is None
    hw = cfg.width * cfg.height
    # the flat layout a GPU keeps (the CPU's cache is in slabs)
    args = fragment_args(fr, cfg)
    live = int(FC.count_jit(*args).sum())
    c, _ = FC.build_jit(*args, capacity=-(-live // K.BLOCK) * K.BLOCK)
    assert c.weight.ndim == 2 and c.index.shape[0] % K.BLOCK == 0
    rng = np.random.default_rng(2)
    n = 3 * K.BLOCK
    idx = np.sort(np.concatenate([np.full(K.BLOCK + 7, 3), rng.integers(0, hw, n - K.BLOCK - 107),
                                  np.full(100, hw)])).astype(np.int32)
    synth = FC.FragmentCache(jnp.asarray(idx),
                             jnp.asarray(rng.uniform(0, 1, (n, 4)) * (idx < hw)[:, None],
                                         jnp.float32),
                             jnp.asarray(rng.normal(0, 1, (n, 4)), jnp.float32))
    for cache in (c, synth):
        for soft in (0.6, 0.05):
            s = jnp.float32(soft)
            out, dout = K.lit_sums(s, FC.SOFTNESS_FLOOR, cache.weight, cache.margin, cache.index,
                                   hw, deriv=True, interpret=True)
            val, dval = FC._fragment_values(cache, s)
            want = jnp.zeros(hw).at[cache.index].add(val, mode="drop")
            dwant = jnp.zeros(hw).at[cache.index].add(dval, mode="drop")
            scale = float(jnp.max(jnp.abs(want)))
            assert scale > 0
            np.testing.assert_allclose(np.asarray(out), np.asarray(want), atol=2e-6 * scale)
            np.testing.assert_allclose(np.asarray(dout), np.asarray(dwant),
                                       atol=2e-6 * float(jnp.max(jnp.abs(dwant))))


def test_fragment_count_in_chunks_is_the_whole_count(prepared):
    """The live-fragment count (what decides whether a cache fits) taken a chunk of
    particles at a time, as a large frame is, equals the count of every fragment, which
    equals the live fragments a built cache holds."""
    from jsmoke import _fragcache as FC
    from jsmoke._fragcache import fragment_args
    scene, prep = prepared
    fr, cfg = prep.frame(0), prep.cfg
    args = fragment_args(fr, cfg)
    whole = np.asarray(FC.count_jit(*args))
    # chunks of 3 particles of the largest class (and a few of every other)
    small = 3 * max(b for b, _ in cfg.buckets) ** 2
    chunked = np.asarray(FC.count_jit(*args, chunk_pixels=small))
    assert whole.dtype == chunked.dtype == np.int32
    np.testing.assert_array_equal(chunked, whole)
    idx, cov, *_ = FC._fragments(*fragment_args(fr, cfg, "center"))
    assert int(whole.sum()) == int(jnp.sum(cov > 0)) > 1000


def test_slab_layout_equals_the_flat_cache(prepared):
    # the CPU's slab layout (jsmoke._fragcache._to_slabs) against the flat sorted cache:
    # the same lit sum and d/d softness, every live fragment kept
    from jsmoke import _fragcache as FC
    from jsmoke._fragcache import fragment_args
    scene, prep = prepared
    fr, cfg = prep.frame(0), prep.cfg
    args = fragment_args(fr, cfg)
    per_pixel = np.asarray(FC.count_jit(*args))
    capacity = -(-int(per_pixel.sum()) // 1024) * 1024
    flat, lo = FC.build_jit(*args, capacity=capacity)
    for size in (1, 4, 32):
        slabs = int(np.sum(-(-per_pixel // size)))
        slab, lo2 = FC.build_jit(*args, capacity=capacity, slab=(size, slabs))
        assert slab.weight.shape == (slabs, size, 4) and slab.index.shape == (slabs,)
        assert np.array_equal(np.asarray(lo), np.asarray(lo2))
        np.testing.assert_allclose(float(jnp.sum(slab.weight)), float(jnp.sum(flat.weight)),
                                   rtol=1e-5)
        for soft in (0.6, 0.05):
            s = jnp.float32(soft)
            a = [np.asarray(FC._scatter(v, flat.index, cfg.width, cfg.height, cfg.layout))
                 for v in FC._fragment_values(flat, s)]
            b = [np.asarray(FC._scatter(v, slab.index, cfg.width, cfg.height, cfg.layout))
                 for v in FC._fragment_values(slab, s)]
            for x, y in zip(a, b):
                np.testing.assert_allclose(y, x, rtol=1e-5, atol=1e-6 * np.abs(x).max())


def test_slab_size_minimises_slots_and_scatters():
    from jsmoke import _fragcache as FC
    dense = [np.full(10, 640)]        # 640 a pixel: long slabs pay
    assert FC.slab_size(dense) == (64, 100)
    sparse = [np.array([1, 1, 2, 0, 3])]  # a few a pixel: short slabs, little padding
    assert FC.slab_size(sparse) == (4, 4)
    # several items: the capacity holds the worst of them
    assert FC.slab_size([np.array([64, 0]), np.array([0, 128])])[1] == 2


def test_auto_splat_bound_holds_the_largest_footprint():
    # splat_bound = "auto" resolves to the smallest multiple of 8 that holds every
    # particle's footprint over the prepared frames; the same bound set explicitly renders
    # the same image, and a bound below the footprint is refused with the bound to use
    from jsmoke._prepare import measured_bound, prepare
    from jsmoke._render import render
    from jsmoke._scene import load_scene
    from jsmoke._splat import FootprintError, footprint_px, required_bound
    path = "tests/scenes/fit_smoke_only.toml"
    auto = load_scene(path, ["render.splat_bound=auto"])
    prep = prepare(auto)
    bound = prep.cfg.splat_bound
    sm = prep.frame(0).smoke
    worst = float(jnp.max(footprint_px(prep.frame(0).view, auto.render.height, sm.pos,
                                       sm.radius)))
    assert bound % 8 == 0 and required_bound(worst) <= bound < required_bound(worst) + 8
    assert measured_bound(auto) == bound
    fixed = load_scene(path, [f"render.splat_bound={bound}"])
    p = Params.from_scene(auto)
    a = np.asarray(render(p, prep.frame(0), prep.cfg))
    pf = prepare(fixed)
    # equal on a CPU; a GPU's atomic sums may differ in the last bits
    np.testing.assert_allclose(a, np.asarray(render(p, pf.frame(0), pf.cfg)), rtol=1e-6,
                               atol=1e-7)
    with pytest.raises(FootprintError, match=f"at least {required_bound(worst)}"):
        prepare(load_scene(path, [f"render.splat_bound={required_bound(worst) - 1}"]))


def test_a_still_lights_map_and_the_cameras_are_one_raster(monkeypatch):
    """Where stage outputs are kept, `prepare` draws a still light's shadow map and every
    camera's G-buffer by one program (`rasterize_many`: one compile of the rasteriser on a
    first run, not one per image size); its maps and mesh depths are those of the stages
    drawn one at a time (no outputs kept), the map to the rounding of its compile level."""
    from jsmoke import _prepare, _stored_jit
    scene = jsmoke.load_scene("tests/scenes/fit_two_views.toml")
    assert len(scene.cameras) == 2 and scene.light.orbit is None
    calls, many = [], _prepare.rasterize_many_once_jit
    monkeypatch.setattr(_prepare, "rasterize_many_once_jit",
                        lambda *a, **k: calls.append(k["targets"]) or many(*a, **k))
    assert _stored_jit.keeps_outputs()
    joint = jsmoke.prepare(scene)
    # the light's image and both cameras', one call
    assert [len(t) for t in calls] == [3]
    assert calls[0][0].bottom_up and not any(t.bottom_up for t in calls[0][1:])
    with _stored_jit.outputs_not_kept():
        apart = jsmoke.prepare(scene)
    assert len(calls) == 1
    jm, am = np.asarray(joint.frames.shadow_map), np.asarray(apart.frames.shadow_map)
    assert jm.shape == am.shape == (2, 64, 64) and (jm < scene.light.far).mean() > 0.1
    np.testing.assert_allclose(jm, am, rtol=1e-5, atol=0)
    np.testing.assert_array_equal(np.asarray(joint.frames.mesh.depth),
                                  np.asarray(apart.frames.mesh.depth))
    # where the host's estimate of the tile counts falls short, the program says so and
    # the images are drawn one at a time with counted budgets: the same frames
    monkeypatch.setattr(_prepare, "host_tile_counts",
                        lambda *a, **k: np.ones_like(_prepare.tile_counts(*a, **k)))
    again = jsmoke.prepare(scene)
    assert len(calls) == 2
    for a, b in zip(jax.tree.leaves(joint.frames), jax.tree.leaves(again.frames)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a moving light draws a map a frame, by the shadow map's own stage
    orbit = jsmoke.load_scene("tests/scenes/gl_orbit_torus.toml", ["render.frames=2"])
    assert orbit.light.orbit is not None
    moving = jsmoke.prepare(orbit)
    maps = np.asarray(moving.frames.shadow_map)
    first, second = moving.frame_index.index(0), moving.frame_index.index(1)
    assert len(calls) == 2 and not np.array_equal(maps[first], maps[second])


def test_a_prepare_drawn_once_has_coarser_classes_and_the_same_frame(monkeypatch):
    """`prepare(once=True)` of few items (`jsmoke render`) sorts the particles into
    footprint classes ONCE_CLASS_STEP apart, fewer than a fit's (less to compile for a
    frame drawn once), and its frame is the finer classes' frame to float rounding."""
    from jsmoke import _prepare
    from jsmoke._render import render_jit
    scene = jsmoke.load_scene(None, SMALL)
    coarse = jsmoke.prepare(scene, once=True)
    monkeypatch.setattr(_prepare, "ONCE_CLASS_STEP", float(np.sqrt(2.0)))
    fine = jsmoke.prepare(scene, once=True)
    big, small = ([b for b, _ in p.cfg.buckets] for p in (coarse, fine))
    assert coarse.cfg.splat_bound == fine.cfg.splat_bound == 32 and big != small
    assert set(big) <= set(bucket_sizes(32, step=2.0)) == {32, 16, 8}
    assert set(small) <= set(bucket_sizes(32))
    params = Params.from_scene(scene)
    a, b = (np.asarray(render_jit(params, p.frame(0), p.cfg)) for p in (coarse, fine))
    assert b.max() > 0.5
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * b.max())


@pytest.mark.parametrize("module, sets", [
    ("_fragcache", []),
    ("_over", ['smoke.blend="over"']),
    ("_opacity", ['smoke.blend="over"', 'smoke.shadows="opacity"']),
], ids=["additive", "over", "opacity"])
def test_kept_fragments_of_few_items_are_built_by_the_one_shot_program(monkeypatch, module,
                                                                        sets):
    """The fragment builds (the fit's cache, the over rung's, the opacity rung's) compile at
    level 0 (`build_once_jit`) only where the fragments are kept, so that a later run reads
    them back instead of paying the slower run, and for at most ONE_SHOT_BUILD_ITEMS items;
    the frames are the stored program's to rounding, and a second prepare reads the kept
    fragments back instead of building them."""
    import importlib

    from jsmoke import _fragcache, _stored_jit
    from jsmoke._render import render_jit
    mod = importlib.import_module(f"jsmoke.{module}")
    calls, reads = [], []

    def spy(stage, name):
        def call(*a, **k):
            calls.append(name)
            before = _stored_jit.result_stats["read"]
            out = stage(*a, **k)
            reads.append(_stored_jit.result_stats["read"] - before)   # kept outputs read
            return out
        return call

    for name in ("build_jit", "build_once_jit"):
        monkeypatch.setattr(mod, name, spy(getattr(mod, name), name))
    scene = jsmoke.load_scene(None, SMALL + sets)
    assert _stored_jit.keeps_outputs()
    # (as a process that has written no outputs yet: the suite's worker may have written
    # up to its share of the folder before this test)
    monkeypatch.setitem(_stored_jit._kept, "written_bytes", 0)
    kept = jsmoke.prepare(scene)
    # (the opacity rung's fragments are in place of a cache: cfg.cached tells of the others)
    built = lambda p: (p.cfg.cached if module != "_opacity" else
                       type(p.frame(0).smoke.opacity).__name__ == "OpacityFragments")
    assert built(kept) and calls == ["build_once_jit"]
    again = jsmoke.prepare(scene)
    # (the first may have read what an earlier test of this run kept; the second must read)
    assert calls == ["build_once_jit"] * 2 and reads[1] == 1
    with _stored_jit.outputs_not_kept():
        apart = jsmoke.prepare(scene)
    assert built(apart) and calls[2:] == ["build_jit"]
    params = Params.from_scene(scene)
    a, b, c = (np.asarray(render_jit(params, p.frame(0), p.cfg)) for p in (kept, apart, again))
    assert b.max() > 0.5
    # (the suite compiles every program at level 0, tests/conftest.py: JSMOKE_TEST_XLA_OPT=
    # default compares the twin with the users' level)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * b.max())
    np.testing.assert_array_equal(a, c)
    # fragments too large to keep, a process that may write no more, or more items than
    # that: the stored program
    monkeypatch.setattr(_stored_jit, "CALL_MAX_BYTES", 0)
    jsmoke.prepare(scene)
    assert calls[3:] == ["build_jit"]
    monkeypatch.undo()
    calls.clear()
    for name in ("build_jit", "build_once_jit"):
        monkeypatch.setattr(mod, name, spy(getattr(mod, name), name))
    monkeypatch.setitem(_stored_jit._kept, "written_bytes", _stored_jit.FOLDER_MAX_BYTES // 2)
    jsmoke.prepare(scene)
    assert calls == ["build_jit"]
    calls.clear()
    monkeypatch.setitem(_stored_jit._kept, "written_bytes", 0)
    frames = _fragcache.ONE_SHOT_BUILD_ITEMS + 1
    many = jsmoke.prepare(jsmoke.load_scene(None, SMALL + sets + [f"render.frames={frames}"]))
    assert many.count == frames and calls == ["build_jit"] * frames


def test_the_opacity_rungs_fragment_bytes_are_its_outputs_bytes():
    """The estimate that the budget and the one-shot rule (`_fragcache.build_once`) weigh is
    what the build returns, the light's factor F included (falloff on, a shadow caster)."""
    from jsmoke import _opacity
    scene = jsmoke.load_scene(None, SMALL + ['smoke.blend="over"', 'smoke.shadows="opacity"',
                                             'light.falloff="inverse_square"'])
    p = jsmoke.prepare(scene)
    frags = p.frame(0).smoke.opacity
    assert frags.falloff is not None
    got = sum(x.nbytes for x in jax.tree.leaves(frags))
    assert got == p.cfg.opacity_capacity * _opacity.bytes_per_fragment(p.cfg.blend, True, True)
