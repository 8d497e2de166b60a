"""`[smoke] shadows = "opacity"` (MODEL.md 8.4, beyond the thesis): opacity shadow maps, the
smoke shadowing itself and the meshes, both back ends.

- the scene keys (one-line errors) and shadows = "none" building nothing;
- hand-computed layers, O inside the smoke and the shadow on a wall, from an independent
  float64 reference written from the text (a loop over texels and particles), for uniform
  and deep maps (each texel's layers from its own nearest smoke);
- JAX-GL parity per buffer (opacity layers and their start depths, mesh shading, smoke
  layer, frame) on two scenes, both blends, both shadow modes, uniform and deep maps, at the
  existing parity bars;
- float64 central differences vs jax.jacfwd vs jax.grad with the shadows on;
- a fit that recovers the parameters from GL targets.

GL tests skip with the reason when no OpenGL context can be made, except under CI=true.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
import reference_formulas as ref
from test_fit import DRAWN, GL_RTOL, STARTS, assert_recovered
from test_gradients import (
    as_float64,
    check_frame_gradient,
    prepare_float32,
)

import jsmoke
from jsmoke import _opacity
from jsmoke._compare import (
    FINAL_FRAME,
    MESH_SHADING,
    OPACITY_MAP,
    OPACITY_START,
    SMOKE_LAYER,
    compare,
    jax_buffers,
)
from jsmoke._fit import fit
from jsmoke._params import PARAM_NAMES, Params, perturbed
from jsmoke._render import render_jit
from jsmoke._scene import SceneError
from jsmoke.gl import gl_available

SCENES = Path(__file__).resolve().parent / "scenes"
GL_OK, GL_WHY = gl_available()
IN_CI = os.environ.get("CI", "").lower() == "true"
PLANE = SCENES / "opacity_plane.toml"


# --- the scene keys ------------------------------------------------------------------------------

@pytest.mark.parametrize("override, key", [
    ("smoke.shadows=deep", "smoke.shadows"), ("smoke.opacity_layers=0", "smoke.opacity_layers"),
    ("smoke.opacity_layers=33", "smoke.opacity_layers"),
    ("smoke.opacity_layers=2.5", "smoke.opacity_layers"),
    ("smoke.opacity_map_size=0", "smoke.opacity_map_size"),
    ("smoke.opacity_maps=exact", "smoke.opacity_maps")])
def test_bad_keys_are_one_line_errors(override, key):
    with pytest.raises(SceneError) as e:
        jsmoke.load_scene(None, [override])
    msg = str(e.value)
    assert "\n" not in msg and key in msg, msg


def test_none_is_the_default_and_builds_nothing():
    scene = jsmoke.load_scene(SCENES / "gl_box_sphere.toml")
    sm = scene.smoke
    assert (sm.shadows, sm.opacity_layers, sm.opacity_map_size) == ("none", 8, 128)
    prep = jsmoke.prepare(scene)
    assert not prep.cfg.has_opacity and prep.cfg.opacity_buckets == ()
    assert prep.frames.opacity is None and prep.frames.smoke.opacity is None
    assert prep.frames.mesh.direct is None and prep.frames.mesh.opacity is None
    # said or not, "none" is the same frame, to the bit
    said = jsmoke.prepare(jsmoke.load_scene(SCENES / "gl_box_sphere.toml",
                                            ["smoke.shadows=none"]))
    p = Params.from_scene(scene)
    a = np.asarray(render_jit(p, prep.frame(0), prep.cfg))
    b = np.asarray(render_jit(p, said.frame(0), said.cfg))
    assert np.array_equal(a, b)


# --- the reference (float64, from MODEL.md 8.4) ---------------------------------------------

def light_of(scene):
    li = scene.light
    return dict(eye=li.position, target=li.target, up=li.up, fov_deg=li.fov_deg, near=li.near,
                far=li.far)


def reference_layers(scene, pos, rad, fade, wrong=None, deep=False):
    """(O [K, S, S], d_0 [S, S], Delta): every texel centre's ray meets each light-facing
    billboard's plane at the particle's light depth; O_k = sum kappa f w_pk. Uniform maps:
    d_0 = min (z_p - r_p) over the particles, Delta = (max (z_p + r_p) - d_0) / K. deep:
    each texel's d_0 the least z_p - r_p of the particles with kappa f > 0 there (the light's
    far plane where none), Delta the thickest texel's max (z_p + r_p) - d_0, over K.
    wrong="step": a particle counted whole once its centre is in front of d_k (w ignored);
    wrong="centre": deep maps started at the nearest particle centre z_p."""
    sm, light = scene.smoke, light_of(scene)
    size, count = sm.opacity_map_size, sm.opacity_layers
    right, up, fwd = ref.look_at(light["eye"], light["target"], light["up"])
    eye = np.asarray(light["eye"], np.float64)
    z = (np.asarray(pos, np.float64) - eye) @ fwd
    kap = np.zeros((len(pos), size, size))
    for j in range(size):
        for i in range(size):
            d = ref.point_at((i + 0.5) / size, (j + 0.5) / size, 1.0, **{
                k: light[k] for k in ("eye", "target", "up", "fov_deg")}) - eye
            for p in range(len(pos)):
                _, q, _ = ref.billboard_hit(eye, d, pos[p], rad[p], right, up, fwd)
                kap[p, j, i] = ref.kernel(q) * fade[p]
    if deep:
        near = z - (0.0 if wrong == "centre" else rad)
        on = kap > 0
        front = np.where(on, near[:, None, None], np.inf).min(0)
        back = np.where(on, (z + rad)[:, None, None], -np.inf).max(0)
        covered = on.any(0)
        d0 = np.where(covered, front, light["far"])
        step = float(np.max((back - front)[covered])) / count
    else:
        d0 = np.full((size, size), float(np.min(z - rad)))
        step = (float(np.max(z + rad)) - d0[0, 0]) / count
    out = np.zeros((count, size, size))
    for k in range(1, count + 1):
        dk = d0 + k * step                                              # [S, S]
        for p in range(len(pos)):
            w = (z[p] < dk).astype(float) if wrong == "step" else \
                np.clip((dk - (z[p] - rad[p])) / (2 * rad[p]), 0.0, 1.0)
            out[k - 1] += kap[p] * w
    return out, d0, step


def reference_opacity(scene, layers, d0, step, point, wrong=None):
    """O at a world point: at each of the 4 texels around it linear in depth between that
    texel's layers around its light depth (O_0 = 0 at the texel's d_0, O_K beyond d_K),
    then bilinear over the 4; 0 outside the frustum. wrong="nearest": the nearest layer
    instead of the linear interpolation."""
    light = light_of(scene)
    s, t, z = ref.light_coords(point, light["eye"], light["target"], light["up"],
                               light["fov_deg"])
    if not (light["near"] < z < light["far"] and 0 <= s <= 1 and 0 <= t <= 1):
        return 0.0
    count = layers.shape[0]
    cols, rows, w, _ = ref.bilinear_taps(s, t, layers.shape[1])
    full = np.concatenate([np.zeros((1,) + layers.shape[1:]), layers])
    out = 0.0
    for b, i, j in zip(w, cols, rows):
        u = min(max((z - d0[j, i]) / step, 0.0), float(count))
        if wrong == "nearest":
            out += b * full[int(round(u)), j, i]
            continue
        k0 = min(math.floor(u), count - 1)
        out += b * ((1 - (u - k0)) * full[k0, j, i] + (u - k0) * full[k0 + 1, j, i])
    return out


def plane_particles(scene):
    """The two still particles of opacity_plane.toml: at their slots, aged by the warm-up."""
    sm, r = scene.smoke, scene.render
    L = ref.life_steps(sm.lifetime, r.dt)
    pos = np.repeat(ref.slot_positions(sm.center, sm.spacing, *sm.grid), sm.per_slot, axis=0)
    k = np.array([ref.phase(i, sm.per_slot, L) for i in range(len(pos))])
    rad, fade = ref.radius_and_fade(ref.age(k, r.warmup_steps, L, r.dt), sm.radius, sm.growth,
                                    sm.lifetime, sm.fade_in, sm.fade_out)
    return pos, rad, fade


# deep maps: the light moved off the particles' axis, so that from it the farther particle
# shows beside the nearer one and its texels start their layers at its own front
PLANE_DEEP = ["smoke.opacity_maps=deep", "light.position=[-3.0, 1.03, 1.2]"]


@pytest.fixture(scope="module", params=["uniform", "deep"])
def plane(request):
    scene = jsmoke.load_scene(PLANE, PLANE_DEEP if request.param == "deep" else [])
    pos, rad, fade = plane_particles(scene)
    return scene, jsmoke.prepare(scene), (pos, rad, fade), reference_layers(
        scene, pos, rad, fade, deep=request.param == "deep")


def test_reference_scene_exercises_depth_and_share(plane):
    """The wrong rules differ from the model's by far more than the tolerances below at the
    farther particle's centre: the scene tells them apart."""
    scene, _, (pos, rad, fade), (layers, d0, step) = plane
    deep = scene.smoke.opacity_maps == "deep"
    right = reference_opacity(scene, layers, d0, step, pos[1])
    assert 0.1 < right < 0.9 * layers.max()
    nearest = reference_opacity(scene, layers, d0, step, pos[1], wrong="nearest")
    whole = reference_opacity(scene, *reference_layers(scene, pos, rad, fade, "step", deep),
                              pos[1])
    for other in (nearest, whole):
        assert abs(other - right) > 0.02, (other, right)
    if deep:
        # deep layers started at the particle centres: over 100x the by-hand tests'
        # tolerance (atol 2e-6 + rtol 1e-5) away; and the uniform maps' layers, likewise
        centre = reference_layers(scene, pos, rad, fade, "centre", deep)
        other = reference_opacity(scene, *centre, pos[1])
        assert abs(other - right) > 100 * (2e-6 + 1e-5 * right), (other, right)
        uniform = reference_layers(scene, pos, rad, fade)[0]
        assert np.abs(uniform - layers).max() > 100 * (2e-6 + 1e-5 * layers.max())


