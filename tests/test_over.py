"""`[smoke] blend = "over"` (MODEL.md 8.1, beyond the thesis): absorbing smoke, both back
ends.

- hand-computed frames from an independent float64 reference (`composite_over`, written
  from the formula as a front-to-back loop, not the closed form the library uses);
- JAX-GL parity on scenes with a mesh and its shadow through the smoke (frame, smoke layer,
  transmittance), at the additive rung's bars;
- the thin limit (over -> additive to first order in density);
- float64 central differences vs jax.jacfwd vs jax.grad;
- fits from GL targets.

GL tests skip with the reason when no OpenGL context can be made, except under CI=true.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_formulas as ref
from test_fit import DRAWN, GL_RTOL, JAX_RTOL, MAX_STEPS, STARTS, assert_recovered
from test_gradients import (
    as_float64,
    assert_every_drawn_parameter_reaches,
    check_frame_gradient,
    check_gradient,
    prepare_float32,
    weights,
)

import jsmoke
from jsmoke import _over
from jsmoke._compare import (
    FINAL_FRAME,
    MESH_SHADING,
    SMOKE_LAYER,
    TRANSMITTANCE,
    ImageBar,
    jax_buffers,
)
from jsmoke._fit import fit
from jsmoke._params import PARAM_NAMES, Params, perturbed
from jsmoke._render import render, render_jit, render_params, smoke_layer
from jsmoke._scene import SceneError
from jsmoke.gl import gl_available

SCENES = Path(__file__).resolve().parent / "scenes"
GL_OK, GL_WHY = gl_available()
IN_CI = os.environ.get("CI", "").lower() == "true"
OVER = ["smoke.blend=over"]


# --- the reference -----------------------------------------------------------------------------

def composite_over(behind, fragments):
    """MODEL.md 8.1, front to back: each fragment (depth, index, tau, colour) in the order of
    (depth, index) (ties: the lower index in front) lets through exp(-tau) of what lies
    behind it and adds (1 - exp(-tau)) c of its own. Returns (C, T): the colour over
    `behind` and the transmittance. A loop over products, not the closed form
    exp(-density P_f) of the library."""
    c = np.zeros(3)
    t = 1.0
    for _, _, tau, colour in sorted(fragments, key=lambda f: (f[0], f[1])):
        c = c + t * (-math.expm1(-tau)) * np.asarray(colour)
        t = t * math.exp(-tau)
    return c + t * np.asarray(behind, np.float64), t


def reference_frame(scene, pos, rad, fade, lit, behind, depth, rule="model"):
    """C [H, W, 3], T [H, W] in float64 from the particles (pos [N, 3], radius, fade and lit
    [N] per particle), the opaque colour `behind` [H, W, 3] and view depth [H, W].
    rule: "model" (nearer in front, ties: lower index), or a wrong one to show that a scene
    tells them apart: "ties" (ties: higher index in front), "reverse" (farther in front)."""
    sm, r, cam = scene.smoke, scene.render, scene.camera
    p = scene.params
    right, up, fwd = ref.look_at(cam.eye, cam.target, cam.up)
    eye = np.asarray(cam.eye, np.float64)
    zc = (np.asarray(pos, np.float64) - eye) @ fwd      # each billboard's one view depth
    col_of = [np.asarray(sm.albedo) * (p.smoke_ambient + np.asarray(scene.light.intensity) * li)
              for li in lit]
    img = np.zeros((r.height, r.width, 3))
    trans = np.zeros((r.height, r.width))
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
                    frags.append((-zc[i] if rule == "reverse" else zc[i],
                                  -i if rule == "ties" else i, tau, col_of[i]))
            img[row, col], trans[row, col] = composite_over(behind[row, col], frags)
    return img, trans


def still_particles(scene):
    """Positions, radii, fades [N] of a scene whose particles do not move (rise speed,
    buoyancy, drag, jitter 0): at their slots, aged by the frame's step (MODEL.md 2)."""
    sm, r = scene.smoke, scene.render
    L = ref.life_steps(sm.lifetime, r.dt)
    slots = ref.slot_positions(sm.center, sm.spacing, *sm.grid)
    pos = np.repeat(slots, sm.per_slot, axis=0)
    k = np.array([ref.phase(i, sm.per_slot, L) for i in range(len(pos))])
    a = ref.age(k, r.warmup_steps, L, r.dt)
    rad, fade = ref.radius_and_fade(a, sm.radius, sm.growth, sm.lifetime, sm.fade_in,
                                    sm.fade_out)
    return pos, rad, fade


