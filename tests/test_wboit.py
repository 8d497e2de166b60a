"""`[smoke] blend = "wboit"` (MODEL.md 8.6): weighted blended order-independent transparency
(McGuire & Bavoil 2013), both back ends.

- the weight function and three fragments of one pixel worked out by hand, and whole frames
  from an independent float64 reference (`reference_formulas.composite_wboit`, a loop over
  each pixel's fragments), both back ends;
- the revealage is the over rung's transmittance, and a pixel of one fragment is the over
  rung's pixel; pixels of several fragments are not (the order is approximated);
- JAX-GL parity buffer by buffer (accumulation, revealage, smoke layer, frame) at the over
  rung's bars, pixel and centre modes, an orbiting light with two cameras, falloff with the
  one-sided weight and opacity shadow maps;
- float64 central differences vs jax.jacfwd vs jax.grad; fits from GL targets; the
  `compare` command; the execution layouts.

GL tests skip with the reason when no OpenGL context can be made, except under CI=true.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_formulas as ref
from test_gradients import as_float64, check_frame_gradient, prepare_float32
from test_over import (
    COVERED,
    check_image,
    check_recovered_from_gl,
    check_recovered_from_jax,
    composite_over,
    smoke_problems,
    still_particles,
)

import jsmoke
from jsmoke import _over, _wboit
from jsmoke._compare import (
    ACCUMULATION,
    FINAL_FRAME,
    REVEALAGE,
    SMOKE_LAYER,
    jax_buffers,
)
from jsmoke._frame import SmokeFrame, resolve_layout
from jsmoke._params import PARAM_NAMES, Params
from jsmoke._render import render, render_jit, smoke_layer_jit
from jsmoke._scene import SceneError

SCENES = Path(__file__).resolve().parent / "scenes"
WBOIT = ['smoke.blend="wboit"']


def live_per_pixel(cache, hw):
    """Live fragments at each pixel [H*W] of a flat or slab-layout cache."""
    index, live = np.asarray(cache.index), np.asarray(cache.cov) > 0
    if live.ndim == 2:            # slabs: index [S], cov [S, L]
        live = live.sum(1)
    out = np.zeros(hw + 1, np.int64)
    np.add.at(out, np.minimum(index, hw), live)
    return out[:hw]


# --- the scene key ------------------------------------------------------------------------------

def test_blend_key_builds_a_cache_grouped_by_pixel():
    scene = jsmoke.load_scene(SCENES / "over_box_sphere.toml", WBOIT)
    assert scene.smoke.blend == "wboit"
    prep = jsmoke.prepare(scene)
    assert prep.cfg.blend == "wboit" and prep.cfg.cached and prep.cfg.over_capacity > 0
    c = prep.frames.smoke.over
    assert c.front is None and c.depth_weight is not None
    assert prep.frames.smoke.cache is None
    # without a shadow caster or falloff the weight sum still needs the fragments
    bare = jsmoke.prepare(jsmoke.load_scene(SCENES / "formulas_composite.toml", WBOIT))
    assert not bare.cfg.has_shadow and bare.cfg.cached
    assert bare.frames.smoke.over.depth_weight is not None
    with pytest.raises(SceneError) as e:
        jsmoke.load_scene(None, ['smoke.blend="oit"'])
    msg = str(e.value)
    assert "\n" not in msg and "smoke.blend" in msg and "additive, over, wboit" in msg


# --- by hand ------------------------------------------------------------------------------------

def test_depth_weight_is_eq_8():
    # both clamps (z = 0.5: 3e3; z = 150: 1e-2) and the range between
    z = np.array([0.5, 1.7, 2.3, 4.1, 30.0, 150.0], np.float32)
    got = np.asarray(_wboit.depth_weight(jnp.asarray(z)))
    want = [ref.wboit_depth_weight(float(x)) for x in z]
    assert want[0] == 3e3 and want[-1] == 1e-2
    np.testing.assert_allclose(got, want, rtol=1e-6)


def _one_pixel_cache(cov, z, margin, pixel):
    """A flat pixel-mode cache of fragments with coverage cov, particle view depth z,
    one shadow tap (weight 1, margin m) each, at pixel indices `pixel` (sorted)."""
    n = len(cov)
    taps = np.zeros((n, 4), np.float32)
    taps[:, 0] = 1.0
    marg = np.zeros((n, 4), np.float32)
    marg[:, 0] = margin
    f32 = lambda a: jnp.asarray(np.asarray(a, np.float32))
    return _over.OverCache(jnp.asarray(pixel, jnp.int32), f32(cov), None, f32(taps),
                           f32(marg), jnp.ones(n, bool),
                           depth_weight=_wboit.depth_weight(f32(z)))


def test_three_fragments_of_one_pixel_by_hand():
    """A 2 x 1 image: pixel 0 holds three fragments (coverage, depth and shadow margin
    each their own, listed out of depth order), pixel 1 one. Against the formula worked out
    in float64 (`composite_wboit`, the weight from the paper's eq. 8 as printed): the
    accumulation, the weight sum, the revealage and the smoke layer; the pixel of one
    fragment is the over rung's."""
    scene = jsmoke.load_scene(SCENES / "over_ties.toml", WBOIT)
    prep = jsmoke.prepare(scene)
    cov, z, margin = [0.5, 1.2, 0.3, 0.8], [2.3, 1.7, 4.1, 3.0], [0.3, -0.2, 0.05, -0.1]
    cache = _one_pixel_cache(cov, z, margin, [0, 0, 0, 1])
    lay = replace(resolve_layout("cpu"), lit_sum="scatter")
    cfg = replace(prep.cfg, width=2, height=1, layout=lay)
    fr = prep.frame(0)
    fr = fr._replace(smoke=SmokeFrame(fr.smoke.pos, fr.smoke.radius, fr.smoke.fade,
                                      fr.smoke.order,
                                      jnp.asarray([[sum(cov[:3]), cov[3]]], jnp.float32),
                                      over=cache))
    p = Params.make(density=0.9, softness=0.1, smoke_ambient=0.15, scao_ambient=0.3,
                    scao_gain=2.0, scao_ridge=0.5, lit_gain=1.3)
    rho = np.asarray(scene.smoke.albedo, np.float64)
    light = np.asarray(scene.light.intensity, np.float64)
    frags = [(zi, 0.9 * ci, rho * (0.15 + 1.3 * light * ref.sigmoid(mi / 0.1)))
             for ci, zi, mi in zip(cov, z, margin)]
    want = [ref.composite_wboit(np.zeros(3), frags[:3]), ref.composite_wboit(np.zeros(3),
                                                                             frags[3:])]
    acc = np.asarray(_wboit.accumulation(p, fr, cfg))[0]
    smoke = np.asarray(smoke_layer_jit(p, fr, cfg))[0]
    rev = np.asarray(_wboit.revealage(p, fr))[0]
    for k in range(2):
        c, accum, total, reveal = want[k]
        np.testing.assert_allclose(acc[k, :3], accum, rtol=2e-6)
        np.testing.assert_allclose(acc[k, 3], total, rtol=2e-6)
        np.testing.assert_allclose(rev[k], reveal, rtol=2e-6)
        np.testing.assert_allclose(smoke[k], c, rtol=2e-6)
    # one fragment: the over rung's (1 - e^-tau) c; three: not the sorted sum
    over = composite_over(np.zeros(3), [(zi, 0, tau, col) for zi, tau, col in frags[3:]])[0]
    np.testing.assert_allclose(smoke[1], over, rtol=2e-6)
    over3 = composite_over(np.zeros(3), [(zi, i, tau, col)
                                         for i, (zi, tau, col) in enumerate(frags[:3])])[0]
    assert np.abs(smoke[0] - over3).max() > 1e-2


def pixel_fragments(scene, pos, rad, fade, lit, depth):
    """{(row, col): [(z_p, tau, colour), ...]} in float64 from the particles (pos [N, 3],
    radius, fade and lit [N] per particle) and the opaque view depth [H, W] (MODEL.md 4)."""
    sm, r, cam, p = scene.smoke, scene.render, scene.camera, scene.params
    right, up, fwd = ref.look_at(cam.eye, cam.target, cam.up)
    eye = np.asarray(cam.eye, np.float64)
    zc = (np.asarray(pos, np.float64) - eye) @ fwd
    col_of = [np.asarray(sm.albedo) * (p.smoke_ambient + p.lit_gain
                                       * np.asarray(scene.light.intensity) * li) for li in lit]
    out = {}
    for row in range(r.height):
        for col in range(r.width):
            d = ref.pixel_ray(cam.eye, cam.target, cam.up, cam.fov_deg, r.width, r.height,
                              row, col)
            frags = []
            for i in range(len(pos)):
                _, q, zf = ref.billboard_hit(eye, d, pos[i], rad[i], right, up, fwd)
                phi = ref.soft_particle((depth[row, col] - zf) / sm.soft_fade_distance)
                tau = p.density * ref.kernel(q) * fade[i] * phi
                if tau > 0:
                    frags.append((zc[i], tau, col_of[i]))
            out[row, col] = frags
    return out


def reference_wboit(frags, behind, weight=ref.wboit_depth_weight):
    """(C [H, W, 3], accum [H, W, 4], R [H, W]) of `pixel_fragments` over `behind`."""
    h, w = behind.shape[:2]
    img, acc, rev = np.zeros((h, w, 3)), np.zeros((h, w, 4)), np.ones((h, w))
    saved = ref.wboit_depth_weight
    ref.wboit_depth_weight = weight
    try:
        for (row, col), fs in frags.items():
            img[row, col], acc[row, col, :3], acc[row, col, 3], rev[row, col] = \
                ref.composite_wboit(behind[row, col], fs)
    finally:
        ref.wboit_depth_weight = saved
    return img, acc, rev


def wboit_buffers(backend, scene, gl_renderer=None):
    """(frame [H, W, 3], smoke, accumulation [H, W, 4], revealage [H, W], mesh, depth, shadow
    map or None) of frame 0 from one back end."""
    r, cam = scene.render, scene.camera
    if backend == "jax":
        prep = jsmoke.prepare(scene)
        jx = jax_buffers(scene, prep)
        mesh = jx["mesh"][0] if "mesh" in jx else np.broadcast_to(
            np.asarray(r.background, np.float32), (r.height, r.width, 3))
        depth = jx["depth"][0] if "depth" in jx else np.full((r.height, r.width), cam.far)
        return (jx["frames"][0], jx["smoke"][0], jx["accumulation"][0], jx["revealage"][0],
                mesh, depth, jx["shadow"][0] if "shadow" in jx else None)
    res = gl_renderer.render_scene(scene)
    return (res.frames[0], res.smoke[0], res.accumulation[0], res.revealage[0], res.mesh[0],
            res.depth[0], None if res.shadow_maps is None else res.shadow_maps[0])


@pytest.fixture(params=["jax", "gl"])
def backend(request):
    if request.param == "gl":
        request.getfixturevalue("gl")
    return request.param


def _renderer(backend, request):
    return request.getfixturevalue("gl") if backend == "gl" else None


def _check_against_reference(got, want, atol):
    """got: a back end's (frame, smoke, accumulation, revealage); want: the reference's
    (frame, smoke layer over black, accumulation, revealage)."""
    for name, a, b in zip(("frame", "smoke", "accumulation", "revealage"), got, want):
        tol = atol * np.abs(b).max() if name == "accumulation" else atol   # weights ~1e3
        np.testing.assert_allclose(a, b, rtol=1e-5 if name == "accumulation" else 1e-6,
                                   atol=tol, err_msg=name)


def test_tied_depths_shadow_and_mesh_behind(backend, request):
    """tests/scenes/over_ties.toml as wboit: four still particles at view depths 1.92 and
    2.08, two shaded (lit 0) and two lit (lit 1) by each back end's own shadow map, a wall
    behind, each pixel up to four fragments. The frame, the smoke layer, the accumulation
    and the revealage against the float64 reference; the reference itself differs from the
    sorted over rung and from an unweighted mean (g = 1) by far more than the tolerance, so
    the test sees both the approximation and the weight."""
    scene = jsmoke.load_scene(SCENES / "over_ties.toml", WBOIT)
    frame, smoke, acc, rev, mesh, depth, smap = wboit_buffers(backend, scene,
                                                              _renderer(backend, request))
    pos, rad, fade = still_particles(scene)
    li = scene.light
    light = dict(eye=li.position, target=li.target, up=li.up, fov_deg=li.fov_deg,
                 near=li.near, far=li.far)
    lit = np.array([ref.lookup(smap, p, light, li.bias, scene.params.softness) for p in pos])
    np.testing.assert_allclose(lit, [0.0, 1.0, 1.0, 0.0], atol=1e-12)
    mesh, depth = np.asarray(mesh, np.float64), np.asarray(depth, np.float64)
    frags = pixel_fragments(scene, pos, rad, fade, lit, depth)
    img, wacc, wrev = reference_wboit(frags, mesh)
    black, _, _ = reference_wboit(frags, np.zeros_like(mesh))
    atol = 2e-6 if backend == "jax" else 2e-5
    _check_against_reference((frame, smoke, acc, rev), (img, black, wacc, wrev), atol)
    assert wrev.min() < 0.3 and max(len(f) for f in frags.values()) == 4
    over = np.zeros_like(img)
    for (row, col), fs in frags.items():
        over[row, col] = composite_over(mesh[row, col],
                                        [(z, i, t, c) for i, (z, t, c) in enumerate(fs)])[0]
    assert np.abs(over - img).max() > 0.05
    flat, _, _ = reference_wboit(frags, mesh, weight=lambda z: 1.0)
    assert np.abs(flat - img).max() > 100 * atol


@pytest.mark.parametrize("density", [0.37, 3.0])
def test_four_particles_over_background(backend, density, request):
    """tests/scenes/formulas_composite.toml as wboit (no mesh, lit = 1, phi = 1): four
    billboards at four view depths over a coloured background, overlapping pairwise (see
    test_over.py's twin)."""
    scene = jsmoke.load_scene(SCENES / "formulas_composite.toml",
                              WBOIT + [f"params.density={density}"])
    sm, r, cam = scene.smoke, scene.render, scene.camera
    L = ref.life_steps(sm.lifetime, r.dt)
    slots = ref.slot_positions(sm.center, sm.spacing, *sm.grid)
    pos, vel, k = ref.initial_particles(slots, sm.per_slot, sm.rise_speed, L, r.dt)
    pos, _ = ref.particle_step(pos, vel, np.zeros_like(pos), r.dt, sm.rise_speed, sm.buoyancy,
                               sm.drag, sm.jitter, sm.spawn_jitter)
    rad, fade = ref.radius_and_fade(ref.age(k, 1, L, r.dt), sm.radius, sm.growth, sm.lifetime,
                                    sm.fade_in, sm.fade_out)
    bg = np.broadcast_to(np.asarray(r.background, np.float64), (r.height, r.width, 3))
    frags = pixel_fragments(scene, pos, rad, fade, np.ones(len(pos)),
                            np.full((r.height, r.width), cam.far))
    img, wacc, wrev = reference_wboit(frags, bg)
    black, _, _ = reference_wboit(frags, np.zeros_like(bg))
    assert wrev.min() < (0.5 if density > 1 else 0.9)
    frame, smoke, acc, rev, *_ = wboit_buffers(backend, scene, _renderer(backend, request))
    atol = 2e-6 if backend == "jax" else 2e-5            # GL: interpolated q (test_formulas_gl)
    _check_against_reference((frame, smoke, acc, rev), (img, black, wacc, wrev), atol)


# --- against the over rung ---------------------------------------------------------------------

@pytest.mark.gl
def test_revealage_is_the_transmittance_and_one_fragment_is_over(gl):
    """On over_box_sphere.toml: the revealage equals the over rung's transmittance (JAX: the
    same expression, exactly; GL: the same blended product); where a pixel has one
    fragment wboit is over; where it has several it is not."""
    base = jsmoke.load_scene(SCENES / "over_box_sphere.toml")
    wb = jsmoke.load_scene(SCENES / "over_box_sphere.toml", WBOIT)
    po, pw = jsmoke.prepare(base), jsmoke.prepare(wb)
    p = Params.from_scene(base)
    fo, fw = po.frame(0), pw.frame(0)
    np.testing.assert_array_equal(np.asarray(_wboit.revealage(p, fw)),
                                  np.asarray(_over.transmittance(p, fo)))
    go, gw = gl.render_scene(base, mesh=po.mesh), gl.render_scene(wb, mesh=pw.mesh)
    np.testing.assert_allclose(gw.revealage[0], go.transmittance[0], atol=1e-6)
    assert gw.revealage[0].min() < 0.3

    r = base.render
    count = live_per_pixel(fw.smoke.over, r.width * r.height).reshape(r.height, r.width)
    one, many = count == 1, count >= 2
    assert one.sum() >= 20 and many.sum() >= 100
    so, sw = np.asarray(smoke_layer_jit(p, fo, po.cfg)), np.asarray(smoke_layer_jit(p, fw, pw.cfg))
    np.testing.assert_allclose(sw[one], so[one], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(gw.smoke[0][one], go.smoke[0][one], rtol=1e-5, atol=1e-6)
    assert np.abs(sw[many] - so[many]).max() > 1e-3
    # the frames: the same composite over the same mesh
    np.testing.assert_allclose(np.asarray(render_jit(p, fw, pw.cfg))[one],
                               np.asarray(render_jit(p, fo, po.cfg))[one], rtol=1e-5, atol=1e-6)


# --- parity --------------------------------------------------------------------------------------

SMALL_DEFAULT = ["render.width=64", "render.height=64", "smoke.per_slot=16",
                 "light.shadow_map_size=64", "params.density=0.28"]
PARITY = {
    "box_sphere_pixel": ("over_box_sphere.toml", WBOIT),
    # (with a lit gain other than 1, so that the gain's uniform is seen)
    "box_sphere_center_falloff": ("over_box_sphere.toml", WBOIT + [
        "render.shadow_mode=center", 'light.falloff="inverse_square"', "params.lit_gain=1.4"]),
    # an orbiting light, two frames from two cameras
    "orbit_torus": ("gl_orbit_torus.toml", WBOIT + ["params.density=0.3"]),
    # the default scene (the figure's shadow through the smoke) at 8 x its density
    "default": (None, WBOIT + SMALL_DEFAULT),
    # with the one-sided weight and opacity shadow maps (with falloff too, one silhouette
    # pixel of the mesh, lit 5x by the near light, misses the mesh's bar on every rung)
    "default_one_sided_opacity": (None, WBOIT + SMALL_DEFAULT + [
        'render.soft_weight="one_sided"', 'smoke.shadows="opacity"']),
}
_PARITY: dict = {}


def parity_buffers(gl_renderer, name):
    if name not in _PARITY:
        path, ov = PARITY[name]
        scene = jsmoke.load_scene(None if path is None else SCENES / path, ov)
        prep = jsmoke.prepare(scene)
        res = gl_renderer.render_scene(scene, mesh=prep.mesh)
        _PARITY[name] = (scene, prep, res, jax_buffers(scene, prep))
    return _PARITY[name]


@pytest.mark.gl
@pytest.mark.parametrize("name", list(PARITY))
def test_parity_accumulation_revealage_smoke_frame(gl, name):
    scene, prep, res, jx = parity_buffers(gl, name)
    assert prep.cfg.blend == "wboit" and prep.cfg.has_shadow
    assert res.accumulation.shape == jx["accumulation"].shape == res.frames.shape[:3] + (4,)
    for k in range(prep.count):
        covered = jx["revealage"][k] < COVERED
        assert jx["revealage"][k].min() < 0.3 and covered.mean() > 0.05
        share = ACCUMULATION.share(res.accumulation[k], jx["accumulation"][k])
        assert share >= ACCUMULATION.fraction, (name, k, share)
        check_image(f"{name} frame {k}", res.frames[k], jx["frames"][k], FINAL_FRAME)
        check_image(f"{name} smoke {k}", res.smoke[k], jx["smoke"][k], SMOKE_LAYER)
        check_image(f"{name} revealage {k}", res.revealage[k], jx["revealage"][k], REVEALAGE)
        for gl_buf, jx_buf in ((res.smoke[k], jx["smoke"][k]),
                               (res.revealage[k], jx["revealage"][k])):
            bad = smoke_problems(gl_buf, jx_buf, covered)
            assert not bad, f"{name} {k}: {bad}"


@pytest.mark.gl
def test_parity_sees_the_weight(gl, monkeypatch):
    """GL with the weight's depth factor dropped (g = 1, a plain alpha-weighted mean) fails
    the smoke layer's bars over the smoke and the accumulation's: the parity checks the
    weight, not only the sums (the revealage does not depend on it)."""
    from jsmoke.gl import _renderer, _shaders

    scene, prep, res, jx = parity_buffers(gl, "default")
    orig = _shaders.source
    orig("splat.frag")          # expanded and cached before the patch, as it stays
    flat_weight = "return 1.0 + 0.0 * clamp(10.0"
    monkeypatch.setattr(_shaders, "source",
                        lambda n: orig(n).replace("return clamp(10.0", flat_weight))
    assert flat_weight in _shaders.source("splat.frag")
    with _renderer.GLRenderer() as flat:
        wrong = flat.render_scene(scene, mesh=prep.mesh)
    covered = jx["revealage"][0] < COVERED
    assert not smoke_problems(wrong.revealage[0], jx["revealage"][0], covered)
    assert len(smoke_problems(wrong.smoke[0], jx["smoke"][0], covered)) >= 2
    assert ACCUMULATION.share(wrong.accumulation[0], jx["accumulation"][0]) < 1.0


def test_cli_compare_wboit_scene(gl, capsys, tmp_path):
    from jsmoke.cli import main

    rc = main(["compare", str(SCENES / "over_box_sphere.toml"), "--set", 'smoke.blend="wboit"',
               "--diff", str(tmp_path / "d.png")])
    out = capsys.readouterr().out
    for row in ("accumulation", "revealage", "smoke layer", "final frame"):
        assert row in out, out
    assert "transmittance" not in out and "FAIL" not in out
    assert rc == 0, out


# --- gradients ----------------------------------------------------------------------------------

GRAD_SCENE = SCENES / "fit_softness.toml"
GRAD_SMALL = ["render.width=32", "render.height=32", "smoke.per_slot=12",
              "render.splat_bound=16", "light.shadow_map_size=32", "params.density=0.2"] + WBOIT
_GRAD: dict = {}


def grad_prepared(shadow_mode, cache=True, extra=()):
    key = (shadow_mode, cache, tuple(extra))
    if key not in _GRAD:
        ov = GRAD_SMALL + [f"render.shadow_mode={shadow_mode}"] + list(extra)
        if not cache:
            ov.append("render.fragment_cache_mb=0")
        scene = jsmoke.load_scene(GRAD_SCENE, ov)
        _GRAD[key] = (scene, prepare_float32(scene))
    return _GRAD[key]


@pytest.mark.parametrize("shadow_mode", ["pixel", "center"])
@pytest.mark.parametrize("cache", [True, False])
def test_wboit_gradient_density_softness_ambient_gain(x64, shadow_mode, cache):
    scene, prep = grad_prepared(shadow_mode, cache)
    assert prep.cfg.cached == cache and prep.cfg.blend == "wboit"
    fr, cfg = as_float64(prep.frame(0)), prep.cfg
    assert float(jnp.min(_wboit.revealage(Params.from_scene(scene), fr))) < 0.3
    check_frame_gradient(scene, fr, cfg, ("density", "softness", "smoke_ambient", "lit_gain"),
                         11)


def test_wboit_gradient_with_opacity_maps_and_falloff(x64):
    scene, prep = grad_prepared("pixel", extra=('smoke.shadows="opacity"',
                                                'light.falloff="inverse_square"'))
    assert prep.cfg.has_opacity and prep.frames.smoke.opacity.depth_weight is not None
    fr, cfg = as_float64(prep.frame(0)), prep.cfg
    check_frame_gradient(scene, fr, cfg, ("density", "softness", "smoke_ambient", "lit_gain"),
                         12)


@pytest.mark.parametrize("mode, extra", [
    ("pixel", ()), ("center", ()),
    ("blend", ('render.soft_weight="one_sided"', 'light.falloff="inverse_square"'))])
def test_uncached_wboit_is_the_same_function(mode, extra):
    """Without stored fragments (the frame loop; prepare over the budget) the two sums are
    splatted straight from the particles, neither built nor sorted: the same image."""
    scene, cached = grad_prepared(mode, extra=extra)
    _, plain = grad_prepared(mode, cache=False, extra=extra)
    assert plain.frames.smoke.over is None and cached.frames.smoke.over is not None
    p = Params.from_scene(scene)
    a = np.asarray(render_jit(p, cached.frame(0), cached.cfg))
    b = np.asarray(render_jit(p, plain.frame(0), plain.cfg))
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)


def test_uncached_wboit_in_chunks_is_the_same_function():
    """The direct sums with every footprint class summed a few particles at a time (its
    padding slots masked in both channels): the frame of the stored fragments."""
    scene, cached = grad_prepared("pixel")
    plain = jsmoke.prepare(jsmoke.load_scene(GRAD_SCENE, GRAD_SMALL + [
        "render.shadow_mode=pixel", "render.fragment_cache_mb=0"]),
        layout=replace(resolve_layout(), splat_chunk_pixels=720))
    assert plain.frames.smoke.over is None
    # chunks that do not divide a class: padding slots in the last chunk
    assert any(b * b * cap > 720 and cap % max(1, 720 // (b * b)) for b, cap in
               plain.cfg.buckets)
    p = Params.from_scene(scene)
    a = np.asarray(render_jit(p, cached.frame(0), cached.cfg))
    b = np.asarray(render_jit(p, plain.frame(0), plain.cfg))
    np.testing.assert_allclose(a, b, rtol=2e-6, atol=2e-6)


def test_layouts_sum_the_same():
    """The cached sums in slabs, as a plain sorted scatter, and with run sums before the
    scatter: the same frame and the same Jacobian through the custom JVP."""
    from jsmoke import _fragcache

    scene = jsmoke.load_scene(GRAD_SCENE, GRAD_SMALL)
    cpu = resolve_layout("cpu")
    layouts = {"slabs": cpu, "scatter": replace(cpu, lit_sum="scatter"),
               "runs": replace(cpu, lit_sum="scatter", scatter_runs=True)}
    p = Params.from_scene(scene)
    th = jnp.asarray([getattr(scene.params, k) for k in PARAM_NAMES], jnp.float32)
    out = {}
    for name, lay in layouts.items():
        prep = jsmoke.prepare(scene, layout=lay)
        c = prep.frames.smoke.over
        assert prep.cfg.cached and c.depth_weight.ndim == (3 if name == "slabs" else 2)
        if name == "runs":
            assert c.index.shape[1] % _fragcache.CHUNK == 0
        fr = prep.frame(0)
        jac = jax.jacfwd(lambda t, fr=fr, cfg=prep.cfg: render(Params(*t), fr, cfg))(th)
        out[name] = (np.asarray(render_jit(p, fr, prep.cfg)), np.asarray(jac))
    assert np.abs(out["slabs"][1][..., PARAM_NAMES.index("softness")]).max() > 1e-3
    for name in ("scatter", "runs"):
        np.testing.assert_allclose(out[name][0], out["slabs"][0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(out[name][1], out["slabs"][1], rtol=1e-4,
                                   atol=1e-5 * np.abs(out["slabs"][1]).max())


# --- fits ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def fit_case():
    scene = jsmoke.load_scene(GRAD_SCENE, WBOIT + ["params.density=0.2"])
    prep = jsmoke.prepare(scene)
    truth = {k: getattr(scene.params, k) for k in PARAM_NAMES}
    return scene, prep, truth


def test_fit_jax_targets(fit_case):
    check_recovered_from_jax(fit_case)


@pytest.mark.gl
def test_fit_gl_targets(gl, fit_case):
    check_recovered_from_gl(gl, fit_case, _wboit.revealage)
