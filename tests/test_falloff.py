"""`[light] falloff = "inverse_square"` and the lit gain (MODEL.md 8.2, 8.3), both back ends.

- the scene keys, their defaults and their one-line errors (library and `jsmoke render`);
- with falloff off and lit gain 1 nothing new is built, and the frame is the thesis's
  formula on the prepared sums, bit for bit;
- a hand-computed mesh pixel under falloff (float64 reference), which a wrong exponent or
  the distance to the light's target instead of the light fails;
- JAX-GL parity per buffer, both shadow modes, both blends, at the existing bars;
- float64 central differences vs jax.jacfwd vs jax.grad in density, softness, lit_gain;
- a fit from GL targets (over blend, lit gain free) that recovers the parameters.

GL tests skip with the reason when no OpenGL context can be made, except under CI=true.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_formulas as ref
from test_fit import GL_RTOL, MAX_STEPS, assert_recovered
from test_gradients import (
    as_float64,
    check_frame_gradient,
    prepare_float32,
)
from test_over import check_rung_buffers

import jsmoke
from jsmoke import _fragcache, _over
from jsmoke._compare import jax_buffers
from jsmoke._falloff import DIST2_FLOOR, falloff
from jsmoke._fit import default_names, fit
from jsmoke._params import PARAM_NAMES, ParamError, Params, perturbed
from jsmoke._render import render_jit, render_params, smoke_layer_jit
from jsmoke._scene import SceneError
from jsmoke.gl import gl_available

SCENES = Path(__file__).resolve().parent / "scenes"
GL_OK, GL_WHY = gl_available()
IN_CI = os.environ.get("CI", "").lower() == "true"
ON = ["light.falloff=inverse_square"]


# --- the scene keys ---------------------------------------------------------------------------

def test_keys_defaults_and_errors():
    scene = jsmoke.load_scene(SCENES / "gl_box_sphere.toml")
    assert scene.light.falloff == "none" and scene.params.lit_gain == 1.0
    assert PARAM_NAMES.index("lit_gain") == 6 and PARAM_NAMES.index("scao_ridge") == 5
    with pytest.raises(SceneError) as e:
        jsmoke.load_scene(None, ["light.falloff=cubic"])
    msg = str(e.value)
    assert "\n" not in msg and "light.falloff" in msg and "none, inverse_square" in msg
    for bad, needle in (("-0.5", ">= 0"), ("nan", "finite")):
        with pytest.raises(SceneError) as e:
            jsmoke.load_scene(None, [f"params.lit_gain={bad}"]) if bad != "nan" else \
                jsmoke.Scene.from_dict({"params": {"lit_gain": float("nan")}})
        assert "params.lit_gain" in str(e.value) and needle in str(e.value)
        with pytest.raises(ParamError, match=f"lit_gain.*{needle}"):
            Params.make(**{**scene.param_values(), "lit_gain": float(bad)})
    # left out, Params.make takes the thesis's value
    rest = {k: v for k, v in scene.param_values().items() if k != "lit_gain"}
    assert float(Params.make(**rest).lit_gain) == 1.0


def test_cli_render_refuses_a_bad_falloff(capsys, tmp_path):
    from test_cli_errors import SMOKE_ONLY, run

    _, line = run(capsys, ["render", SMOKE_ONLY, "--set", "light.falloff=cubic", "-o",
                           str(tmp_path / "f.png")], tmp_path)
    assert "light.falloff" in line and "none, inverse_square" in line, line


def test_default_fitted_parameters():
    """lit_gain is fitted by default under blend = over only: on the additive rung density
    * A_s and density * g are all the images see."""
    add = jsmoke.prepare(jsmoke.load_scene(SCENES / "gl_smoke_only.toml", ON))
    over = jsmoke.prepare(jsmoke.load_scene(SCENES / "gl_smoke_only.toml",
                                            ON + ["smoke.blend=over"]))
    assert "lit_gain" not in default_names(add.cfg)
    assert default_names(over.cfg) == ("density", "smoke_ambient", "lit_gain")


def test_floor_keeps_a_point_on_the_light_finite():
    p = jnp.asarray([1.0, 2.0, 3.0])
    f = falloff(jnp.stack([p, p + 1.0]), p, jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(f)))
    np.testing.assert_allclose(float(f[0]), 14.0 / DIST2_FLOOR, rtol=1e-6)
    np.testing.assert_allclose(float(f[1]), 14.0 / 3.0, rtol=1e-6)
    g = jax.grad(lambda q: jnp.sum(falloff(q[None], p, jnp.zeros(3))))(p)
    assert np.all(np.isfinite(np.asarray(g)))


# --- off: the thesis's frame, unchanged ---------------------------------------------------------

@pytest.mark.parametrize("mode", ["pixel", "center"])
def test_off_builds_nothing_and_is_the_formula(mode):
    """falloff none: no falloff arrays anywhere; lit_gain 1: the frame is density rho_s (A_s
    cov + I_L lit_sum) of the prepared sums, bit for bit; lit_gain 0.25 scales the lit
    term alone."""
    scene = jsmoke.load_scene(SCENES / "gl_box_sphere.toml", [f"render.shadow_mode={mode}"])
    prep = jsmoke.prepare(scene)
    cfg, fr = prep.cfg, prep.frame(0)
    assert cfg.falloff == "none" and cfg.light_target is None and cfg.cached
    assert fr.smoke.falloff_sum is None
    over = jsmoke.prepare(jsmoke.load_scene(SCENES / "over_box_sphere.toml",
                                            [f"render.shadow_mode={mode}"]))
    assert over.frames.smoke.over.falloff is None
    p = Params.from_scene(scene)
    lit = _fragcache.lit_sum(fr.smoke.cache, fr.smoke.lit_outside, p.softness, cfg.width,
                             cfg.height, cfg.layout)
    cov = fr.smoke.coverage_sum
    albedo = jnp.asarray(cfg.smoke_albedo)[None, None]
    intensity = fr.light_intensity[None, None]

    def formula(g):
        return jax.jit(lambda: p.density * albedo * (
            p.smoke_ambient * cov[..., None] + g * intensity * lit[..., None]))()

    np.testing.assert_array_equal(np.asarray(smoke_layer_jit(p, fr, cfg)),
                                  np.asarray(formula(1.0)))
    q = p._replace(lit_gain=jnp.float32(0.25))
    np.testing.assert_allclose(np.asarray(smoke_layer_jit(q, fr, cfg)),
                               np.asarray(formula(0.25)), rtol=1e-6, atol=1e-7)


# --- a hand-computed mesh pixel ------------------------------------------------------------------

PLANE = {
    "render": {"width": 24, "height": 20, "background": [0.0, 0.0, 0.0]},
    "camera": {"eye": [0.4, 2.2, 3.1], "target": [0.1, 0.0, -0.2], "fov_deg": 50.0},
    # close to the plane and off to one side: F runs from ~0.3 to ~6 over the image
    "light": {"position": [-1.1, 0.9, 0.35], "target": [0.6, 0.0, -0.45],
              "intensity": [0.9, 0.8, 0.7], "falloff": "inverse_square"},
    "mesh": [{"primitive": "plane", "scale": [6.0, 1.0, 6.0], "albedo": [0.6, 0.5, 0.4],
              "specular": 0.3, "shininess": 9.0, "scao": False, "casts_shadow": False}],
    "smoke": False,
    "params": {"scao_ambient": 0.2},
}


def plane_reference(scene, rule="model"):
    """[H, W, 3] float64: MODEL.md 3 with I_L F(x), F = (|target - p_L| / |x - p_L|)^2, at
    the pixel's world point x on the plane y = 0 (s = 1: nothing casts a shadow; ao = 1: no
    SCAO). rule "exponent1" and "target" are the wrong formulas the test must tell apart."""
    r, cam, li = scene.render, scene.camera, scene.light
    m = scene.meshes[0]
    pl, tg = np.asarray(li.position), np.asarray(li.target)
    out = np.zeros((r.height, r.width, 3))
    hit = np.zeros((r.height, r.width), bool)
    for row in range(r.height):
        for col in range(r.width):
            d = ref.pixel_ray(cam.eye, cam.target, cam.up, cam.fov_deg, r.width, r.height,
                              row, col)
            t, x = ref.ray_plane(cam.eye, d, np.zeros(3), np.array([0.0, 1.0, 0.0]))
            # on the 6 x 6 plane, a pixel clear of its edges
            hit[row, col] = t > 0 and abs(x[0]) < 2.9 and abs(x[2]) < 2.9
            f = np.sum((tg - pl) ** 2) / np.sum((x - pl) ** 2)
            if rule == "exponent1":
                f = np.sqrt(f)
            elif rule == "target":
                f = np.sum((tg - pl) ** 2) / np.sum((x - tg) ** 2)
            out[row, col] = ref.blinn_phong(x, [0, 1, 0], cam.eye, pl, li.intensity, m.albedo,
                                            m.specular, m.shininess, np.zeros(3), f,
                                            scene.params.scao_ambient, 1.0)
    return out, hit


@pytest.mark.parametrize("backend", ["jax", "gl"])
def test_mesh_direct_term_hand_computed(backend, request):
    scene = jsmoke.Scene.from_dict(PLANE, name="plane")
    if backend == "jax":
        img = render_params(jsmoke.prepare(scene), scene.param_values())[0]
        atol = 2e-5      # float32 G-buffer barycentrics
    else:
        img = request.getfixturevalue("gl").render_scene(scene).frames[0]
        atol = 1e-4      # GL's interpolated world point
    want, hit = plane_reference(scene)
    assert hit.mean() > 0.6
    want = want[hit]
    assert want.max() > 1.0 and want.min() < 0.3          # F reaches the image
    np.testing.assert_allclose(img[hit], want, atol=atol, rtol=1e-5)
    for rule in ("exponent1", "target"):
        assert np.abs(plane_reference(scene, rule)[0][hit] - want).max() > 100 * atol, rule


# --- parity ---------------------------------------------------------------------------------------

GAIN = ["params.lit_gain=0.6"]
PARITY = {
    "additive_pixel": ("gl_box_sphere.toml", ["render.shadow_mode=pixel"]),
    "additive_center": ("gl_box_sphere.toml", ["render.shadow_mode=center"]),
    "over_pixel": ("over_box_sphere.toml", []),
    "over_center": ("over_box_sphere.toml", ["render.shadow_mode=center"]),
    # no shadow caster: the additive rung's fixed lit sum, the over rung's cache of F alone
    "smoke_only_additive": ("gl_smoke_only.toml", []),
    "smoke_only_over": ("gl_smoke_only.toml", ["smoke.blend=over",
                                               "render.shadow_mode=center"]),
}


@pytest.mark.gl
@pytest.mark.parametrize("name", list(PARITY))
def test_parity_per_buffer(gl, name):
    path, ov = PARITY[name]
    scene = jsmoke.load_scene(SCENES / path, ov + ON + GAIN)
    prep = jsmoke.prepare(scene)
    res = gl.render_scene(scene, mesh=prep.mesh)
    jx = jax_buffers(scene, prep)
    off = jax_buffers(jsmoke.load_scene(SCENES / path, ov + GAIN))
    assert np.abs(off["smoke"] - jx["smoke"]).max() > 0.02       # the falloff shows
    if prep.cfg.has_mesh:
        assert np.abs(off["mesh"] - jx["mesh"]).max() > 0.02
    for k in range(prep.count):
        check_rung_buffers(name, prep, res, jx, k)


# --- gradients ----------------------------------------------------------------------------------

GRAD_SCENE = SCENES / "fit_softness.toml"
GRAD_SMALL = ["render.width=32", "render.height=32", "smoke.per_slot=12",
              "render.splat_bound=16", "light.shadow_map_size=32"] + ON + GAIN
GRAD_CASES = {
    "additive_pixel": [],
    "additive_pixel_uncached": ["render.fragment_cache_mb=0"],
    "additive_center": ["render.shadow_mode=center"],
    "over_pixel": ["smoke.blend=over", "params.density=0.2"],
    "over_center": ["smoke.blend=over", "params.density=0.2", "render.shadow_mode=center"],
}


@pytest.mark.parametrize("case", list(GRAD_CASES))
def test_gradient_density_softness_lit_gain(x64, case):
    scene = jsmoke.load_scene(GRAD_SCENE, GRAD_SMALL + GRAD_CASES[case])
    prep = prepare_float32(scene)
    assert prep.cfg.cached == ("uncached" not in case) and prep.cfg.falloff != "none"
    fr, cfg = as_float64(prep.frame(0)), prep.cfg
    check_frame_gradient(scene, fr, cfg, ("density", "softness", "lit_gain"), 11)


# --- a fit from GL targets --------------------------------------------------------------------

FIT = ["smoke.blend=over", "params.density=0.2", "params.lit_gain=0.4"] + ON
# every fitted parameter 50% off, alternately high and low (as test_fit's STARTS)
FIT_STARTS = (1.5, 0.5, 1.5, 0.5, 1.5, 0.5, 1.5)


@pytest.mark.gl
def test_fit_gl_targets_over_falloff(gl):
    scene = jsmoke.load_scene(GRAD_SCENE, FIT)
    prep = jsmoke.prepare(scene)
    names = default_names(prep.cfg)
    assert "lit_gain" in names and prep.cfg.falloff == "inverse_square"
    truth = scene.param_values()
    targets = np.asarray(gl.render_scene(scene, truth, mesh=prep.mesh).frames, np.float32)
    assert float(_over.transmittance(Params.from_scene(scene), prep.frame(0)).min()) < 0.3
    init = perturbed(truth, names, FIT_STARTS)
    res = fit(prep, targets, names, init, truth, max_steps=MAX_STEPS)
    assert not res.identifiability["unidentifiable"]
    assert_recovered(res, GL_RTOL, names)


def test_render_jit_with_falloff_has_no_nan():
    scene = jsmoke.load_scene(SCENES / "gl_box_sphere.toml", ON)
    prep = jsmoke.prepare(scene)
    img = np.asarray(render_jit(Params.from_scene(scene), prep.frame(0), prep.cfg))
    # finite only (a dropped DIST2_FLOOR passes here: no point of this scene is on the light;
    # test_floor_keeps_a_point_on_the_light_finite pins the floor, the tests above the values)
    assert np.all(np.isfinite(img))