def backend_buffers(backend, scene, gl_renderer=None):
    """(frames [H, W, 3], smoke, transmittance [H, W], mesh [H, W, 3], depth [H, W],
    shadow map or None) of frame 0 from one back end."""
    if backend == "jax":
        prep = jsmoke.prepare(scene)
        jx = jax_buffers(scene, prep)
        r, cam = scene.render, scene.camera
        mesh = jx["mesh"][0] if "mesh" in jx else np.broadcast_to(
            np.asarray(r.background, np.float32), (r.height, r.width, 3))
        depth = jx["depth"][0] if "depth" in jx else np.full((r.height, r.width), cam.far)
        return (jx["frames"][0], jx["smoke"][0], jx["transmittance"][0], mesh, depth,
                jx["shadow"][0] if "shadow" in jx else None)
    res = gl_renderer.render_scene(scene)
    return (res.frames[0], res.smoke[0], res.transmittance[0], res.mesh[0], res.depth[0],
            None if res.shadow_maps is None else res.shadow_maps[0])


@pytest.fixture(params=["jax", "gl"])
def backend(request):
    if request.param == "gl":
        request.getfixturevalue("gl")
    return request.param


def renderer_for(backend, request):
    return request.getfixturevalue("gl") if backend == "gl" else None


# --- the scene key ------------------------------------------------------------------------------

def test_blend_key_and_additive_builds_nothing_new(tmp_path):
    scene = jsmoke.load_scene(SCENES / "gl_box_sphere.toml")
    assert scene.smoke.blend == "additive"                 # the thesis's model, the default
    prep = jsmoke.prepare(scene)
    assert prep.cfg.blend == "additive" and prep.cfg.over_capacity == 0
    assert prep.frames.smoke.over is None
    over = jsmoke.prepare(jsmoke.load_scene(SCENES / "gl_box_sphere.toml", OVER))
    assert over.cfg.blend == "over" and over.cfg.cached and over.cfg.over_capacity > 0
    assert over.frames.smoke.over is not None and over.frames.smoke.cache is None
    with pytest.raises(SceneError) as e:
        jsmoke.load_scene(None, ["smoke.blend=under"])
    msg = str(e.value)
    assert "\n" not in msg and "smoke.blend" in msg and "additive, over" in msg


# --- hand-computed frames ---------------------------------------------------------------------