def test_deep_layers_start_at_each_texels_smoke(plane):
    """Deep maps' d_0 follows the smoke: the nearer particle's front where it covers a
    texel, the farther one's where only it does, the far plane elsewhere."""
    scene, prep, (pos, rad, fade), (layers, d0, step) = plane
    if scene.smoke.opacity_maps == "uniform":
        assert np.ptp(d0) == 0.0
        return
    values = np.unique(d0)
    assert len(values) == 3 and values[-1] == scene.light.far, values


def test_layers_and_opacity_by_hand_jax(plane):
    scene, prep, (pos, rad, fade), (layers, d0, step) = plane
    fr = prep.frame(0)
    assert prep.cfg.has_opacity and not prep.cfg.has_shadow
    np.testing.assert_allclose(np.asarray(fr.opacity.d0), d0, rtol=1e-6)
    np.testing.assert_allclose(float(fr.opacity.step), step, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(fr.opacity.layers), layers, atol=2e-6, rtol=1e-5)
    # O inside the smoke (centre mode: at the particle centres), and S = exp(-density O)
    got = np.asarray(_opacity.opacity_at(fr.light_view, fr.opacity, jnp.asarray(pos,
                                                                              jnp.float32)))
    want = [reference_opacity(scene, layers, d0, step, p) for p in pos]
    np.testing.assert_allclose(got, want, atol=2e-6, rtol=1e-5)


