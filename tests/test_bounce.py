"""`[smoke] bounce` and the bounce gain (MODEL.md 8.7): the surfaces' light scattered by the
smoke, both back ends.

- the blur is scipy's Gaussian filter (reflected edges) where their taps agree, also where
  the taps fold over the image more than once;
- the scene key, its default and its one-line errors; the bounce gain fitted by default only
  where the term is drawn;
- off (the default) the frame is today's bit for bit, whatever the bounce gain; on with a
  gain of 0 as well; the term itself is b rho_s (1 - T) G * M, by hand in float64;
- JAX-GL parity per buffer and of the term alone;
- float64 central differences vs jax.jacfwd vs jax.grad in density and the bounce gain;
- a fit from GL targets that recovers density and the bounce gain;
- (the frame loop's frames with the term are its prepared frames: tests/test_loop.py).

GL tests skip with the reason when no OpenGL context can be made, except under CI=true.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from test_fit import GL_RTOL, MAX_STEPS, assert_recovered
from test_gradients import as_float64, check_frame_gradient, prepare_float32
from test_over import check_rung_buffers

import jsmoke
from jsmoke import _bounce, _over
from jsmoke._compare import jax_buffers
from jsmoke._fit import default_names, fit
from jsmoke._params import PARAM_NAMES, Params, perturbed
from jsmoke._render import render_jit
from jsmoke._scene import SceneError

SCENES = Path(__file__).resolve().parent / "scenes"
OVER = SCENES / "over_box_sphere.toml"
# not square, so that an axis or the image's height taken for another shows
ON = ["smoke.bounce=0.1", "params.bounce_gain=0.8", "render.width=80", "render.height=48"]


@pytest.mark.parametrize("sigma, shape", [(2.0, (20, 17)), (6.4, (20, 17)), (5.0, (7, 9))])
def test_blur_is_the_gaussian_filter_with_reflected_edges(sigma, shape):
    from scipy.ndimage import gaussian_filter
    img = np.random.default_rng(3).random(shape + (3,)).astype(np.float32)
    want = np.stack([gaussian_filter(img[..., c].astype(np.float64), sigma, mode="reflect",
                                     radius=int(np.ceil(3 * sigma))) for c in range(3)], -1)
    got = np.asarray(_bounce.blur(jnp.asarray(img), sigma))
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)
    assert np.allclose(_bounce.blur_matrix(shape[0], sigma).sum(1), 1.0, atol=1e-6)


def test_key_defaults_errors_and_fitted_names():
    scene = jsmoke.load_scene(OVER)
    assert scene.smoke.bounce == 0.0 and PARAM_NAMES[-1] == "bounce_gain"
    assert PARAM_NAMES.index("lit_gain") == 6
    assert "bounce_gain" not in default_names(jsmoke.prepare(scene).cfg)
    on = jsmoke.prepare(jsmoke.load_scene(OVER, ON))
    assert on.cfg.bounce_px == pytest.approx(0.1 * 48) and on.cfg.width == 80
    assert "bounce_gain" in default_names(on.cfg)
    # over the background alone the term has the smoke ambient's shape: not fitted there
    bare = jsmoke.prepare(jsmoke.load_scene(SCENES / "gl_smoke_only.toml",
                                            ["smoke.blend=over", *ON]))
    assert bare.cfg.bounce_px > 0 and not bare.cfg.has_mesh
    assert "bounce_gain" not in default_names(bare.cfg)
    for ov, needle in (([*ON, "smoke.blend=additive"], 'needs smoke.blend = "over"'),
                       ([*ON, "smoke.blend=wboit"], 'needs smoke.blend = "over"'),
                       (["smoke.bounce=-0.1"], ">= 0"), (["smoke.bounce=1.5"], "<= 1"),
                       (["params.bounce_gain=-1"], ">= 0")):
        with pytest.raises(SceneError) as e:
            jsmoke.load_scene(OVER, ov)
        msg = str(e.value)
        assert "\n" not in msg and needle in msg, msg
    # left out, Params.make draws no bounce light
    seven = {k: v for k, v in scene.param_values().items() if k != "bounce_gain"}
    assert float(Params.make(**seven).bounce_gain) == 0.0


def test_off_is_todays_frame_and_the_term_by_hand():
    scene = jsmoke.load_scene(OVER, ON[2:])
    prep = jsmoke.prepare(scene)
    fr = prep.frame(0)
    base = np.asarray(render_jit(Params.from_scene(scene), fr, prep.cfg))
    # off: the bounce gain changes nothing, bit for bit
    other = Params.make(**{**scene.param_values(), "bounce_gain": 2.0})
    assert np.array_equal(np.asarray(render_jit(other, fr, prep.cfg)), base)
    scene_on = jsmoke.load_scene(OVER, ON)
    on = jsmoke.prepare(scene_on)
    fon = on.frame(0)
    p_on = Params.from_scene(scene_on)
    # on, gain 0: the term is exactly 0, the frame today's
    zero = np.asarray(render_jit(p_on._replace(bounce_gain=jnp.float32(0.0)), fon, on.cfg))
    assert np.array_equal(zero, base)
    # the term: b rho_s (1 - T) G * M, the blur by scipy's filter in float64
    from scipy.ndimage import gaussian_filter

    from jsmoke._shading import mesh_color
    p = p_on
    mesh = np.asarray(mesh_color(fon.mesh, p.scao_ambient, p.scao_gain, p.scao_ridge,
                                 p.density), np.float64)
    t = np.asarray(_over.transmittance(p, fon), np.float64)
    sigma = on.cfg.bounce_px
    blurred = np.stack([gaussian_filter(mesh[..., c], sigma, mode="reflect",
                                        radius=int(np.ceil(3 * sigma))) for c in range(3)], -1)
    want = 0.8 * (1 - t)[..., None] * np.asarray(scene_on.smoke.albedo) * blurred
    got = np.asarray(render_jit(p, fon, on.cfg), np.float64) - base
    assert np.abs(want).max() > 0.05 and (1 - t).max() > 0.5          # the term shows
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-5 * np.abs(want).max() + 1e-6)


# the edges: a bright background beside the floor's dark far edge at the image's top, and a
# blur wider than the image is high (its taps fold over it twice)
EDGES = ["render.background=[2.0, 0.2, 1.0]", "camera.eye=[1.8, 0.9, 3.2]",
         "smoke.bounce=1.0"]


@pytest.mark.gl
@pytest.mark.parametrize("ov", [[], ["render.shadow_mode=center", "smoke.shadows=opacity"],
                                EDGES], ids=["pixel", "center_opacity", "edges"])
def test_parity_per_buffer_and_of_the_term(gl, ov):
    scene = jsmoke.load_scene(OVER, ON + ov)
    prep = jsmoke.prepare(scene)
    res = gl.render_scene(scene, mesh=prep.mesh)
    jx = jax_buffers(scene, prep)
    off = jsmoke.load_scene(OVER, ON[2:] + [o for o in ov if "bounce" not in o])
    res0 = gl.render_scene(off, mesh=prep.mesh)
    jx0 = jax_buffers(off)
    term_jax, term_gl = jx["frames"] - jx0["frames"], res.frames - res0.frames
    assert np.abs(term_jax).max() > 0.05                                  # the term shows
    np.testing.assert_allclose(term_gl, term_jax, rtol=0, atol=1e-4 * np.abs(term_jax).max())
    for k in range(prep.count):
        check_rung_buffers("bounce", prep, res, jx, k)


def test_gradient_density_bounce_gain(x64):
    scene = jsmoke.load_scene(OVER, ON + ["render.width=32", "render.height=24",
                                          "smoke.per_slot=12"])
    prep = prepare_float32(scene)
    fr = as_float64(prep.frame(0))
    check_frame_gradient(scene, fr, prep.cfg, ("density", "bounce_gain", "scao_ambient"), 5)


@pytest.mark.gl
def test_fit_gl_targets_recovers_density_and_bounce_gain(gl):
    scene = jsmoke.load_scene(OVER, ON)
    res = gl.render_scene(scene)
    prep = jsmoke.prepare(scene, mesh=None)
    names = ("density", "smoke_ambient", "bounce_gain")
    truth = scene.param_values()
    start = perturbed(truth, names, (1.3, 0.8, 1.4))
    out = fit(prep, jnp.asarray(res.frames), names, start, truth, max_steps=MAX_STEPS)
    assert_recovered(out, GL_RTOL, names)