@pytest.mark.parametrize("density", [0.37, 3.0])
def test_four_particles_over_background(backend, density, request):
    """tests/scenes/formulas_composite.toml (see test_formulas.py's additive twin: no mesh,
    lit = 1, phi = 1; after the one warm-up step each particle is p0 + 0.026 up) with blend
    = over: four billboards at four view depths over a coloured background, overlapping
    pairwise; at density 3 the front ones hide up to 90% of what is behind them."""
    scene = jsmoke.load_scene(SCENES / "formulas_composite.toml",
                              OVER + [f"params.density={density}"])
    sm, r, cam = scene.smoke, scene.render, scene.camera
    L = ref.life_steps(sm.lifetime, r.dt)
    slots = ref.slot_positions(sm.center, sm.spacing, *sm.grid)
    pos, vel, k = ref.initial_particles(slots, sm.per_slot, sm.rise_speed, L, r.dt)
    pos, _ = ref.particle_step(pos, vel, np.zeros_like(pos), r.dt, sm.rise_speed, sm.buoyancy,
                               sm.drag, sm.jitter, sm.spawn_jitter)
    rad, fade = ref.radius_and_fade(ref.age(k, 1, L, r.dt), sm.radius, sm.growth, sm.lifetime,
                                    sm.fade_in, sm.fade_out)
    bg = np.broadcast_to(np.asarray(r.background, np.float64), (r.height, r.width, 3))
    want, want_t = reference_frame(scene, pos, rad, fade, np.ones(len(pos)), bg,
                                   np.full((r.height, r.width), cam.far))
    assert want_t.min() < (0.5 if density > 1 else 0.9)   # the smoke absorbs
    frame, smoke, trans, *_ = backend_buffers(backend, scene, renderer_for(backend, request))
    atol = 2e-6 if backend == "jax" else 2e-5            # GL: interpolated q (test_formulas_gl)
    np.testing.assert_allclose(frame, want, atol=atol, rtol=1e-6)
    np.testing.assert_allclose(trans, want_t, atol=atol, rtol=1e-6)
    np.testing.assert_allclose(smoke, want - want_t[..., None] * bg, atol=atol, rtol=1e-6)


def test_tied_depths_shadow_and_mesh_behind(backend, request):
    """tests/scenes/over_ties.toml: 4 still particles at view depths 1.92 (slots 1, 3) and
    2.08 (slots 0, 2); two boxes shade the centres of slots 0 and 3 (lit = 0; centre mode),
    slots 1 and 2 are lit (lit = 1), checked against each back end's own shadow map with the
    reference lookup. The wall behind (phi = 1 at depth 3) is the back end's own mesh layer,
    seen through the smoke. The other tie rule, or the reverse order, would differ from the
    reference by far more than the tolerance (asserted, so that the scene can tell)."""
    scene = jsmoke.load_scene(SCENES / "over_ties.toml")
    frame, smoke, trans, mesh, depth, smap = backend_buffers(backend, scene,
                                                             renderer_for(backend, request))
    pos, rad, fade = still_particles(scene)
    li = scene.light
    light = dict(eye=li.position, target=li.target, up=li.up, fov_deg=li.fov_deg,
                 near=li.near, far=li.far)
    lit = np.array([ref.lookup(smap, p, light, li.bias, scene.params.softness) for p in pos])
    np.testing.assert_allclose(lit, [0.0, 1.0, 1.0, 0.0], atol=1e-12)
    mesh = np.asarray(mesh, np.float64)
    depth = np.asarray(depth, np.float64)
    want, want_t = reference_frame(scene, pos, rad, fade, lit, mesh, depth)
    atol = 2e-6 if backend == "jax" else 2e-5
    np.testing.assert_allclose(frame, want, atol=atol, rtol=1e-6)
    np.testing.assert_allclose(trans, want_t, atol=atol, rtol=1e-6)
    np.testing.assert_allclose(smoke, want - want_t[..., None] * mesh, atol=atol, rtol=1e-6)
    assert want_t.min() < 0.3
    for rule in ("ties", "reverse"):
        other, _ = reference_frame(scene, pos, rad, fade, lit, mesh, depth, rule)
        assert np.abs(other - want).max() > 0.05, rule


# --- parity --------------------------------------------------------------------------------------

