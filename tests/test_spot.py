"""The light's spot cone, `[light] spot_cutoff_deg` / `spot_beam_deg` (MODEL.md 8.2), both
back ends and the physically based export.

- cone(x) at hand-placed points (inside the beam, a third of the way into the ramp, two
  thirds, past the cutoff, behind the light), from numpy and math alone: a ramp in cos
  theta instead of theta, or beam and cutoff swapped, fails it;
- JAX-GL parity per buffer with a cone that cuts across the scene (part of the frame in
  the beam, part dark): both shadow modes, the additive, over and wboit blends, opacity
  shadow maps, an orbiting light, at the bars of test_falloff.py;
- without the keys the frame is today's, bit for bit;
- the scene keys' defaults and their one-line errors;
- the Mitsuba export: a `spot` emitter with the scene's angles, axis and intensity (in a
  subprocess, as tests/test_reference.py runs Mitsuba).

GL and Mitsuba tests skip with the reason where they cannot run, except under CI=true.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_over import check_rung_buffers

import jsmoke
from jsmoke import _loop, _opacity, _over, _prepare, _render, _wboit
from jsmoke._compare import jax_buffers
from jsmoke._falloff import LightFactor, falloff, target_of
from jsmoke._params import Params
from jsmoke._render import render_jit
from jsmoke._scene import SceneError

SCENES = Path(__file__).resolve().parent / "scenes"
ROOT = Path(__file__).resolve().parent.parent
IN_CI = os.environ.get("CI", "").lower() == "true"
SMALL = ["render.width=40", "render.height=40"]
CONE = ["light.spot_cutoff_deg=18", "light.spot_beam_deg=8"]
FALL = ["light.falloff=inverse_square"]


def factor_of(light) -> LightFactor | None:
    """The LightFactor the frame forms for LightSettings `light` (as render_config keeps it)."""
    return target_of(SimpleNamespace(
        light_target=tuple(light.target) if light.forms_factor else None,
        falloff=light.falloff, spot=light.spot_angles()))


# --- cone(x) by hand ---------------------------------------------------------------------------

P_L = np.array([0.4, 2.0, -0.3])
TARGET = np.array([-0.2, 0.3, 0.5])


def at_angle(theta_deg: float, dist: float, roll_deg: float) -> np.ndarray:
    """The point at angle theta from the axis P_L -> TARGET, distance `dist` from P_L,
    rolled by `roll_deg` about the axis (float64, independent of jsmoke)."""
    a = (TARGET - P_L) / np.linalg.norm(TARGET - P_L)
    u = np.cross(a, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    t, r = math.radians(theta_deg), math.radians(roll_deg)
    side = math.cos(r) * u + math.sin(r) * v
    return P_L + dist * (math.cos(t) * a + math.sin(t) * side)


CUTOFF, BEAM = 30.0, 12.0
# theta (degrees), distance, roll -> cone by Mitsuba's profile, linear in theta
HAND = [
    (0.0, 1.3, 0.0, 1.0),                          # on the axis
    (7.0, 2.1, 40.0, 1.0),                         # inside the beam
    (BEAM + (CUTOFF - BEAM) / 3, 0.9, 110.0, 2 / 3),   # a third of the way into the ramp
    (BEAM + 2 * (CUTOFF - BEAM) / 3, 1.7, 250.0, 1 / 3),
    (CUTOFF + 2.0, 1.1, 300.0, 0.0),               # just past the cutoff
    (120.0, 0.8, 10.0, 0.0),                       # behind the light's plane
]


def test_cone_hand_computed():
    x = np.stack([at_angle(t, d, r) for t, d, r, _ in HAND])
    want = np.array([c for *_, c in HAND])
    # the numbers the wrong formulas give, so that the test can tell them apart
    cos = np.cos(np.radians([t for t, *_ in HAND]))
    cb, cc = math.cos(math.radians(BEAM)), math.cos(math.radians(CUTOFF))
    in_cos = np.clip((cos - cc) / (cb - cc), 0.0, 1.0)
    assert abs(in_cos[2] - want[2]) > 0.05 and abs(in_cos[3] - want[3]) > 0.05
    d2 = np.sum((TARGET - P_L) ** 2) / np.sum((x - P_L) ** 2, -1)
    for falloff_key, dist in (("none", np.ones(len(HAND))), ("inverse_square", d2)):
        scene = jsmoke.Scene.from_dict({
            "light": {"position": P_L.tolist(), "target": TARGET.tolist(),
                      "falloff": falloff_key, "spot_cutoff_deg": CUTOFF,
                      "spot_beam_deg": BEAM},
            "mesh": [{"primitive": "plane"}], "smoke": False})
        lf = factor_of(scene.light)
        assert lf.inverse_square == (falloff_key == "inverse_square") and lf.cone is not None
        got = np.asarray(falloff(jnp.asarray(x, jnp.float32), jnp.asarray(P_L, jnp.float32),
                                 lf), np.float64)
        np.testing.assert_allclose(got, want * dist, rtol=2e-5, atol=1e-5,
                                   err_msg=f"falloff = {falloff_key}")


def test_cone_default_beam_and_gradient():
    """The beam defaults to 3/4 of the cutoff (Mitsuba's); F's gradient in x stays finite on
    the axis and past the cutoff, where acos's derivative is infinite."""
    scene = jsmoke.Scene.from_dict({
        "light": {"position": P_L.tolist(), "target": TARGET.tolist(), "spot_cutoff_deg": 20.0},
        "mesh": [{"primitive": "plane"}], "smoke": False})
    assert scene.light.spot_beam_deg is None and scene.light.spot_angles() == (20.0, 15.0)
    lf = factor_of(scene.light)
    x = np.stack([at_angle(t, 1.0, 0.0) for t in (0.0, 16.0, 17.5, 25.0)])
    got = np.asarray(falloff(jnp.asarray(x, jnp.float32), jnp.asarray(P_L, jnp.float32), lf))
    np.testing.assert_allclose(got, [1.0, 0.8, 0.5, 0.0], atol=2e-5)
    g = jax.jacfwd(lambda q: falloff(q, jnp.asarray(P_L, jnp.float32), lf))(
        jnp.asarray(x, jnp.float32))
    assert np.all(np.isfinite(np.asarray(g)))


# --- the scene keys ----------------------------------------------------------------------------

def test_keys_defaults_and_errors():
    scene = jsmoke.load_scene(SCENES / "gl_box_sphere.toml")
    assert scene.light.spot_cutoff_deg is None and scene.light.spot_angles() is None
    assert not scene.light.forms_factor and factor_of(scene.light) is None
    on = jsmoke.load_scene(SCENES / "gl_box_sphere.toml", CONE)
    assert on.light.forms_factor and on.light.spot_angles() == (18.0, 8.0)
    assert jsmoke.Scene.from_dict(on.to_dict(), name=on.path) == on
    equal = jsmoke.load_scene(SCENES / "gl_box_sphere.toml",
                              ["light.spot_cutoff_deg=10", "light.spot_beam_deg=10"])
    assert equal.light.spot_angles() == (10.0, 10.0)     # no ramp: Mitsuba allows it
    for sets, needle in (
            (["light.spot_cutoff_deg=0"], "light.spot_cutoff_deg: must be > 0"),
            (["light.spot_cutoff_deg=-5"], "light.spot_cutoff_deg: must be > 0"),
            (["light.spot_cutoff_deg=180"], "light.spot_cutoff_deg: must be < 180"),
            (["light.spot_cutoff_deg=wide"], "light.spot_cutoff_deg: expected a number"),
            (["light.spot_cutoff_deg=20", "light.spot_beam_deg=0"],
             "light.spot_beam_deg: must be > 0"),
            (["light.spot_cutoff_deg=20", "light.spot_beam_deg=25"],
             "light.spot_beam_deg: must be <= spot_cutoff_deg (20.0)"),
            (["light.spot_beam_deg=10"], "light.spot_beam_deg: needs spot_cutoff_deg"),
            (["light.spot_cutoff_deg=20", "light.position=[0.3,0.5,-0.3]"],
             "light.target: equals position")):
        with pytest.raises(SceneError) as e:
            jsmoke.load_scene(SCENES / "gl_box_sphere.toml", sets)
        msg = str(e.value)
        assert "\n" not in msg and needle in msg, (sets, msg)


# --- without the keys: today's frame -------------------------------------------------------------

def _today_target_of(cfg):
    """target_of as it was before the cone: the light's bare target array, or None."""
    return None if cfg.falloff == "none" else jnp.asarray(cfg.light_target, jnp.float32)


@pytest.mark.parametrize("name, sets", [
    ("additive_falloff", FALL + ["render.shadow_mode=pixel"]),
    ("over_falloff", FALL + ["smoke.blend=over", "render.shadow_mode=center"]),
    ("additive_off", ["render.shadow_mode=pixel"]),
])
def test_no_cone_is_todays_frame_bit_for_bit(monkeypatch, name, sets):
    """Without the keys nothing of the cone is formed, and the frame equals, bit for bit,
    the one the pre-cone code path gives (the bare target array through every stage)."""
    scene = jsmoke.load_scene(SCENES / "gl_box_sphere.toml", SMALL + sets)
    prep = jsmoke.prepare(scene)
    assert prep.cfg.spot is None
    assert (prep.cfg.light_target is None) == (scene.light.falloff == "none")
    lf = target_of(prep.cfg)
    assert lf is None or (lf.cone is None and lf.inverse_square)
    p = Params.from_scene(scene)
    now = np.asarray(render_jit(p, prep.frame(0), prep.cfg))
    for mod in (_loop, _opacity, _over, _prepare, _render, _wboit):
        monkeypatch.setattr(mod, "target_of", _today_target_of)
    # a patched function is not in a stored program's key: compile afresh
    monkeypatch.setenv("JSMOKE_STORED_EXECUTABLES", "off")
    jax.clear_caches()     # render_jit keys on cfg alone: trace it again with the old path
    try:
        old = jsmoke.prepare(scene)
        then = np.asarray(render_jit(p, old.frame(0), old.cfg))
    finally:
        monkeypatch.undo()
        jax.clear_caches()
    assert np.abs(now).max() > 0.05
    np.testing.assert_array_equal(now, then)


# --- parity ---------------------------------------------------------------------------------------

# scene, overrides (a cone that cuts across each: some of the frame in the beam, some dark)
PARITY = {
    "additive_pixel_cone": ("gl_box_sphere.toml", ["render.shadow_mode=pixel"] + CONE),
    "over_center_cone_falloff": ("over_box_sphere.toml",
                                 ["render.shadow_mode=center"] + CONE + FALL),
    # no shadow caster: the additive rung's fixed lit sum of F alone
    "smoke_only_additive_cone": ("gl_smoke_only.toml",
                                 ["light.spot_cutoff_deg=12", "light.spot_beam_deg=5"]),
    # the smoke's own shadow (opacity maps) and weighted blended OIT carry F as well
    "opacity_pixel_cone_falloff": ("opacity_box_sphere.toml",
                                   ["render.shadow_mode=pixel"] + CONE + FALL),
    "wboit_smoke_only_cone": ("gl_smoke_only.toml", ["smoke.blend=wboit",
                                                     "light.spot_cutoff_deg=12",
                                                     "light.spot_beam_deg=5"]),
    # the axis follows the orbiting light, target fixed
    "orbit_cone_falloff": ("gl_orbit_torus.toml",
                           ["light.spot_cutoff_deg=25", "light.spot_beam_deg=10"] + FALL),
}


def _cut_across(on, off, what):
    """The cone darkens part of the image (`on` vs `off` [H, W, 3], the same scene without
    it) and leaves another, lit part as it was: it cuts across."""
    changed = np.abs(on - off).max(-1) > 0.02
    kept = (np.abs(on - off).max(-1) < 1e-6) & (off.max(-1) > 0.02)
    assert changed.mean() > 0.01 and kept.sum() > 4, \
        f"{what}: changed {changed.mean():.3f}, kept lit {kept.sum()} px"
    assert np.all(on <= off + 1e-5), f"{what}: the cone brightened a pixel"


@pytest.mark.gl
@pytest.mark.parametrize("name", list(PARITY))
def test_parity_per_buffer(gl, name):
    path, ov = PARITY[name]
    scene = jsmoke.load_scene(SCENES / path, SMALL + ov)
    prep = jsmoke.prepare(scene)
    assert prep.cfg.spot == scene.light.spot_angles() and prep.cfg.light_target is not None
    res = gl.render_scene(scene, mesh=prep.mesh)
    jx = jax_buffers(scene, prep)
    no_cone = [s for s in ov if not s.startswith("light.spot_")]
    off = jax_buffers(jsmoke.load_scene(SCENES / path, SMALL + no_cone))
    for k in range(prep.count):
        buf = "mesh" if prep.cfg.has_mesh else "smoke"
        _cut_across(jx[buf][k], off[buf][k], f"{name} {buf} {k}")
        check_rung_buffers(name, prep, res, jx, k)
    # the smoke is lit in part: the cone reaches it (not only the floor)
    assert np.abs(jx["smoke"] - off["smoke"]).max() > 0.01


# --- the Mitsuba export -----------------------------------------------------------------------

_EXPORT = r"""
import json, sys
import numpy as np
from jsmoke import _reference as ref
from jsmoke._scene import Scene, load_scene
try:
    mi = ref.mitsuba()
except ref.ReferenceError as e:
    print(json.dumps({"missing": str(e)})); sys.exit(0)
sets = json.loads(sys.argv[2])
scene = load_scene(sys.argv[1], sets)
d = scene.to_dict(); d["smoke"] = False        # the emitter alone: no medium to voxelise
scene = Scene.from_dict(d, name=scene.path)
ex = ref.export(scene, max_depth=2)
light = ex.scene["light"]
m = np.array(light["to_world"].matrix, np.float64) if "to_world" in light else np.eye(4)
loaded = mi.load_dict(ex.scene)
img = np.array(mi.render(loaded, spp=16), np.float64)
print(json.dumps({
    "type": light["type"], "cutoff": light.get("cutoff_angle"), "beam": light.get("beam_width"),
    "intensity": light["intensity"]["value"], "origin": m[:3, 3].tolist(),
    "axis": m[:3, 2].tolist(), "emitters": [str(e).split("[")[0] for e in loaded.emitters()],
    "notes": ex.notes, "image": img.mean(-1).tolist()}))
"""


def _export(sets):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    p = subprocess.run([sys.executable, "-c", _EXPORT, str(SCENES / "reference_plane.toml"),
                        json.dumps(sets)], capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    if "missing" in out:
        (pytest.fail if IN_CI else pytest.skip)(f"Mitsuba cannot run: {out['missing']}")
    return out


def test_mitsuba_export_is_a_spot_light():
    """A cone exports Mitsuba's `spot` at the light, looking at its target, with the scene's
    angles and the point light's intensity pi I_L d0^2 (the target is on the axis, where
    the profile is 1); its 16 x 16 render is dark past the cutoff and lit in the beam."""
    sets = ["render.width=16", "render.height=16", "light.spot_cutoff_deg=20",
            "light.spot_beam_deg=9"]
    out = _export(sets)
    scene = jsmoke.load_scene(SCENES / "reference_plane.toml", sets)
    li = scene.light
    p_l, tg = np.asarray(li.position), np.asarray(li.target)
    d0 = np.linalg.norm(tg - p_l)
    assert out["type"] == "spot" and out["emitters"][0] == "SpotLight"
    assert (out["cutoff"], out["beam"]) == (20.0, 9.0)
    np.testing.assert_allclose(out["intensity"], math.pi * d0 * d0 * np.asarray(li.intensity),
                               rtol=1e-12)
    np.testing.assert_allclose(out["origin"], p_l, atol=1e-6)
    np.testing.assert_allclose(out["axis"], (tg - p_l) / d0, atol=1e-6)
    # falloff = "none" here: Mitsuba's spot falls off as 1/d^2 regardless, and says so
    assert any("spot light falls off as 1/d^2" in n for n in out["notes"]), out["notes"]
    # the render: each pixel centre's point on the plane z = -0.5, its angle from the axis
    from jsmoke._camera import pixel_rays
    from jsmoke._setup import camera_view
    view = camera_view(scene)
    rays = np.asarray(pixel_rays(view, 16, 16), np.float64)
    eye = np.asarray(view.eye, np.float64)
    x = eye + rays * ((-0.5 - eye[2]) / rays[..., 2])[..., None]
    d = x - p_l
    theta = np.degrees(np.arccos(d @ (tg - p_l) / (np.linalg.norm(d, axis=-1) * d0)))
    img = np.asarray(out["image"])
    dark, lit = theta > 20.0 + 4.0, theta < 9.0 - 3.0    # a margin of a pixel's footprint
    assert dark.sum() > 20 and lit.sum() > 4
    assert img[dark].max() == 0.0 and img[lit].min() > 0.0


def test_mitsuba_export_without_a_cone_is_a_point_light():
    out_sets = ["render.width=16", "render.height=16", "light.falloff=inverse_square"]
    out = _export(out_sets)
    assert out["type"] == "point" and out["emitters"][0] == "PointLight"
    assert not any("falls off" in n for n in out["notes"])