def wall_pixels(prep, n=3):
    """Some wall pixels in the smoke's shadow (O > 0.3) that no smoke covers from the camera."""
    fr = prep.frame(0)
    o = np.asarray(fr.mesh.opacity)
    free = (o > 0.3) & (np.asarray(fr.smoke.coverage_sum) == 0)
    rows, cols = np.nonzero(free)
    assert len(rows) >= n
    pick = np.linspace(0, len(rows) - 1, n).astype(int)
    return list(zip(rows[pick], cols[pick]))


@pytest.mark.parametrize("backend", ["jax", "gl"])
def test_shadow_on_the_wall_by_hand(plane, backend, request):
    """The wall's pixels behind the smoke (seen from the light): the direct term times
    S = exp(-density O(x)), the ambient not shadowed; and, for GL, its layers."""
    scene, prep, (pos, rad, fade), (layers, d0, step) = plane
    if backend == "gl":
        res = request.getfixturevalue("gl").render_scene(scene, mesh=prep.mesh)
        np.testing.assert_allclose(res.opacity_starts[0], d0, rtol=1e-6)
        np.testing.assert_allclose(res.opacity_maps[0], layers, atol=2e-5, rtol=1e-5)
        frame = res.frames[0]
    else:
        frame = np.asarray(render_jit(Params.from_scene(scene), prep.frame(0), prep.cfg))
    r, cam, li, p = scene.render, scene.camera, scene.light, scene.params
    wall = scene.meshes[0]
    for row, col in wall_pixels(prep):
        d = ref.pixel_ray(cam.eye, cam.target, cam.up, cam.fov_deg, r.width, r.height, row, col)
        _, x = ref.ray_plane(np.asarray(cam.eye, np.float64), d, (1.0, 1.0, 0.0), (-1, 0, 0))
        o = reference_opacity(scene, layers, d0, step, x)
        s = math.exp(-p.density * o)
        assert s < 0.6
        want = ref.blinn_phong(x, np.array([-1.0, 0.0, 0.0]), cam.eye, li.position,
                               li.intensity, wall.albedo, wall.specular, wall.shininess,
                               (0.0, 0.0, 0.0), s, p.scao_ambient, 1.0)
        np.testing.assert_allclose(frame[row, col], want, atol=2e-5, rtol=1e-4)