PARITY = {
    "box_sphere_pixel": ("over_box_sphere.toml", []),
    "box_sphere_center": ("over_box_sphere.toml", ["render.shadow_mode=center"]),
    # an orbiting light, two frames from two cameras (a sort per camera and frame)
    "orbit_torus": ("gl_orbit_torus.toml", OVER + ["params.density=0.3"]),
    # the default scene (the figure's shadow through the smoke) at 8 x its density
    "default": (None, OVER + ["render.width=64", "render.height=64", "smoke.per_slot=16",
                              "light.shadow_map_size=64", "params.density=0.28"]),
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


def check_image(tag, a, b, bar: ImageBar):
    missed = bar.failures(a, b)
    assert not missed, f"{tag}: " + "; ".join(missed)


# The additive rung's bars over the whole image see little of the smoke when it covers a
# tenth of it: the GL smoke drawn in the wrong order (front to back) is off by up to 0.23
# and still meets 40 dB over the image (42.5 dB on box_sphere_pixel). So the smoke's own
# buffers also meet the same bars over the pixels it covers (T < COVERED), and a max-abs
# bar: both back ends compute the same float32 sums there (measured <= 1.1e-6; the mesh's
# silhouette pixels, where the rasterisers differ, are in the frame's bars only).
COVERED = 0.99
SMOKE_MAX_ABS = 1e-4


def smoke_problems(a, b, covered) -> list[str]:
    """What keeps the smoke buffer a (GL) from matching b (JAX) over the covered pixels."""
    a, b = np.asarray(a)[covered], np.asarray(b)[covered]
    out = [f"{x} over the smoke" for x in SMOKE_LAYER.failures(a, b)]
    m = float(np.abs(a - b).max())
    if m > SMOKE_MAX_ABS:
        out.append(f"max abs {m:.3g} > {SMOKE_MAX_ABS}")
    return out


def check_rung_buffers(name, prep, res, jx, k):
    """Image k of a rung's GL result `res` against the JAX buffers `jx`, buffer by buffer:
    the smoke layer, the mesh and the frame where there is a mesh (else the frame at the
    smoke's bar), and for over the transmittance and the smoke over the covered pixels."""
    over = prep.cfg.blend == "over"
    bars = [("smoke", SMOKE_LAYER)]
    bars += [("mesh", MESH_SHADING), ("frames", FINAL_FRAME)] if prep.cfg.has_mesh else \
        [("frames", SMOKE_LAYER)]
    if over:
        bars += [("transmittance", TRANSMITTANCE)]
    for buf, bar in bars:
        missed = bar.failures(getattr(res, buf)[k], jx[buf][k])
        assert not missed, f"{name} {buf} {k}: {missed}"
    if over:
        covered = jx["transmittance"][k] < COVERED
        bad = smoke_problems(res.smoke[k], jx["smoke"][k], covered)
        assert not bad, f"{name} smoke {k}: {bad}"


@pytest.mark.gl
@pytest.mark.parametrize("name", list(PARITY))
def test_parity_frame_smoke_transmittance(gl, name):
    scene, prep, res, jx = parity_buffers(gl, name)
    assert prep.cfg.blend == "over" and prep.cfg.has_shadow and prep.cfg.cached
    assert res.transmittance.shape == jx["transmittance"].shape == res.frames.shape[:3]
    for k in range(prep.count):
        covered = jx["transmittance"][k] < COVERED
        # the smoke is in view and absorbs
        assert jx["transmittance"][k].min() < 0.3 and covered.mean() > 0.05
        check_image(f"{name} frame {k}", res.frames[k], jx["frames"][k], FINAL_FRAME)
        check_image(f"{name} smoke {k}", res.smoke[k], jx["smoke"][k], SMOKE_LAYER)
        check_image(f"{name} transmittance {k}", res.transmittance[k], jx["transmittance"][k],
                    SMOKE_LAYER)
        for buf in ("smoke", "transmittance"):
            bad = smoke_problems(getattr(res, buf)[k], jx[buf][k], covered)
            assert not bad, f"{name} {buf} {k}: {bad}"


@pytest.mark.gl
@pytest.mark.parametrize("name", ["box_sphere_pixel", "default"])
def test_parity_sees_the_order(gl, name):
    """The scene drawn in the wrong order (front to back) in GL fails the smoke's bars: the
    parity above checks the sort, not only the sums (the transmittance, a product, does not
    depend on the order)."""
    scene, prep, res, jx = parity_buffers(gl, name)
    from jsmoke.gl import _renderer

    orig = _renderer.back_to_front
    try:
        _renderer.back_to_front = lambda cam, p: orig(cam, p)[::-1].copy()
        wrong = gl.render_scene(scene, mesh=prep.mesh)
    finally:
        _renderer.back_to_front = orig
    covered = jx["transmittance"][0] < COVERED
    assert not smoke_problems(wrong.transmittance[0], jx["transmittance"][0], covered)
    bad = smoke_problems(wrong.smoke[0], jx["smoke"][0], covered)
    assert len(bad) >= 2, bad      # PSNR over the smoke and max abs, at least


def test_cli_compare_over_scene(gl, capsys, tmp_path):
    from jsmoke.cli import main

    rc = main(["compare", str(SCENES / "over_box_sphere.toml"), "--diff",
               str(tmp_path / "d.png")])
    out = capsys.readouterr().out
    assert "transmittance" in out and "smoke layer" in out and "final frame" in out
    assert rc == 0, out


# --- the thin limit ---------------------------------------------------------------------------

def test_thin_limit_is_the_additive_rung(x64):
    """alpha = 1 - exp(-tau) = tau - tau^2/2 + ..., T_f = 1 - O(density): the over smoke layer
    (the frame minus T times the mesh) over the additive smoke layer -> 1 as density -> 0,
    the gap shrinking linearly in density."""
    scene = jsmoke.load_scene(SCENES / "over_box_sphere.toml")
    over = jsmoke.prepare(scene)
    add = jsmoke.prepare(jsmoke.load_scene(SCENES / "over_box_sphere.toml",
                                           ["smoke.blend=additive"]))
    fo, fa = as_float64(over.frame(0)), as_float64(add.frame(0))
    base = np.array([getattr(scene.params, k) for k in PARAM_NAMES])
    frame = jax.jit(lambda th: render(Params(*th), fo, over.cfg))
    trans = jax.jit(lambda th: _over.transmittance(Params(*th), fo))
    additive = jax.jit(lambda th: smoke_layer(Params(*th), fa, add.cfg))
    behind = np.asarray(frame(jnp.asarray(base).at[0].set(0.0)))    # density 0: the mesh
    gaps = []
    for d in (1e-2, 1e-3, 1e-4):
        th = jnp.asarray(base).at[0].set(d)
        lhs = np.asarray(frame(th)) - np.asarray(trans(th))[..., None] * behind
        rhs = np.asarray(additive(th))
        m = rhs > 1e-3 * rhs.max()
        assert m.sum() > 100
        gaps.append(np.abs(lhs[m] / rhs[m] - 1.0).max())
    assert gaps[0] < 0.2 and gaps[2] < 1e-3
    np.testing.assert_allclose(gaps[1] / gaps[0], 0.1, rtol=0.2)   # first order in density
    np.testing.assert_allclose(gaps[2] / gaps[1], 0.1, rtol=0.2)


# --- gradients ----------------------------------------------------------------------------------

GRAD_SCENE = SCENES / "fit_softness.toml"
GRAD_SMALL = ["render.width=32", "render.height=32", "smoke.per_slot=12",
              "render.splat_bound=16", "light.shadow_map_size=32", "params.density=0.2"] + OVER
_GRAD: dict = {}


def grad_prepared(shadow_mode, cache=True):
    key = (shadow_mode, cache)
    if key not in _GRAD:
        ov = GRAD_SMALL + [f"render.shadow_mode={shadow_mode}"]
        if not cache:
            ov.append("render.fragment_cache_mb=0")
        scene = jsmoke.load_scene(GRAD_SCENE, ov)
        _GRAD[key] = (scene, prepare_float32(scene))
    return _GRAD[key]


@pytest.mark.parametrize("shadow_mode", ["pixel", "center"])
@pytest.mark.parametrize("cache", [True, False])
def test_over_gradient_density_softness_ambient(x64, shadow_mode, cache):
    scene, prep = grad_prepared(shadow_mode, cache)
    assert prep.cfg.cached == cache and prep.cfg.blend == "over"
    fr, cfg = as_float64(prep.frame(0)), prep.cfg
    assert float(jnp.min(_over.transmittance(Params.from_scene(scene), fr))) < 0.3
    check_frame_gradient(scene, fr, cfg, ("density", "softness", "smoke_ambient"), 7)


def test_over_gradient_every_parameter(x64):
    scene, prep = grad_prepared("pixel")
    fr, cfg = as_float64(prep.frame(0)), prep.cfg
    w = weights((cfg.height, cfg.width, 3), 8)
    f = lambda th: jnp.sum(w * render(Params(*th), fr, cfg))
    th0 = np.array([getattr(scene.params, k) for k in PARAM_NAMES])
    g = check_gradient(f, th0, PARAM_NAMES)
    assert_every_drawn_parameter_reaches(g)


def test_uncached_over_is_the_same_function():
    for mode in ("pixel", "center"):
        scene, cached = grad_prepared(mode)
        _, plain = grad_prepared(mode, cache=False)
        assert plain.frames.smoke.over is None
        p = Params.from_scene(scene)
        a = np.asarray(render_jit(p, cached.frame(0), cached.cfg))
        b = np.asarray(render_jit(p, plain.frame(0), plain.cfg))
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)


