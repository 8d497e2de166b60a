"""The smoke's sums by screen tiles (`_tile_splat`) against the patch splat (`_splat.splat_sum`)
they replace on a GPU: the same coverage and lit sums in every shadow mode, with falloff, on
a frame whose sides are not whole tiles, with particles over its edges; the same gradient;
and a budget measured from the frame holds all of its pairs."""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsmoke import _tile_splat as TS
from jsmoke._falloff import DIST2_FLOOR, lit_and_falloff, target_of
from jsmoke._params import Params
from jsmoke._prepare import prepare
from jsmoke._raster import sorted_box_pairs
from jsmoke._scene import load_scene
from jsmoke._shadow import splat_weight
from jsmoke._splat import splat_sum

ROOT = Path(__file__).resolve().parent.parent
# 60 x 44: neither side a whole number of 8-pixel tiles; the camera moved into the smoke,
# so that it runs over the frame's top, bottom and right edges
BASE = ["render.width=60", "render.height=44", "smoke.per_slot=24",
        "render.fragment_cache_mb=0", "camera.eye=[-0.2, 1.0, 1.2]"]

CASES = {
    "pixel": [],
    "center": ['render.shadow_mode="center"'],
    "blend, one-sided": ['render.shadow_mode="blend"', "render.shadow_blend=0.4",
                         'render.soft_weight="one_sided"'],
    "pixel, falloff": ['light.falloff="inverse_square"'],
}


@functools.cache
def _frame(sets: tuple):
    scene = load_scene(ROOT / "data/scenes/default.toml", BASE + list(sets))
    prep = prepare(scene, frames=1)
    return prep.frame(0), prep.cfg, Params.from_scene(scene)


def _sums(fr, cfg, softness, budget=None):
    """(cov, lit) by patches, or by tiles with `budget`."""
    lit_at = lit_and_falloff(fr.light_view, fr.shadow_map, cfg.bias, softness,
                             cfg.soft_weight == "one_sided", target_of(cfg))
    sm = fr.smoke
    if budget is None:
        weight = splat_weight(lit_at, sm.pos, cfg.shadow_mode, cfg.shadow_blend)
        return splat_sum(fr.view, cfg.width, cfg.height, cfg.buckets, sm.pos, sm.radius,
                         sm.fade, fr.mesh.depth, cfg.soft_fade_distance,
                         values=lambda c, pt, sel: (c, c * weight(pt, sel)))
    return TS.tile_sums(fr.view, cfg.width, cfg.height, budget, sm.pos, sm.radius, sm.fade,
                        fr.mesh.depth, cfg.soft_fade_distance, at_points=lit_at,
                        mode=cfg.shadow_mode, beta=cfg.shadow_blend)


def _budget(fr, cfg, **kw):
    sm = fr.smoke
    return TS.measure([(fr.view, sm.pos, sm.radius, sm.fade)], cfg.width, cfg.height, **kw)


@pytest.mark.parametrize("case", sorted(CASES))
def test_tile_sums_are_the_patch_sums(case):
    fr, cfg, params = _frame(tuple(CASES[case]))
    # a small batch, so that the scan takes several steps
    budget = _budget(fr, cfg, batch=8)
    assert budget.items // budget.batch > 1
    run = jax.jit(lambda f, s, b=None: _sums(f, cfg, s, b), static_argnums=2)
    want = [np.asarray(a) for a in run(fr, params.softness)]
    got = [np.asarray(a) for a in run(fr, params.softness, budget)]
    for w, g in zip(want, got):
        assert w.shape == g.shape == (44, 60)
        assert w.max() > 1.0                     # smoke in the frame
        # and on the frame's edges: the last column and row (partial tiles), the first row
        assert w[:, -1].max() > 0 and w[-1, :].max() > 0 and w[0, :].max() > 0
        # the same fragments' values, added in another order
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-5 * w.max())
    # the lit sum is not the coverage (the shadow and the light's factor are in it)
    assert np.abs(want[1] - want[0]).max() > 1e-2 * want[0].max()


