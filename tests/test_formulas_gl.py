"""The GL back end's formulas (jsmoke/gl/shaders) at hand-computed values: the same
asymmetric points as test_formulas.py, checked against tests/reference_formulas.py (float64,
nothing of jsmoke) rather than against the JAX path, so that a formula that is wrong the
same way in both back ends still fails.

- particle_step.vert: positions after a few steps from states where v != u up (the drag
  term matters), including resets, from the host's noise rows;
- mesh.frag: Blinn-Phong (N.H in the specular lobe) per pixel of a glossy receiver plane;
- shadow_taps.glsl: the 2x2 PCF of the hard test in the receiver's penumbra, where the
  bilinear fractions fu != fv, from the shadow map GL itself rendered.

Needs an OpenGL 3.3 core context through EGL (Mesa's llvmpipe will do); without one the
tests skip with the reason, except under CI=true, where a missing context fails them.
"""

from __future__ import annotations

import importlib
import os

import numpy as np
import pytest
import reference_formulas as ref

from jsmoke import load_scene
from jsmoke.gl import GLRenderer, gl_available


def _host(name):
    """A host-side helper from jsmoke._setup, where a refactor in progress may move it, or
    from its present home; looked up name by name, so that a partial move works too."""
    for module in ("jsmoke._setup", "jsmoke._particles"):
        try:
            m = importlib.import_module(module)
        except ImportError:
            continue
        if hasattr(m, name):
            return getattr(m, name)
    raise ImportError(f"no jsmoke module has {name}")


draw_noise, frame_steps = _host("draw_noise"), _host("frame_steps")

GL_OK, GL_WHY = gl_available()
IN_CI = os.environ.get("CI", "").lower() == "true"
pytestmark = [pytest.mark.gl, pytest.mark.skipif(not GL_OK and not IN_CI, reason=GL_WHY)]

# GL's float32 transform feedback against the float64 reference: positions of size ~1
# after 5 steps agree to about a float32 ulp (measured 3.3e-8 on llvmpipe). A flipped drag
# sign moves them by ~1e-3.
GL_PARTICLE_ATOL = 5e-7
# GL's mesh pixels against the float64 reference: the world point is GL's interpolated
# float32 varying (not the exact ray-plane hit), which moves the bilinear fractions and
# the lobe by a few float32 ulp (measured 2.4e-6 in linear RGB on llvmpipe).
GL_PIXEL_ATOL = 2e-5

PARTICLES = """
[render]
width = 16
height = 16
dt = 0.05
warmup_steps = 2
frames = 2
steps_per_frame = 3
seed = 4

[smoke]
# L = round(0.4 / 0.05) = 8; phases floor(8 (i mod 4) / 4) = 0, 2, 4, 6: by step 5 the
# phase-6 particles were reset on step 2 and the phase-4 ones on step 4
grid = [2, 2]
spacing = 0.3
center = [0.2, 0.0, -0.1]
per_slot = 4
lifetime = 0.4
rise_speed = 0.7
buoyancy = 0.5
drag = 2.0
jitter = 0.6
spawn_jitter = 0.1
"""

RECEIVER = """
smoke = false

[render]
width = 40
height = 32
background = [0.05, 0.1, 0.15]

[camera]
eye = [0.9, 2.0, 2.8]
target = [0.0, 0.0, 0.5]
fov_deg = 50.0
near = 0.1
far = 20.0

[light]
position = [-0.8, 3.0, 0.6]
target = [0.0, 0.0, 0.3]
intensity = [1.0, 0.9, 0.8]
fov_deg = 60.0
near = 0.5
far = 10.0
shadow_map_size = 16
bias = 0.02

[[mesh]]
# the receiver: glossy, casts no shadow (so its own depth is never in the map and the hard
# test has no ties), no SCAO (x = 0, ao = 1), normals +y everywhere
name = "receiver"
primitive = "plane"
scale = [4.0, 1.0, 4.0]
subdivisions = 0
albedo = [0.6, 0.5, 0.4]
specular = 0.8
shininess = 12.0
scao = false
casts_shadow = false

[[mesh]]
# the occluder: a square tilted about y, so that its shadow's edges run across the texel
# grid at an angle and the penumbra mixes the taps unevenly
name = "occluder"
primitive = "plane"
scale = [0.9, 1.0, 0.7]
rotate_deg = [0.0, 27.0, 0.0]
translate = [-0.2, 1.1, 0.4]
albedo = [0.2, 0.2, 0.2]
scao = false

[params]
scao_ambient = 0.3
"""