# --- fits ---------------------------------------------------------------------------------------

FIT_OVER = OVER + ["params.density=0.2"]


@pytest.fixture(scope="module")
def fit_case():
    scene = jsmoke.load_scene(GRAD_SCENE, FIT_OVER)
    prep = jsmoke.prepare(scene)
    truth = {k: getattr(scene.params, k) for k in PARAM_NAMES}
    return scene, prep, truth


def fit_every_parameter(prep, targets, truth, factors):
    # every parameter, the lit gain too: where the smoke absorbs, its transmittance (or
    # wboit's revealage, the same product) fixes density
    init = perturbed(truth, DRAWN, factors)
    return fit(prep, targets, DRAWN, init, truth, max_steps=MAX_STEPS)


def check_recovered_from_jax(case):
    """An absorbing rung's fit case (scene, prep, truth) recovers every parameter from its
    own JAX targets, from the first of STARTS."""
    scene, prep, truth = case
    res = fit_every_parameter(prep, render_params(prep, truth), truth, STARTS[0])
    assert not res.identifiability["unidentifiable"]
    assert_recovered(res, JAX_RTOL, DRAWN)


def check_recovered_from_gl(gl, case, remaining):
    """The same from GL targets, from each of STARTS; remaining(params, frame) [H, W] is
    the light the smoke lets through (transmittance or revealage), which must show dense
    smoke so that density is fixed by it."""
    scene, prep, truth = case
    targets = np.asarray(gl.render_scene(scene, truth, mesh=prep.mesh).frames, np.float32)
    assert float(remaining(Params.from_scene(scene), prep.frame(0)).min()) < 0.3
    for factors in STARTS:
        res = fit_every_parameter(prep, targets, truth, factors)
        assert not res.identifiability["unidentifiable"]
        assert_recovered(res, GL_RTOL, DRAWN)


