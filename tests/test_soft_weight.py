"""`[render] soft_weight = "one_sided"` (MODEL.md 8.5): the external shadow's weight, fully
lit in front of the first occluder and soft only into its shadow, in both back ends.

- the formula on hand-made taps (a fragment in front of the occluder is lit exactly 1; one
  behind it gets 2 sigma(m / s)), against the centred sigmoid;
- JAX-GL parity per buffer, both shadow modes, both blends, cached and uncached;
- float64 central differences vs jacfwd vs grad in softness and density, in each cache path
  (margins are stored clamped and tap weights doubled, so the caches' own derivative code
  must give the one-sided derivative);
- the default ("centred") keeps the thesis's frame.

GL tests skip with the reason when no OpenGL context can be made, except under CI=true.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from test_gradients import (
    as_float64,
    check_frame_gradient,
    prepare_float32,
)

import jsmoke
from jsmoke._compare import FINAL_FRAME, MESH_SHADING, SMOKE_LAYER, TRANSMITTANCE, jax_buffers
from jsmoke._scene import SceneError
from jsmoke._shadow import Taps, soft_lit
from jsmoke.gl import gl_available

SCENES = Path(__file__).resolve().parent / "scenes"
GL_OK, GL_WHY = gl_available()
IN_CI = os.environ.get("CI", "").lower() == "true"
ONE = ["render.soft_weight=one_sided"]


def _taps(z, depths, w=(0.1, 0.2, 0.3, 0.4)):
    return Taps(jnp.asarray([w], jnp.float64), jnp.asarray([depths], jnp.float64),
                jnp.asarray([z], jnp.float64), jnp.asarray([True]))


def test_formula_on_hand_made_taps(x64):
    s, bias = 0.5, 0.05
    sig = lambda x: 1.0 / (1.0 + np.exp(-x))
    w = np.array([0.1, 0.2, 0.3, 0.4])
    # in front of every tap's occluder (margin > 0): one-sided lit is exactly 1, the
    # centred sigmoid is not
    front = _taps(1.0, [1.2, 1.3, 1.5, 2.0])
    assert float(soft_lit(front, bias, s, one_sided=True)[0]) == 1.0
    m = np.array([1.2, 1.3, 1.5, 2.0]) + bias - 1.0
    assert float(soft_lit(front, bias, s)[0]) == pytest.approx(np.dot(w, sig(m / s)))
    assert np.dot(w, sig(m / s)) < 0.8
    # behind two taps, in front of two: 2 sigma(min(m, 0) / s) tap by tap
    mixed = _taps(1.4, [1.0, 1.2, 1.5, 2.0])
    m = np.array([1.0, 1.2, 1.5, 2.0]) + bias - 1.4
    want = np.dot(w, 2.0 * sig(np.minimum(m, 0.0) / s))
    assert float(soft_lit(mixed, bias, s, one_sided=True)[0]) == pytest.approx(want, rel=1e-12)
    # continuous at the occluder: margin 0 gives 1 from both sides
    at = _taps(1.0 + bias, [1.0] * 4)
    assert float(soft_lit(at, bias, s, one_sided=True)[0]) == pytest.approx(1.0, abs=1e-12)
    # and into the shadow it tends to the hard test's 0
    deep = _taps(9.0, [1.0] * 4)
    assert float(soft_lit(deep, bias, s, one_sided=True)[0]) < 1e-6


def test_key_default_and_error():
    scene = jsmoke.load_scene(SCENES / "gl_box_sphere.toml")
    assert scene.render.soft_weight == "centred"
    with pytest.raises(SceneError) as e:
        jsmoke.load_scene(SCENES / "gl_box_sphere.toml", ["render.soft_weight=two_sided"])
    assert "render.soft_weight" in str(e.value) and "one_sided" in str(e.value)


def test_one_sided_lights_smoke_in_front_of_receivers():
    # the default scene's smoke stands in front of the wall and floor: with the centred
    # weight it is partly shadowed by them; one-sided, only the figure's shadow darkens it
    small = ["render.width=48", "render.height=48", "smoke.per_slot=32"]
    path = Path(jsmoke.__file__).resolve().parent.parent / "data" / "scenes" / "default.toml"
    cen = jax_buffers(jsmoke.load_scene(path, small))["smoke"][0]
    one = jax_buffers(jsmoke.load_scene(path, small + ONE))["smoke"][0]
    assert np.all(one >= cen - 1e-6)          # never darker: 2 sigma(min(m,0)) >= sigma(m)
    assert (one - cen).max() > 0.01


PARITY = {
    "additive_pixel": ("gl_box_sphere.toml", ["render.shadow_mode=pixel"]),
    "additive_pixel_uncached": ("gl_box_sphere.toml", ["render.shadow_mode=pixel",
                                                       "render.fragment_cache_mb=0"]),
    "additive_center": ("gl_box_sphere.toml", ["render.shadow_mode=center"]),
    "over_pixel": ("over_box_sphere.toml", []),
    "over_center": ("over_box_sphere.toml", ["render.shadow_mode=center"]),
}


@pytest.mark.gl
@pytest.mark.parametrize("name", list(PARITY))
def test_parity_per_buffer(gl, name):
    path, ov = PARITY[name]
    # a wide soft weight, so that the centred sigmoid's shadow in front of the receivers
    # (what one-sided removes) is large
    ov = ov + ["params.softness=1.0"]
    scene = jsmoke.load_scene(SCENES / path, ov + ONE)
    prep = jsmoke.prepare(scene)
    assert prep.cfg.cached == ("uncached" not in name)
    res = gl.render_scene(scene, mesh=prep.mesh)
    jx = jax_buffers(scene, prep)
    off = jax_buffers(jsmoke.load_scene(SCENES / path, ov))
    assert np.abs(off["smoke"] - jx["smoke"]).max() > 5e-3      # the weight changed
    bars = [("smoke", SMOKE_LAYER), ("mesh", MESH_SHADING), ("frames", FINAL_FRAME)]
    if prep.cfg.blend == "over":
        bars.append(("transmittance", TRANSMITTANCE))
    for k in range(prep.count):
        for buf, bar in bars:
            missed = bar.failures(getattr(res, buf)[k], jx[buf][k])
            assert not missed, f"{name} {buf} {k}: {missed}"


GRAD_SCENE = SCENES / "fit_softness.toml"
GRAD_SMALL = ["render.width=32", "render.height=32", "smoke.per_slot=12",
              "render.splat_bound=16", "light.shadow_map_size=32"] + ONE
GRAD_CASES = {
    "additive_pixel": [],
    "additive_pixel_uncached": ["render.fragment_cache_mb=0"],
    "additive_center": ["render.shadow_mode=center"],
    "over_pixel": ["smoke.blend=over", "params.density=0.2"],
    "over_center": ["smoke.blend=over", "params.density=0.2", "render.shadow_mode=center"],
}


@pytest.mark.parametrize("case", list(GRAD_CASES))
def test_gradient_density_softness(x64, case):
    scene = jsmoke.load_scene(GRAD_SCENE, GRAD_SMALL + GRAD_CASES[case])
    prep = prepare_float32(scene)
    assert prep.cfg.cached == ("uncached" not in case)
    fr, cfg = as_float64(prep.frame(0)), prep.cfg
    check_frame_gradient(scene, fr, cfg, ("density", "softness"), 5)