@pytest.mark.parametrize("with_lit", [True, False], ids=["both sums", "coverage alone"])
def test_one_scatter_is_two_scatters(with_lit):
    """The sums added into the tiles by one scatter of both (`Layout.tile_one_scatter`) are
    those of one scatter each, to float rounding, as the patches' are (XLA fuses and
    contracts the fragments' arithmetic differently once the two sums share a scatter)."""
    fr, cfg, params = _frame(('render.shadow_mode="blend"', "render.shadow_blend=0.4"))
    b = _budget(fr, cfg, batch=16)
    assert not b.one_scatter
    if with_lit:
        run = jax.jit(lambda f, s, b: _sums(f, cfg, s, b), static_argnums=2)
        two, one = (run(fr, params.softness, x) for x in (b, b._replace(one_scatter=True)))
    else:
        sm = fr.smoke
        run = jax.jit(lambda f, b: TS.tile_sums(f.view, cfg.width, cfg.height, b, sm.pos,
                                                sm.radius, sm.fade, f.mesh.depth,
                                                cfg.soft_fade_distance), static_argnums=1)
        two, one = ((run(fr, x),) for x in (b, b._replace(one_scatter=True)))
    for t, o in zip(two, one):
        assert float(t.max()) > 1.0
        np.testing.assert_allclose(np.asarray(o), np.asarray(t), rtol=1e-5,
                                   atol=1e-5 * float(t.max()))


def _kernel(fr, cfg, softness, budget, with_lit=True):
    """The tile sums by the GPU kernel (`_tile_splat_gpu`): compiled on a GPU, in Pallas's
    interpreter elsewhere."""
    from jsmoke import _tile_splat_gpu as K
    sm = fr.smoke
    return K.kernel_sums(fr.view, cfg.width, cfg.height, budget, sm.pos, sm.radius, sm.fade,
                         fr.mesh.depth, cfg.soft_fade_distance, light=fr.light_view,
                         shadow_map=fr.shadow_map, bias=cfg.bias, softness=softness,
                         one_sided=cfg.soft_weight == "one_sided", target=target_of(cfg),
                         mode=cfg.shadow_mode, beta=cfg.shadow_blend, with_lit=with_lit,
                         interpret=jax.default_backend() != "gpu")


#: the kernel's own cases beside CASES: its falloff's distance along the blended point's ray,
#: and a falloff with no shadow map (no shadow caster)
KERNEL_CASES = {"blend, falloff": ['render.shadow_mode="blend"', "render.shadow_blend=0.4",
                                   'light.falloff="inverse_square"'],
                "falloff, no shadow map": ['light.falloff="inverse_square"']}