# --- parity ---------------------------------------------------------------------------------------

PARITY = {
    "box_sphere_pixel": ("opacity_box_sphere.toml", []),
    "box_sphere_center": ("opacity_box_sphere.toml", ["render.shadow_mode=center"]),
    "box_sphere_over": ("opacity_box_sphere.toml", ["smoke.blend=over"]),
    "box_sphere_over_center": ("opacity_box_sphere.toml", ["smoke.blend=over",
                                                           "render.shadow_mode=center"]),
    "smoke_only": ("opacity_smoke_only.toml", []),
    "smoke_only_over": ("opacity_smoke_only.toml", ["smoke.blend=over"]),
    # deep opacity maps: layers from each texel's nearest smoke
    "box_sphere_deep": ("opacity_box_sphere.toml", ["smoke.opacity_maps=deep"]),
    "smoke_only_over_deep": ("opacity_smoke_only.toml", ["smoke.blend=over",
                                                         "smoke.opacity_maps=deep"]),
}
_PARITY: dict = {}


def parity_buffers(gl_renderer, name):
    if name not in _PARITY:
        path, ov = PARITY[name]
        scene = jsmoke.load_scene(SCENES / path, ov)
        prep = jsmoke.prepare(scene)
        res = gl_renderer.render_scene(scene, mesh=prep.mesh)
        _PARITY[name] = (scene, prep, res, jax_buffers(scene, prep))
    return _PARITY[name]


def check_image(tag, a, b, bar):
    missed = bar.failures(a, b)
    assert not missed, f"{tag}: " + "; ".join(missed)


@pytest.mark.gl
@pytest.mark.parametrize("name", list(PARITY))
def test_parity_per_buffer(gl, name):
    scene, prep, res, jx = parity_buffers(gl, name)
    assert prep.cfg.has_opacity
    assert res.opacity_maps.shape == jx["opacity"].shape
    for f in range(len(res.opacity_maps)):
        assert OPACITY_MAP.share(res.opacity_maps[f], jx["opacity"][f]) == 1.0, name
        assert OPACITY_START.share(res.opacity_starts[f], jx["opacity start"][f]) == 1.0, name
        # deep maps' starts follow the smoke (more than one value), uniform ones do not
        assert (np.ptp(jx["opacity start"][f]) > 0) == (scene.smoke.opacity_maps == "deep")
    for k in range(prep.count):
        check_image(f"{name} smoke {k}", res.smoke[k], jx["smoke"][k], SMOKE_LAYER)
        check_image(f"{name} frame {k}", res.frames[k], jx["frames"][k],
                    FINAL_FRAME if prep.cfg.has_mesh else SMOKE_LAYER)
        if prep.cfg.has_mesh:
            check_image(f"{name} mesh {k}", res.mesh[k], jx["mesh"][k], MESH_SHADING)
        if prep.cfg.blend == "over":
            check_image(f"{name} transmittance {k}", res.transmittance[k],
                        jx["transmittance"][k], SMOKE_LAYER)
    rows = {r.buffer: r for r in compare(res, jx)}
    assert {"opacity maps", "opacity start"} <= set(rows), rows
    assert all(r.ok for r in rows.values()), rows


@pytest.mark.gl
@pytest.mark.parametrize("name", ["box_sphere_pixel", "smoke_only_over"])
def test_the_shadow_shows(gl, name):
    """The same scene without the smoke's shadow is far outside the bars: on the mesh (where
    there is one) and in the smoke layer, so the parity above checks the pass."""
    scene, prep, res, jx = parity_buffers(gl, name)
    path, ov = PARITY[name]
    plain = jsmoke.load_scene(SCENES / path, ov + ["smoke.shadows=none"])
    off = jax_buffers(plain, jsmoke.prepare(plain))
    assert SMOKE_LAYER.failures(res.smoke[0], off["smoke"][0])
    assert np.abs(res.smoke[0] - off["smoke"][0]).max() > 0.05
    if prep.cfg.has_mesh:
        s = np.exp(-scene.params.density * np.asarray(prep.frame(0).mesh.opacity))
        assert s.min() < 0.3                                    # dense smoke's shadow
        assert MESH_SHADING.failures(res.mesh[0], off["mesh"][0])