@pytest.fixture(scope="module")
def gl():
    if not GL_OK:  # only reached under CI=true: a missing context is a failure there
        pytest.fail(GL_WHY)
    r = GLRenderer()
    yield r
    r.release()


def _scene(tmp_path, text, name):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return load_scene(path)


def test_gl_particle_step_off_equilibrium(gl, tmp_path):
    """MODEL.md §2 particle update in particle_step.vert: v' = v + (b up - k (v - u up)) dt
    + j sqrt(dt) xi, p' = p + v' dt, resets to slot + j0 (xi_x, 0, xi_z) with v = u up.
    From step 1 on v != u up (buoyancy and jitter moved it), so steps 2..5 exercise the
    drag term; the reference steps from step 0 in float64 on the same host noise rows."""
    scene = _scene(tmp_path, PARTICLES, "particles")
    sm, r = scene.smoke, scene.render
    got = gl.simulate(scene)                              # [F, N, 3] at steps 2 and 5
    steps = [int(n) for n in frame_steps(r)]
    assert steps == [2, 5]
    noise = np.asarray(draw_noise(sm, r), np.float64)     # row n-1 drives step n
    L = ref.life_steps(sm.lifetime, r.dt)
    slots = ref.slot_positions(sm.center, sm.spacing, *sm.grid)
    pos, vel, k = ref.initial_particles(slots, sm.per_slot, sm.rise_speed, L, r.dt)
    slot_of = slots[np.arange(sm.count) // sm.per_slot]
    want, resets = [], np.zeros(sm.count, int)
    for n in range(1, steps[-1] + 1):
        reset = ref.is_reset(k, n, L)
        resets += reset
        pos, vel = ref.particle_step(pos, vel, noise[n - 1], r.dt, sm.rise_speed, sm.buoyancy,
                                     sm.drag, sm.jitter, sm.spawn_jitter, slot_of, reset)
        if n in steps:
            want.append(pos)
    want = np.stack(want)
    assert resets.sum() == 8 and (resets[k < 4] == 0).all()   # both kinds of particle
    err = np.abs(got.astype(np.float64) - want).max()
    assert err <= GL_PARTICLE_ATOL, f"GL particles differ from the reference by {err:.3g}"


def _receiver_reference(scene, shadow_map):
    """Per pixel of the receiver plane y = 0: the ray-plane hit x and its view depth, the
    PCF factor s from `shadow_map` (GL's own, row 0 at t = 0), s with transposed bilinear
    weights, and C_mesh with N.H and with N.L in the specular lobe."""
    r, cam, li = scene.render, scene.camera, scene.light
    recv = scene.meshes[0]
    light = dict(eye=li.position, target=li.target, up=li.up, fov_deg=li.fov_deg,
                 near=li.near, far=li.far)
    H, W = r.height, r.width
    out = {k: np.full((H, W), np.nan) for k in ("depth", "s", "s_t")}
    out.update({k: np.full((H, W, 3), np.nan) for k in ("color", "color_ndl", "color_t")})
    size = shadow_map.shape[0]
    for row in range(H):
        for col in range(W):
            d = ref.pixel_ray(cam.eye, cam.target, cam.up, cam.fov_deg, W, H, row, col)
            z, x = ref.ray_plane(cam.eye, d, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
            if not (z > 0 and abs(x[0]) < 2.0 and abs(x[2]) < 2.0):
                continue
            s = s_t = ref.lookup(shadow_map, x, light, li.bias)    # 1 outside the light
            st, tt, zl = ref.light_coords(x, li.position, li.target, li.up, li.fov_deg)
            if li.near < zl < li.far and 0 <= st <= 1 and 0 <= tt <= 1:
                cols, rows, w, _ = ref.bilinear_taps(st, tt, size)
                s_t = ref.hard_lit(shadow_map[rows, cols], w[[0, 2, 1, 3]], zl, li.bias)
            args = (x, (0.0, 1.0, 0.0), cam.eye, li.position, li.intensity, recv.albedo,
                    recv.specular, recv.shininess, (0.0, 0.0, 0.0))
            ka = scene.params.scao_ambient
            out["depth"][row, col] = z
            out["s"][row, col], out["s_t"][row, col] = s, s_t
            out["color"][row, col] = ref.blinn_phong(*args, s, ka, 1.0)
            out["color_t"][row, col] = ref.blinn_phong(*args, s_t, ka, 1.0)
            out["color_ndl"][row, col] = ref.blinn_phong(*args, s, ka, 1.0,
                                                         use_ndl_for_spec=True)
    return out


@pytest.fixture(scope="module")
def receiver(gl, tmp_path_factory):
    scene = _scene(tmp_path_factory.mktemp("formulas_gl"), RECEIVER, "receiver")
    res = gl.render_scene(scene)
    want = _receiver_reference(scene, res.shadow_maps[0].astype(np.float64))
    # pixels where GL drew the receiver (not the occluder in front of it, not background)
    mask = np.abs(res.depth[0] - want["depth"]) <= 1e-4 * want["depth"]
    return scene, res, want, mask


def test_gl_blinn_phong_specular_uses_n_dot_h(receiver):
    """MODEL.md §3 C_mesh = rho (k_a ao + I_L s max(N.L,0)) + ks I_L s max(N.H,0)^n in
    mesh.frag, per pixel of a glossy plane (ks = 0.8, n = 12) with the light's highlight in
    view: N = up, x the pixel ray's hit on y = 0, L, V, H from x. On the lit pixels
    (s = 1) the N.L lobe would differ from the N.H one by far more than the tolerance."""
    scene, res, want, mask = receiver
    lit = mask & (want["s"] == 1.0)
    assert lit.sum() > 200
    wrong = np.abs(want["color_ndl"] - want["color"]).max(-1)
    assert (wrong[lit] > 50 * GL_PIXEL_ATOL).sum() > 100   # the point set tells them apart
    spec_peak = (want["color"][lit] - np.asarray(scene.meshes[0].albedo) * 0.3).max()
    assert spec_peak > 1.0                                  # the highlight is in the image
    err = np.abs(res.mesh[0].astype(np.float64) - want["color"]).max(-1)
    assert err[lit].max() <= GL_PIXEL_ATOL, f"lit pixels differ by up to {err[lit].max():.3g}"


def test_gl_pcf_bilinear_weights_in_the_penumbra(receiver):
    """MODEL.md §3 mesh shadow factor s (shadow_taps.glsl + hard_lit): the 2x2 PCF of the
    hard test z <= z_i + bias with weights (1-fu)(1-fv), fu(1-fv), (1-fu)fv, fu fv, from
    the linear-depth map GL rendered, on every receiver pixel, including the penumbra
    (0 < s < 1) where transposed weights (fu <-> fv) would change the pixel."""
    scene, res, want, mask = receiver
    pen = mask & (want["s"] > 0.02) & (want["s"] < 0.98)
    assert pen.sum() >= 15
    assert (mask & (want["s"] == 0.0)).sum() > 10            # an umbra, too
    moved = np.abs(want["color_t"] - want["color"]).max(-1)
    assert (moved[pen] > 50 * GL_PIXEL_ATOL).sum() >= 5      # the point set tells them apart
    err = np.abs(res.mesh[0].astype(np.float64) - want["color"]).max(-1)
    assert err[mask].max() <= GL_PIXEL_ATOL, \
        f"receiver pixels differ by up to {err[mask].max():.3g} (penumbra {err[pen].max():.3g})"