@pytest.mark.parametrize("case", sorted(CASES) + sorted(KERNEL_CASES) + ["coverage alone"])
def test_kernel_sums_are_the_tile_sums(case):
    """The kernel writes out the lit side that `tile_sums` takes as a closure (the shadow
    map's 4 taps, the soft weight centred or one-sided, the blend point, the falloff): the
    same sums in every shadow mode; a tile of several work items gets each item's adds."""
    from jsmoke._frame import resolve_layout

    with_lit = case != "coverage alone"
    fr, cfg, params = _frame(tuple({**CASES, **KERNEL_CASES}.get(case, ())))
    if case == "falloff, no shadow map":
        fr = fr._replace(shadow_map=None)
    budget = _budget(fr, cfg, batch=64)
    # the kernel's items as a GPU's layout cuts them (64 particles; the scan's hold 32)
    chunk = resolve_layout("gpu").kernel_chunk
    assert chunk != budget.chunk
    kbudget = _budget(fr, cfg, chunk=chunk, batch=64)
    sm = fr.smoke
    kb = TS.binned(fr.view, cfg.width, cfg.height, kbudget, sm.pos, sm.radius, sm.fade)
    items, live = np.asarray(kb.item_tile), np.asarray(kb.cand) < sm.pos.shape[0]
    nt = (-(-cfg.width // 8)) * (-(-cfg.height // 8))
    # a tile of two items (whose adds meet), and items whose loop stops short of the chunk
    assert np.bincount(items[items < nt]).max() >= 2
    assert (live[items < nt].sum(axis=1) < chunk).any()
    want = jax.jit(lambda f, s: _sums(f, cfg, s, budget))(fr, params.softness)
    got = jax.jit(lambda f, s: _kernel(f, cfg, s, kbudget, with_lit))(fr, params.softness)
    want = want if with_lit else want[:1]
    got = got if with_lit else (got,)
    for w, g in zip(want, got):
        w, g = np.asarray(w), np.asarray(g)
        assert g.shape == (44, 60) and w.max() > 1.0
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-5 * w.max())


#: (shadow mode, one-sided, falloff, shadow map) for the kernel's synthetic scene below
EDGE_CASES = [("pixel", True, True, True), ("blend", False, True, True),
              ("pixel", True, False, True), ("blend", True, False, False),
              ("pixel", False, False, False)]


@pytest.mark.parametrize("mode, one_sided, falloff, with_map", EDGE_CASES,
                         ids=["-".join(map(str, c)) for c in EDGE_CASES])
def test_kernel_lit_side_at_the_lights_edges(mode, one_sided, falloff, with_map):
    """The kernel's lit side where the bundled scene's frames do not go: a light inside the
    smoke, with a narrow frustum that many fragments fall outside of (lit 1) and a small
    shadow map whose taps clamp at its edges, seen from a camera far away (the falloff's
    distance then small beside the eye's), the sums equal to `tile_sums`'."""
    from jsmoke import _tile_splat_gpu as K
    from jsmoke._camera import make_view
    from jsmoke._falloff import LightFactor
    from jsmoke._shadow import texel_coords
    rng = np.random.default_rng(3)
    w, h, n = 44, 36, 16
    view = make_view((0.0, 0.5, 20.0), (0.0, 0.3, 0.0), (0.0, 1.0, 0.0), 6.0, w / h, 0.1, 100.0)
    light = make_view((0.3, 0.9, 0.2), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 40.0, 1.0, 0.1, 1.6)
    m = 300
    pos = jnp.asarray(rng.normal(size=(m, 3)) * 0.6, jnp.float32)
    radius = jnp.asarray(rng.uniform(0.1, 0.4, size=m), jnp.float32)
    fade = jnp.asarray(rng.uniform(0.2, 1.0, size=m), jnp.float32)
    depth = jnp.full((h, w), 100.0, jnp.float32)
    smap = jnp.asarray(rng.uniform(0.2, 1.5, size=(n, n)), jnp.float32) if with_map else None
    target = LightFactor(jnp.zeros(3, jnp.float32)) if falloff else None
    # the particles reach both sides of the frustum's walls, its far plane and the map's
    # outer texels
    tc = texel_coords(light, n, pos)
    inside, i0, j0, z = (np.asarray(a) for a in (tc.inside, tc.i0, tc.j0, tc.z))
    assert 0.1 < inside.mean() < 0.9 and (z > 1.6).sum() >= 3
    assert (inside & ((i0 < 0) | (i0 >= n - 1) | (j0 < 0) | (j0 >= n - 1))).sum() >= 3
    lit_at = lit_and_falloff(light, smap, 0.02, 0.05, one_sided, target)
    args = (view, w, h)
    rest = (pos, radius, fade, depth, 0.3)
    want = TS.tile_sums(*args, TS.measure([(view, pos, radius, fade)], w, h, batch=64), *rest,
                        at_points=lit_at, mode=mode, beta=0.4)
    got = K.kernel_sums(*args, TS.measure([(view, pos, radius, fade)], w, h, chunk=64, batch=64),
                        *rest, light=light, shadow_map=smap, bias=0.02, softness=0.05,
                        one_sided=one_sided, target=target, mode=mode, beta=0.4, with_lit=True,
                        interpret=jax.default_backend() != "gpu")
    cov, lit = (np.asarray(a) for a in want)
    assert cov.max() > 1.0
    # a shadow or a falloff in the lit sum; neither: the lit side is 1 (the kernel's too)
    assert (np.abs(lit - cov).max() > 0.1 * cov.max()) == (with_map or falloff)
    # the fragment's offset from the light, d0 + z dirn, and with it the falloff's distance
    # and the light-space point, is a difference of terms ~20 long (the eye's distance) that
    # leaves ~0.5: float32 keeps it to ~40 ulps, and the two sides round it apart (a GPU
    # contracts other products into fused multiply-adds than a CPU does); the map's texels
    # are random depths 0.2-1.5 under softness 0.05, so a tap's weight changes by up to ~1 a
    # texel and a position's rounding shows whole. Against tile_sums in float64, on an H100
    # and an H200 alike the kernel's worst pixel is off by 1.3e-4 of its value (of a tenth
    # of the largest where less) with the map, XLA's float32 sums by 3.7e-5, and with the
    # falloff by 8e-5 and 5.7e-5, the kernel's reciprocals and floors exact or approximate
    # alike; on a CPU by 3.6e-5 and 6e-6 (XLA 1.8e-5 and 3e-5). This test's measure, the
    # kernel against tile_sums over every pixel, is 1.40 at rtol 1e-5 and 0.36 at 2e-4 on
    # an H200 with the map (benchmarks/kernel_precision.py; docs/bench/loop/
    # kernel_precision_*.log)
    rtol = 2e-4 if (falloff or with_map) and jax.default_backend() == "gpu" else 1e-5
    # the lit side jumps from the taps' blend to 1 at the light frustum's walls and planes,
    # where a fragment may round to either side: a pixel with such a fragment may differ by
    # that fragment's coverage times its falloff (a lit side lies in [0, 1]), the rest not
    walls, wall_cov = _on_the_lights_walls(view, light, w, h, pos, radius, fade, mode, 0.4,
                                           falloff) if with_map else \
        (np.zeros((h, w), bool), np.zeros((h, w)))
    assert walls.mean() < 0.02, walls.mean()
    g_cov, g_lit = (np.asarray(a) for a in got)
    np.testing.assert_allclose(g_cov, cov, rtol=1e-5, atol=1e-5 * cov.max())
    atol = 1e-5 * np.abs(lit).max()
    np.testing.assert_allclose(g_lit[~walls], lit[~walls], rtol=rtol, atol=atol)
    assert np.all(np.abs(g_lit - lit)[walls] <= wall_cov[walls] + atol)


def _slopes64(view, w: int, h: int):
    """The pixel centres' ray slopes in float64, written out here apart from the library's
    `_camera.pixel_slopes`: columns sx [W] and rows sy [H] (row 0 at the top)."""
    tx, ty = float(view.tan_half_fov) * float(view.aspect), float(view.tan_half_fov)
    return (((np.arange(w) + 0.5) / w * 2.0 - 1.0) * tx,
            (1.0 - (np.arange(h) + 0.5) / h * 2.0) * ty)


def _on_the_lights_walls(view, light, w, h, pos, radius, fade, mode, beta, falloff,
                         band=2e-4):
    """([H, W] bool, [H, W]): the pixels where some fragment (kernel > 0) looks its lit side
    up within `band` (relative) of the light frustum's surface (a side wall, the near or
    the far plane, where the lit side jumps from the taps to 1), and the sum of those
    fragments' coverage there (times the falloff with `falloff`), in float64: a fragment's
    world point is on its pixel's ray at its particle's view depth, moved toward the centre
    by beta in "blend" mode; the scene's depth is far behind the smoke (no soft fade)."""
    f64 = lambda a: np.asarray(a, np.float64)
    e, rt, up, fw = (f64(a) for a in (view.eye, view.right, view.up, view.forward))
    sx, sy = _slopes64(view, w, h)
    dirn = fw + sx[None, :, None] * rt + sy[:, None, None] * up        # [H, W, 3]
    p, r, fd = f64(pos), f64(radius), f64(fade)
    d = p - e
    x, y, z = d @ rt, d @ up, d @ fw
    le, lrt, lup, lfw = (f64(a) for a in (light.eye, light.right, light.up, light.forward))
    ltx, lty = float(light.tan_half_fov) * float(light.aspect), float(light.tan_half_fov)
    near, far = float(light.near), float(light.far)
    hit, wall_cov = np.zeros((h, w), bool), np.zeros((h, w))
    for i in np.flatnonzero((z > float(view.near)) & (z < float(view.far))):
        q2 = ((z[i] * sx[None, :] - x[i]) / r[i]) ** 2 + ((z[i] * sy[:, None] - y[i]) / r[i]) ** 2
        pt = e + z[i] * dirn
        if mode == "blend":
            pt = (1.0 - beta) * pt + beta * p[i]
        dl = pt - le
        lz = dl @ lfw
        lz_safe = np.where(np.abs(lz) > 1e-12, lz, 1e-12)
        ax = np.abs((dl @ lrt) / (lz_safe * ltx))
        ay = np.abs((dl @ lup) / (lz_safe * lty))
        # within the band of the frustum's surface: of a side wall between the planes, or
        # of a plane within the walls
        walls_in = (lz > near * (1 - band)) & (lz < far * (1 + band)) & \
            (ax < 1 + band) & (ay < 1 + band)
        on_side = walls_in & ((np.abs(ax - 1) < band) | (np.abs(ay - 1) < band))
        on_plane = walls_in & ((np.abs(lz - near) < band * near) | (np.abs(lz - far) < band * far))
        at = (q2 < 1.0) & (on_side | on_plane)
        c = np.maximum(1.0 - q2, 0.0) ** 2 * fd[i]
        if falloff:                           # the light's target at the origin
            c = c * float(le @ le) / np.maximum(np.sum(dl * dl, axis=-1), DIST2_FLOOR)
        hit |= at
        wall_cov += np.where(at, c, 0.0)
    return hit, wall_cov


def test_kernel_sums_the_last_tile_beside_unused_items():
    """Particles put on the frame's last tile (its bottom-right corner, a tile only partly
    on screen), in a budget with unused work items (whose programs return at once, the
    tile index past the last): the kernel's coverage there and everywhere is the scan's."""
    from jsmoke import _tile_splat_gpu as K
    fr, cfg, _ = _frame(())
    v, sm = fr.view, fr.smoke
    w, h = cfg.width, cfg.height
    # world points on the rays of pixels near the corner, 1 unit in front of the camera
    px = np.array([[w - 1.5, h - 1.5], [w - 4.5, h - 2.5], [w - 2.5, h - 5.5]])
    sx = (px[:, 0] / w * 2.0 - 1.0) * float(v.tan_half_fov * v.aspect)
    sy = (1.0 - px[:, 1] / h * 2.0) * float(v.tan_half_fov)
    e, r, u, f = (np.asarray(a, np.float32) for a in (v.eye, v.right, v.up, v.forward))
    extra = e + f + sx[:, None] * r + sy[:, None] * u
    pos = jnp.concatenate([sm.pos, jnp.asarray(extra, jnp.float32)])
    radius = jnp.concatenate([sm.radius, jnp.full((3,), 0.05, jnp.float32)])
    fade = jnp.concatenate([sm.fade, jnp.ones((3,), jnp.float32)])
    budget = TS.measure([(v, pos, radius, fade)], w, h, batch=64)
    t = budget.tile
    ntx, nty = -(-w // t), -(-h // t)
    nt = ntx * nty
    items = np.asarray(TS.binned(v, w, h, budget, pos, radius, fade).item_tile)
    assert (items == nt - 1).any() and (items == nt).sum() >= 1    # the last tile; unused
    args = (v, w, h, budget, pos, radius, fade, fr.mesh.depth, cfg.soft_fade_distance)
    want = np.asarray(jax.jit(lambda: TS.tile_sums(*args))())
    got = np.asarray(jax.jit(lambda: K.kernel_sums(
        *args, interpret=jax.default_backend() != "gpu"))())
    assert want[(nty - 1) * t:, (ntx - 1) * t:].max() > 0.1
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * want.max())


@pytest.mark.parametrize("mode", ["pixel", "blend", "center"])
def test_kernel_lit_side_is_one_without_a_light(mode):
    """With the lit sum asked for and no light view (nothing casts a shadow, no falloff),
    the kernel's lit side is 1: its lit sum is its coverage sum, bit for bit, and that the
    coverage alone."""
    from jsmoke import _tile_splat_gpu as K
    fr, cfg, _ = _frame(())
    sm = fr.smoke
    call = lambda **kw: K.kernel_sums(
        fr.view, cfg.width, cfg.height, _budget(fr, cfg, chunk=64), sm.pos, sm.radius,
        sm.fade, fr.mesh.depth, cfg.soft_fade_distance, mode=mode, beta=0.4,
        interpret=jax.default_backend() != "gpu", **kw)
    cov, lit = (np.asarray(a) for a in call(with_lit=True))
    assert cov.max() > 1.0
    np.testing.assert_array_equal(lit, cov)
    np.testing.assert_array_equal(np.asarray(call(with_lit=False)), cov)


def test_kernel_refuses_what_it_does_not_compute():
    from jsmoke import _tile_splat_gpu as K
    from jsmoke._falloff import Cone, LightFactor
    fr, cfg, params = _frame(())
    spot = LightFactor(jnp.zeros(3), cone=Cone.of(30.0, 20.0))
    assert K.supports(None, jnp.float32) and K.supports(LightFactor(jnp.zeros(3)), jnp.float32)
    assert not K.supports(spot, jnp.float32) and not K.supports(None, jnp.float64)
    sm = fr.smoke
    call = lambda budget, **kw: K.kernel_sums(
        fr.view, cfg.width, cfg.height, budget, sm.pos, sm.radius, sm.fade, fr.mesh.depth,
        cfg.soft_fade_distance, with_lit=True, interpret=True, **kw)
    with pytest.raises(ValueError, match="no spot cone"):
        call(_budget(fr, cfg), target=spot)
    with pytest.raises(ValueError, match="powers of two"):
        call(_budget(fr, cfg, chunk=24))
    with pytest.raises(ValueError, match="needs the light's view"):
        call(_budget(fr, cfg), shadow_map=fr.shadow_map)


def test_tile_coverage_alone_is_the_patch_coverage():
    fr, cfg, _ = _frame(())
    budget = _budget(fr, cfg)

    @jax.jit
    def both(fr):
        sm = fr.smoke
        return (splat_sum(fr.view, cfg.width, cfg.height, cfg.buckets, sm.pos, sm.radius,
                          sm.fade, fr.mesh.depth, cfg.soft_fade_distance),
                TS.tile_sums(fr.view, cfg.width, cfg.height, budget, sm.pos, sm.radius,
                             sm.fade, fr.mesh.depth, cfg.soft_fade_distance))
    want, got = both(fr)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5,
                               atol=1e-5 * float(want.max()))