def test_fit_jax_targets(fit_case):
    check_recovered_from_jax(fit_case)


@pytest.mark.gl
def test_fit_gl_targets(gl, fit_case):
    check_recovered_from_gl(gl, fit_case, _over.transmittance)


# --- execution layouts ------------------------------------------------------------------------

def test_layouts_sum_the_same():
    """The cached sum in slabs (a CPU's layout), as a plain sorted scatter, and with run sums
    before the scatter (a GPU's; run here on the CPU): the same frame, and the same
    derivative images through the custom JVP."""
    from dataclasses import replace

    from jsmoke._frame import resolve_layout

    scene = jsmoke.load_scene(GRAD_SCENE, GRAD_SMALL)
    cpu = resolve_layout("cpu")
    layouts = {"slabs": cpu, "scatter": replace(cpu, lit_sum="scatter"),
               "runs": replace(cpu, lit_sum="scatter", scatter_runs=True)}
    p = Params.from_scene(scene)
    th = jnp.asarray([getattr(scene.params, k) for k in PARAM_NAMES], jnp.float32)
    out = {}
    for name, lay in layouts.items():
        prep = jsmoke.prepare(scene, layout=lay)
        assert prep.cfg.cached and prep.cfg.layout == lay
        c = prep.frames.smoke.over
        assert c.front.ndim == (3 if name == "slabs" else 2)    # [K, S, L] or [K, C]
        fr = prep.frame(0)
        if name == "runs":
            from jsmoke import _fragcache
            assert c.index.shape[1] % _fragcache.CHUNK == 0      # the run sums apply
        jac = jax.jacfwd(lambda t, fr=fr, cfg=prep.cfg: render(Params(*t), fr, cfg))(th)
        out[name] = (np.asarray(render_jit(p, fr, prep.cfg)), np.asarray(jac))
    for name in ("scatter", "runs"):
        np.testing.assert_allclose(out[name][0], out["slabs"][0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(out[name][1], out["slabs"][1], rtol=1e-4,
                                   atol=1e-5 * np.abs(out["slabs"][1]).max())


# --- the depth-ordered scan (a frame drawn once) ----------------------------------------------

SCAN_CASES = {
    # exact ties in view depth (the lower index in front), mesh behind, centre-mode shadow
    "ties": (SCENES / "over_ties.toml", []),
    "pixel": (GRAD_SCENE, GRAD_SMALL),
    "center": (GRAD_SCENE, GRAD_SMALL + ["render.shadow_mode=center"]),
    "blend, one-sided, falloff": (GRAD_SCENE, GRAD_SMALL + [
        "render.shadow_mode=blend", "render.shadow_blend=0.5", 'render.soft_weight="one_sided"',
        'light.falloff="inverse_square"']),
    # no mesh, so no shadow caster: the lit side is F alone
    "falloff alone": (SCENES / "gl_smoke_only.toml", OVER + ['light.falloff="inverse_square"']),
}
# the scan, compiled (statics: width, height, the classes, the shadow mode and the flags)
_SCAN = jax.jit(_over.scan_lit_sum, static_argnums=(4, 5, 6, 13),
                static_argnames=("one_sided", "beta", "groups", "with_coverage"))


@pytest.mark.parametrize("name", sorted(SCAN_CASES))
def test_scan_is_the_sorted_sum(name):
    """`_over.scan_lit_sum` (the particles sorted, their tiles drawn in that order by a
    scan over G groups) against the sorted fragments' `lit_sum(build(...))`, the order the
    reference frames check: the same image for 1 and 3 groups and the default, which split
    the depth order in different places (a tie across a group boundary included), and the
    coverage it forms beside it is the splat's."""
    path, sets = SCAN_CASES[name]
    scene = jsmoke.load_scene(path, sets)
    prep = jsmoke.prepare(scene)
    fr, cfg = prep.frame(0), prep.cfg
    assert _over.needs_fragments(cfg) and cfg.has_shadow == (name != "falloff alone")
    p = Params.from_scene(scene)
    args = _over.build_args(fr, cfg)
    kw = dict(target=_over.target_of(cfg), one_sided=cfg.soft_weight == "one_sided",
              beta=cfg.shadow_blend)
    want = _over.lit_sum(_over.build_jit(*args, capacity=cfg.over_capacity, **kw),
                         p.density, p.softness, cfg.width, cfg.height, cfg.layout)
    assert float(jnp.max(want)) > 0.05
    items = _over.scan_items(cfg.buckets)[1].shape[0]
    for groups in (1, 3, None):
        cov, lit = _SCAN(*args, p.density, p.softness, groups=groups, with_coverage=True,
                         **kw)
        np.testing.assert_allclose(lit, want, rtol=1e-5, atol=1e-6 * float(jnp.max(want)),
                                   err_msg=f"groups {groups} of {items} tiles")
        np.testing.assert_allclose(cov, fr.smoke.coverage_sum, rtol=1e-5, atol=1e-6)


def test_scan_gradient_is_the_sorted_sums(x64):
    """d/d density and d/d softness of the scan's sum (plain forward-mode autodiff through
    the scan) against the sorted cache's custom JVP, in float64."""
    scene, prep = grad_prepared("pixel")
    fr, cfg = as_float64(prep.frame(0)), prep.cfg
    args = _over.build_args(fr, cfg)
    cache = _over.build_jit(*args, capacity=cfg.over_capacity)
    th = jnp.asarray([scene.params.density, scene.params.softness], jnp.float64)
    sorted_ = lambda t: _over.lit_sum(cache, t[0], t[1], cfg.width, cfg.height, cfg.layout)
    scanned = lambda t: _SCAN(*args, t[0], t[1], groups=3)
    a, b = jax.jit(jax.jacfwd(sorted_))(th), jax.jacfwd(scanned)(th)
    assert float(jnp.min(jnp.max(jnp.abs(a), (0, 1)))) > 1e-3       # both columns live
    np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12)


def test_scan_tiles_cover_each_patch_once():
    """`scan_items`: a class of bound B is ceil(B / t)^2 tiles of t x t (t the smallest
    class's B); `_splat.window_patches` over a particle's tiles gives each pixel of its
    B x B patch once, with `patches`' values, and nothing outside it."""
    from jsmoke._camera import make_view
    from jsmoke._splat import patches, window_patches

    buckets = ((20, 3), (12, 2), (8, 1))
    t, slot, bound, du, dv = _over.scan_items(buckets)
    assert t == 8 and slot.shape[0] == 3 * 9 + 2 * 4 + 1
    np.testing.assert_array_equal(np.bincount(slot), [9, 9, 9, 4, 4, 1])
    view = make_view(eye=(0.0, 0.0, 4.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                     fov_deg=50.0, aspect=1.0, near=0.1, far=20.0)
    rng = np.random.default_rng(3)
    pos = jnp.asarray(rng.uniform(-1.2, 1.2, (6, 3)), jnp.float32)
    # footprints up to 15, 7.7 and 4.6 px, inside their classes' patches; slot 0's (0.8,
    # up to 25 px) overflows its 20 px patch, whose tiles reach 24 px: the windows must
    # drop what lies outside the patch, as the patch does
    radius = jnp.asarray([0.8, 0.5, 0.5, 0.25, 0.25, 0.15], jnp.float32)
    w = h = 40
    for s in range(6):
        b = int(bound[slot == s][0])
        whole = patches(view, w, h, b, pos[s:s + 1], radius[s:s + 1])
        got = np.zeros(w * h + 1)
        for k in np.flatnonzero(slot == s):
            win = window_patches(view, w, h, jnp.asarray([b]), pos[s:s + 1], radius[s:s + 1],
                                 jnp.asarray([du[k]]), jnp.asarray([dv[k]]), t)
            np.add.at(got, np.asarray(win.index).ravel(), np.asarray(win.kernel).ravel())
        want = np.zeros(w * h + 1)
        np.add.at(want, np.asarray(whole.index).ravel(), np.asarray(whole.kernel).ravel())
        assert (want[:-1] > 0).sum() >= 9
        np.testing.assert_array_equal(got[:-1], want[:-1])


def test_loop_over_draws_by_scan_on_a_cpu():
    """The CPU layout draws an uncached over frame by the scan (the GPU's sorts), and a
    layout with another order is refused."""
    from jsmoke._frame import Layout, resolve_layout

    assert resolve_layout("cpu").over_order == "scan"
    assert resolve_layout("gpu").over_order == "sort"
    with pytest.raises(ValueError, match="over_order must be one of sort, scan"):
        Layout("cpu", 16, 4, True, 16, "slabs", False, over_order="bubble")