# --- gradients ---------------------------------------------------------------------------------

GRAD_SMALL = ["render.width=32", "render.height=32", "smoke.per_slot=12",
              "render.splat_bound=16", "light.shadow_map_size=32", "params.density=0.3",
              "smoke.shadows=opacity", "smoke.opacity_map_size=32", "smoke.opacity_layers=6"]


@pytest.mark.parametrize("blend, shadow_mode, cached", [
    ("additive", "pixel", True), ("over", "center", True),
    # without stored fragments the additive sum is splatted from the particles, and over's
    # drawn by the depth-ordered scan on a CPU (`_over.scan_lit_sum`; both by autodiff)
    ("additive", "center", False), ("over", "pixel", False)])
def test_gradient_with_opacity_shadows(x64, blend, shadow_mode, cached):

    ov = GRAD_SMALL + [f"smoke.blend={blend}", f"render.shadow_mode={shadow_mode}"]
    if not cached:
        ov.append("render.fragment_cache_mb=0")
    scene = jsmoke.load_scene(SCENES / "fit_softness.toml", ov)
    prep = prepare_float32(scene)
    fr, cfg = as_float64(prep.frame(0)), prep.cfg
    assert cfg.has_opacity and cfg.has_shadow
    assert (fr.smoke.opacity is not None) == cached
    assert float(jnp.max(fr.opacity.layers)) * scene.params.density > 1.0   # the shade shows
    check_frame_gradient(scene, fr, cfg,
                         ("density", "softness", "smoke_ambient", "scao_ambient"), 11)


@pytest.mark.parametrize("sets", [
    [], ['render.shadow_mode="center"', 'light.falloff="inverse_square"'],
    ['render.shadow_mode="blend"', 'render.soft_weight="one_sided"'],
    ['smoke.blend="over"'],
    ['smoke.blend="over"', 'render.shadow_mode="center"', 'light.falloff="inverse_square"'],
    ['smoke.blend="over"', 'render.shadow_mode="blend"', 'render.soft_weight="one_sided"']],
    ids=["pixel", "center_falloff", "blend_one_sided", "over", "over_center_falloff",
         "over_blend_one_sided"])
def test_uncached_is_the_same_function(sets):
    """Over the fragment budget the lit sum is splatted from the particles (additive) or,
    for over, drawn in depth order by the scan on a CPU (a GPU's layout builds and sorts
    the fragments inside render): the same image as the stored fragments'."""
    scene = jsmoke.load_scene(SCENES / "fit_softness.toml", GRAD_SMALL + sets)
    cached = jsmoke.prepare(scene)
    plain = jsmoke.prepare(jsmoke.load_scene(
        SCENES / "fit_softness.toml", GRAD_SMALL + sets + ["render.fragment_cache_mb=0"]))
    assert cached.frames.smoke.opacity is not None and plain.frames.smoke.opacity is None
    p = Params.from_scene(scene)
    a = np.asarray(render_jit(p, cached.frame(0), cached.cfg))
    b = np.asarray(render_jit(p, plain.frame(0), plain.cfg))
    np.testing.assert_allclose(a, b, atol=1e-6, rtol=1e-6)


# --- recovery from GL targets ------------------------------------------------------------------

@pytest.mark.gl
def test_gl_targets_recovered(gl):
    scene = jsmoke.load_scene(SCENES / "fit_softness.toml", [
        "smoke.shadows=opacity", "smoke.opacity_map_size=48", "smoke.opacity_layers=6",
        "params.density=0.2"])
    prep = jsmoke.prepare(scene)
    truth = {k: getattr(scene.params, k) for k in PARAM_NAMES}
    targets = np.asarray(gl.render_scene(scene, truth, mesh=prep.mesh).frames, np.float32)
    for factors in STARTS:
        res = fit(prep, targets, DRAWN, perturbed(truth, DRAWN, factors), truth,
                  max_steps=50)
        assert not res.identifiability["unidentifiable"]
        # the smoke's shadow on the mesh fixes density apart from the lit term, so the lit
        # gain is recovered too, even on the additive rung
        assert_recovered(res, GL_RTOL, DRAWN)