def test_a_measured_budget_holds_every_pair():
    """Slots beyond the measured ones change nothing, bit for bit (they are padding at the
    end of the sorted pairs and of the work items): the measured budget dropped no pair."""
    fr, cfg, params = _frame(())
    b = _budget(fr, cfg, batch=16)
    roomy = b._replace(pairs=2 * b.pairs, items=2 * b.items)
    run = jax.jit(lambda f, s, b: _sums(f, cfg, s, b), static_argnums=2)
    small = [np.asarray(a) for a in run(fr, params.softness, b)]
    big = [np.asarray(a) for a in run(fr, params.softness, roomy)]
    for s, g in zip(small, big):
        np.testing.assert_array_equal(s, g)
    # and a budget of half the pairs loses smoke (what a too small budget does)
    short = b._replace(pairs=b.pairs // 2)
    lost = np.asarray(run(fr, params.softness, short)[0])
    assert lost.sum() < 0.9 * small[0].sum()


def test_tile_gradient_is_the_patch_gradient(x64):
    """d/d softness of a weighted lit sum, tiles against patches (float64), and against
    central differences."""
    fr, cfg, params = _frame(('render.shadow_mode="blend"', "render.shadow_blend=0.5"))
    fr = jax.tree.map(lambda a: a.astype(jnp.float64)
                      if jnp.issubdtype(a.dtype, jnp.floating) else a, fr)
    budget = _budget(fr, cfg, batch=16)
    w = jnp.asarray(np.random.default_rng(0).uniform(size=(44, 60)))
    loss = lambda s, b=None: jnp.sum(w * _sums(fr, cfg, s, b)[1])
    s0 = jnp.asarray(float(params.softness), jnp.float64)
    g_patch = jax.jit(jax.grad(loss))(s0)
    tiled = jax.jit(lambda s: loss(s, budget))
    g_tile = jax.jit(jax.grad(lambda s: loss(s, budget)))(s0)
    h = 1e-5 * float(s0)
    fd = (tiled(s0 + h) - tiled(s0 - h)) / (2 * h)
    assert abs(float(g_patch)) > 1e-3
    np.testing.assert_allclose(float(g_tile), float(g_patch), rtol=1e-9)
    np.testing.assert_allclose(float(g_tile), float(fd), rtol=1e-6)


def test_layout_names_the_loop_splat():
    from jsmoke._frame import Layout, resolve_layout

    # measured faster on a CPU too (HISTORY.md); a GPU's atomics are what it avoids, and
    # there one kernel sums the tiles
    assert resolve_layout("cpu").uncached_splat == "tiles"
    assert resolve_layout("gpu").uncached_splat == "kernel"
    with pytest.raises(ValueError, match="uncached_splat must be one of patches, tiles, "
                                         "kernel"):
        Layout("cpu", 16, 4, True, 16, "slabs", False, uncached_splat="dots")
    with pytest.raises(ValueError, match="tile_batch must be >= 1"):
        Layout("cpu", 16, 4, True, 16, "slabs", False, tile_batch=0)
    with pytest.raises(ValueError, match="kernel_chunk must be a power of two"):
        Layout("cpu", 16, 4, True, 16, "slabs", False, kernel_chunk=24)


def test_binned_pairs_are_the_tiles_the_discs_reach():
    """The binning keeps every (tile, particle) pair where the particle's kernel is > 0 at
    one of the tile's pixel centres (q = (z s - (x, y)) / r of `_splat`, in float64 here),
    and leaves out a box's tiles that its disc misses: fewer pairs than the boxes hold, and
    none whose disc misses the rectangle of the tile's pixel centres (the test's grain,
    which holds the pixel centres on its edges and the segments between them) by more than
    1/500 of its radius."""
    fr, cfg, _ = _frame(())
    sm, view, w, h = fr.smoke, fr.view, cfg.width, cfg.height
    budget = _budget(fr, cfg)
    (xv, yv, zs, _), boxes = TS._boxes(view, w, h, sm.pos, sm.radius, sm.fade, 8)
    ntx, nty = TS.tile_grid(w, h, 8)
    b = TS.binned(view, w, h, budget, sm.pos, sm.radius, sm.fade)
    it, cand = np.asarray(b.item_tile), np.asarray(b.cand)
    m = sm.pos.shape[0]
    kept = {(int(t), int(c)) for t, row in zip(it, cand) if t < ntx * nty
            for c in row if c < m}
    tx0, tx1, ty0, ty1, live = (np.asarray(a) for a in boxes)
    x, y, z = (np.asarray(a, np.float64) for a in (xv, yv, zs))
    r = np.asarray(sm.radius, np.float64)
    sx, sy = _slopes64(view, w, h)
    boxed, reached, near = set(), set(), set()
    for i in np.flatnonzero(live):
        qx = (z[i] * sx - x[i]) / r[i]
        qy = (z[i] * sy - y[i]) / r[i]
        q2 = qx[None, :] ** 2 + qy[:, None] ** 2              # [H, W]
        for jy in range(ty0[i], ty1[i] + 1):
            for jx in range(tx0[i], tx1[i] + 1):
                t = (jy * ntx + jx, int(i))
                boxed.add(t)
                if q2[jy * 8:(jy + 1) * 8, jx * 8:(jx + 1) * 8].min() < 1.0:
                    reached.add(t)
                # q at the nearest point of the rectangle of the tile's pixel centres
                cx, cy = sx[jx * 8:(jx + 1) * 8], sy[jy * 8:(jy + 1) * 8]
                dx = np.clip(x[i], z[i] * cx.min(), z[i] * cx.max()) - x[i]
                dy = np.clip(y[i], z[i] * cy.min(), z[i] * cy.max()) - y[i]
                if dx * dx + dy * dy < (1.002 * r[i]) ** 2:
                    near.add(t)
    assert reached <= kept <= boxed
    assert kept <= near
    assert len(kept) < 0.95 * len(boxed), (len(kept), len(boxed))


def test_pairs_sorted_by_one_key_or_by_tile_alike():
    """The binning's two sorts (one uint32 key where tile x particle fits it, a stable
    sort by tile carrying the particle where it does not) give the same pairs, every
    particle's tiles in particle order within a tile."""
    fr, cfg, _ = _frame(())
    sm = fr.smoke
    (xv, yv, zs, _), boxes = TS._boxes(fr.view, cfg.width, cfg.height, sm.pos, sm.radius,
                                       sm.fade, 8)
    ntx, nty = TS.tile_grid(cfg.width, cfg.height, 8)
    slots = _budget(fr, cfg).pairs
    # with the binning's corner-tile cut, whose dropped pairs sort with the unused slots
    keep = TS._disc_meets_tile(fr.view, cfg.width, cfg.height, 8, xv, yv, zs, sm.radius)
    one, two = ([np.asarray(a) for a in sorted_box_pairs(*boxes, ntx, nty, slots, one_key=k,
                                                         keep=keep)] for k in (True, False))
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)
    key, part = one
    used = key < ntx * nty
    assert 100 < used.sum() < slots and not used[used.sum():].any()
    # sorted by (tile, particle), each pair once
    order = key[used].astype(np.int64) * (part.max() + 1) + part[used]
    assert np.all(np.diff(order) > 0)
