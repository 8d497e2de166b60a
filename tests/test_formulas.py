"""Each formula of docs/MODEL.md at an asymmetric, non-degenerate point, against values worked
out independently: by hand (the derivation in a comment) or by tests/reference_formulas.py
(plain float64 numpy, nothing of jsmoke).

The points are chosen so that a plausible wrong formula gives a different number: drag away
from the rise velocity, bilinear fractions fu != fv (neither 0.5), N.H far from N.L, shadow
map depths that differ texel by texel, margins of both signs. A test at a symmetric point
(weights all 0.25, margin 0, v = u up) checks little.
"""

from __future__ import annotations

import importlib
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_formulas as ref

import jsmoke
from jsmoke import _particles as P
from jsmoke import _scao, _shadow, _splat
from jsmoke._camera import make_view
from jsmoke._io import to_8bit
from jsmoke._mesh import corner_normals
from jsmoke._raster import Fragments
from jsmoke._scene import RenderSettings, SmokeSettings
from jsmoke._shading import mesh_color as _mesh_color
from jsmoke._shading import mesh_layer as _mesh_layer


def _host(name):
    """A host-side helper from jsmoke._setup, where a refactor in progress may move it, or
    from its present home; looked up name by name, so that a partial move works too."""
    for module in ("jsmoke._setup", "jsmoke._particles", "jsmoke._render"):
        try:
            m = importlib.import_module(module)
        except ImportError:
            continue
        if hasattr(m, name):
            return getattr(m, name)
    raise ImportError(f"no jsmoke module has {name}")


frame_steps, life_steps, slot_positions, light_position = (
    _host(n) for n in ("frame_steps", "life_steps", "slot_positions", "light_position"))

SCENES = Path(__file__).resolve().parent / "scenes"

# One compile per stage instead of one per eager op (7 s -> 1 s a stage on 2 cores).
patches = jax.jit(_splat.patches, static_argnames=("width", "height", "bound"))
coverage = jax.jit(_splat.coverage)
texel_coords = jax.jit(_shadow.texel_coords, static_argnames=("size",))
shadow_taps = jax.jit(_shadow.shadow_taps)
mesh_layer = jax.jit(_mesh_layer, static_argnames=("width", "height", "background"))
mesh_color = jax.jit(_mesh_color)

# float64 runs of jsmoke against the float64 reference: only round-off apart.
F64_RTOL = 1e-12
F64_ATOL = 1e-12
# float32 runs: a few ulp of the values compared (~1e-7 relative each), a little more where
# a chain of float32 operations feeds a power (the specular lobe's n amplifies a relative
# error n times).
F32_RTOL = 1e-6
F32_ATOL = 1e-6


def close64(got, want):
    np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=F64_RTOL, atol=F64_ATOL)


def close32(got, want, rtol=F32_RTOL, atol=F32_ATOL):
    np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=rtol, atol=atol)


# --- MODEL.md §2 particle update ---------------------------------------------------------

# L = round(0.35 / 0.05) = 7 steps of life; m = 3 per slot, so the phases are
# k = floor(7 * (i mod 3) / 3) = 0, 2, 4.
SMOKE = SmokeSettings(grid=(2, 3), spacing=0.4, center=(0.3, 0.1, -0.7), per_slot=3,
                      lifetime=0.35, rise_speed=0.8, buoyancy=0.45, drag=1.3, jitter=0.6,
                      spawn_jitter=0.15, radius=0.07, growth=0.21, fade_in=0.12, fade_out=0.3)
DT = 0.05


def _consts(smoke=SMOKE, dt=DT, dtype=jnp.float64):
    return P.make_consts(smoke, dt, dtype=dtype)


HAND_V = [[0.3744148550549911, -0.26008048651498616, 0.521165631459995]]
HAND_P = [[0.11872074275274956, 0.1869959756742507, 0.32605828157299976]]


def test_particle_update_hand_value_off_equilibrium(x64):
    """MODEL.md §2 particle update, drag + buoyancy + jitter at v != u up, by hand:

    u = 0.8, b = 0.45, k = 1.3, j = 0.6, dt = 0.05, v = (0.3, -0.2, 0.5), xi = (0.7, -1.1, 0.4)
      v - u up             = (0.3, -1.0, 0.5)
      b up - k (v - u up)  = (-0.39, 0.45 + 1.3, -0.65) = (-0.39, 1.75, -0.65)
      ... * dt             = (-0.0195, 0.0875, -0.0325)
      j sqrt(dt)           = 0.6 * 0.223606797749979 = 0.13416407864998736
      j sqrt(dt) xi        = (0.09391485505499114, -0.14758048651498612, 0.05366563145999495)
      v'                   = (0.3744148550549911, -0.26008048651498616, 0.521165631459995)
      p' = p + v' dt with p = (0.1, 0.2, 0.3)
                           = (0.11872074275274956, 0.1869959756742507, 0.32605828157299976)
    (A flipped drag sign gives v'_y = -0.2 + (0.45 - 1.3) * 0.05 - 0.1476 = -0.39008.)
    """
    one = SmokeSettings(grid=(1, 1), per_slot=1, lifetime=0.35, rise_speed=0.8, buoyancy=0.45,
                        drag=1.3, jitter=0.6, spawn_jitter=0.15)
    c = _consts(one)
    # n = 2: the next step is 3, (0 + 3) mod 7 != 0, no reset
    st = P.ParticleState(jnp.asarray([[0.1, 0.2, 0.3]]), jnp.asarray([[0.3, -0.2, 0.5]]),
                         jnp.asarray(2, jnp.int32))
    nxt = P.step(st, jnp.asarray([[0.7, -1.1, 0.4]]), c)
    close64(nxt.vel, HAND_V)
    close64(nxt.pos, HAND_P)
    assert int(nxt.n) == 3


def test_particle_update_hand_value_float32():
    """MODEL.md §2 particle update in float32 (the default dtype): the same hand value as
    the float64 test, to float32 precision."""
    one = SmokeSettings(grid=(1, 1), per_slot=1, lifetime=0.35, rise_speed=0.8, buoyancy=0.45,
                        drag=1.3, jitter=0.6, spawn_jitter=0.15)
    c = _consts(one, dtype=jnp.float32)
    st = P.ParticleState(jnp.asarray([[0.1, 0.2, 0.3]], jnp.float32),
                         jnp.asarray([[0.3, -0.2, 0.5]], jnp.float32), jnp.asarray(2, jnp.int32))
    nxt = P.step(st, jnp.asarray([[0.7, -1.1, 0.4]], jnp.float32), c)
    close32(nxt.vel, HAND_V)
    close32(nxt.pos, HAND_P)


def test_drag_alone_decays_the_excess_velocity(x64):
    """MODEL.md §2 particle update, drag term alone (b = j = 0): v' - u up = (1 - k dt)
    (v - u up) = (1 - 1.3 * 0.05) (v - u up) = 0.935 (v - u up). With v - u up =
    (0.4, -0.6, 0.2): v' = (0.374, 0.8 - 0.561, 0.187) = (0.374, 0.239, 0.187).
    (The flipped sign would give 1.065.)"""
    s = SmokeSettings(grid=(1, 1), per_slot=1, lifetime=0.35, rise_speed=0.8, buoyancy=0.0,
                      drag=1.3, jitter=0.0)
    c = _consts(s)
    st = P.ParticleState(jnp.zeros((1, 3)), jnp.asarray([[0.4, 0.2, 0.2]]),
                         jnp.asarray(0, jnp.int32))
    nxt = P.step(st, jnp.asarray([[1.3, -0.4, 2.0]]), c)
    close64(nxt.vel, [[0.374, 0.239, 0.187]])
    close64(nxt.pos, [[0.374 * DT, 0.239 * DT, 0.187 * DT]])


def test_buoyancy_alone_and_jitter_scales_with_sqrt_dt(x64):
    """MODEL.md §2 particle update: from v = u up (no drag), buoyancy adds b dt up and the
    jitter j sqrt(dt) xi. j = 0.6: at dt = 0.04, sqrt(dt) = 0.2, j sqrt(dt) = 0.12; at
    dt = 0.09, sqrt(dt) = 0.3, j sqrt(dt) = 0.18 (a jitter scaled by dt would give 0.024
    and 0.054). b = 0.45: b dt = 0.018 and 0.0405."""
    xi = np.array([[0.5, -1.5, 2.0]])
    for dt, jsd in ((0.04, 0.12), (0.09, 0.18)):
        s = SmokeSettings(grid=(1, 1), per_slot=1, lifetime=1.0, rise_speed=0.8,
                          buoyancy=0.45, drag=1.3, jitter=0.6)
        c = _consts(s, dt)
        st = P.ParticleState(jnp.zeros((1, 3)), jnp.asarray([[0.0, 0.8, 0.0]]),
                             jnp.asarray(0, jnp.int32))
        nxt = P.step(st, jnp.asarray(xi), c)
        close64(nxt.vel, [[0.0, 0.8 + 0.45 * dt, 0.0]] + jsd * xi)


def test_particle_update_matches_reference_with_resets(x64):
    """MODEL.md §2 particle update and reset rule at 18 particles with random v != u up:
    from n = 2, step 3 resets the particles of phase 4 ((4 + 3) mod 7 == 0) to
    slot + j0 (xi_x, 0, xi_z) with v = u up, and moves the others by the update."""
    c = _consts()
    rng = np.random.default_rng(11)
    n = SMOKE.count
    pos = rng.uniform(-1, 1, (n, 3))
    vel = rng.uniform(-1, 1, (n, 3)) + [0.0, 0.8, 0.0]
    xi = rng.standard_normal((n, 3))
    nxt = P.step(P.ParticleState(jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(2, jnp.int32)),
                 jnp.asarray(xi), c)
    slots = ref.slot_positions(SMOKE.center, SMOKE.spacing, *SMOKE.grid)
    k = np.array([ref.phase(i, 3, 7) for i in range(n)])
    reset = ref.is_reset(k, 3, 7)
    assert reset.sum() == 6 and set(k[reset]) == {4}
    want_p, want_v = ref.particle_step(pos, vel, xi, DT, 0.8, 0.45, 1.3, 0.6, 0.15,
                                       slot_of=slots[np.arange(n) // 3], reset=reset)
    close64(nxt.pos, want_p)
    close64(nxt.vel, want_v)


def test_phases_ages_slots_and_initial_state(x64):
    """MODEL.md §2 integer phase/age rule and step 0: L = round(T/dt) = 7, phases
    k_i = floor(7 (i mod 3)/3) = (0, 2, 4) repeated, p = slot_{i div 3} + u k_i dt up,
    v = u up; the age after step n is ((k_i + n) mod 7) dt."""
    assert life_steps(SMOKE, DT) == 7
    c = _consts()
    assert int(c.life_steps) == 7
    np.testing.assert_array_equal(np.asarray(c.phase), [0, 2, 4] * 6)
    slots = ref.slot_positions(SMOKE.center, SMOKE.spacing, *SMOKE.grid)
    # row-major over (nx, nz) = (2, 3), spacing 0.4, centred on (0.3, 0.1, -0.7):
    # slot 1 = (ix 0, iz 1) = (0.3 - 0.5 * 0.4, 0.1, -0.7 + 0 * 0.4) = (0.1, 0.1, -0.7);
    # slot 3 = (ix 1, iz 0) = (0.3 + 0.5 * 0.4, 0.1, -0.7 - 1 * 0.4) = (0.5, 0.1, -1.1)
    close64(slots[[1, 3]], [[0.1, 0.1, -0.7], [0.5, 0.1, -1.1]])
    close64(slot_positions(SMOKE), slots)
    pos, vel, k = ref.initial_particles(slots, 3, 0.8, 7, DT)
    st = P.initial_state(c)
    close64(st.pos, pos)
    close64(st.vel, vel)
    for n in (0, 3, 5, 9):
        st_n = st._replace(n=jnp.asarray(n, jnp.int32))
        close64(P.age(st_n, c), [ref.age(ki, n, 7, DT) for ki in k])


def test_trajectory_over_more_than_a_lifetime(x64):
    """MODEL.md §2 particle update + reset rule, 10 steps (> L = 7, so every particle is
    reset once), stepped by jsmoke and by the reference from step 0 on the same normals."""
    c = _consts()
    rng = np.random.default_rng(5)
    noise = rng.standard_normal((10, SMOKE.count, 3))
    slots = ref.slot_positions(SMOKE.center, SMOKE.spacing, *SMOKE.grid)
    pos, vel, k = ref.initial_particles(slots, 3, 0.8, 7, DT)
    st = P.initial_state(c)
    resets = np.zeros(SMOKE.count, int)
    for n in range(1, 11):
        st = P.step(st, jnp.asarray(noise[n - 1]), c)
        reset = ref.is_reset(k, n, 7)
        resets += reset
        pos, vel = ref.particle_step(pos, vel, noise[n - 1], DT, 0.8, 0.45, 1.3, 0.6, 0.15,
                                     slot_of=slots[np.arange(SMOKE.count) // 3], reset=reset)
        close64(st.pos, pos)
        close64(st.vel, vel)
    assert (resets >= 1).all()


def test_radius_and_life_fade(x64):
    """MODEL.md §2 r = r0 + g a and f(a) = sat(a/tau_in) sat((T - a)/tau_out) with
    r0 = 0.07, g = 0.21, T = 0.35, tau_in = 0.12, tau_out = 0.3:
      a = 0.05: r = 0.0805, f = (0.05/0.12) * 1 = 0.41666...
      a = 0.10: r = 0.091,  f = (0.10/0.12) * (0.25/0.3) = 0.69444... (both ramps)
      a = 0.20: r = 0.112,  f = 1 * (0.15/0.3) = 0.5
      a = 0.34: r = 0.1414, f = 1 * (0.01/0.3) = 0.0333..."""
    a = jnp.asarray([0.05, 0.10, 0.20, 0.34])
    r, f = P.radius_and_fade(a, SMOKE)
    close64(r, [0.0805, 0.091, 0.112, 0.1414])
    close64(f, [0.05 / 0.12, (0.10 / 0.12) * (0.25 / 0.3), 0.5, 0.01 / 0.3])


# --- MODEL.md §4 kernel, footprint, soft particles, coverage ----------------------------

def test_view_space_both_forms(x64):
    """`to_view_space` at a hand-worked point, and the GPU's written-out dot product (which
    a CPU never runs) against the CPU's `d @ v` at points of unequal components."""
    from jsmoke import _camera
    view = make_view([0.5, 1.0, 3.0], [0.5, 1.0, 0.0], [0, 1, 0], 60.0, 1.5, 0.1, 20.0,
                     dtype=jnp.float64)
    # eye (0.5, 1, 3) looking down -z: right = +x, up = +y, forward = -z; the point
    # (1.5, -1, 1) is d = (1, -2, -2) from the eye: x = 1, y = -2, depth 2
    x, y, z = _camera.to_view_space(view, jnp.asarray([[1.5, -1.0, 1.0]]))
    np.testing.assert_allclose([float(x[0]), float(y[0]), float(z[0])], [1.0, -2.0, 2.0],
                               atol=1e-12)
    d = jnp.asarray(np.random.default_rng(3).normal(size=(4, 5, 3)))
    for v in (view.right, view.up, view.forward, jnp.asarray([0.3, -1.7, 2.9])):
        np.testing.assert_allclose(np.asarray(_camera._dot3_written(d, v)),
                                   np.asarray(d @ v), rtol=1e-12, atol=1e-12)


def test_kernel_values(x64):
    """MODEL.md §4 sprite kernel κ(q) = max(0, 1 - |q|^2)^2, from |q|^2:
    q = (0.3, -0.5): |q|^2 = 0.34, κ = 0.66^2 = 0.4356; q = (0.9, 0.2): 0.85 -> 0.0225;
    |q| = 1: 0; q = (1.1, 0.3): 0 (outside the disc, not (1 - 1.3)^2 = 0.09)."""
    q2 = jnp.asarray([0.34, 0.85, 1.0, 1.3, 0.0])
    close64(_splat.kernel(q2), [0.4356, 0.0225, 0.0, 0.0, 1.0])


def test_footprint_px(x64):
    """MODEL.md §4 footprint 2 r f / z in pixels, z the view depth (along the camera's axis,
    not the distance to the eye), f = H / (2 tan(fov/2))."""
    eye, target = (0.3, 0.5, 2.0), (-0.1, 0.2, 0.0)
    view = make_view(eye, target, (0, 1, 0), 40.0, 32 / 24, 0.1, 50.0, dtype=jnp.float64)
    pos = np.array([[0.4, -0.2, 0.3], [-0.5, 0.6, -1.0]])
    rad = np.array([0.25, 0.4])
    _, _, f = ref.look_at(eye, target)
    want = [ref.footprint_px(r, (p - eye) @ f, 24, 40.0) for p, r in zip(pos, rad)]
    close64(_splat.footprint_px(view, 24, jnp.asarray(pos), jnp.asarray(rad)), want)


def test_billboard_kernel_at_pixel_centres(x64):
    """MODEL.md §4 billboards: at each pixel of the patch, q is where the pixel-centre ray
    meets the billboard's plane (spanned by the camera's right and up through p), and the
    patch holds κ(q) and the fragment's world point w there. An off-axis particle."""
    W, H = 20, 16
    eye, target = (0.3, 0.5, 2.0), (-0.1, 0.2, 0.0)
    view = make_view(eye, target, (0, 1, 0), 45.0, W / H, 0.1, 50.0, dtype=jnp.float64)
    centre, radius = np.array([0.1, 0.35, -0.4]), 0.45
    pt = patches(view, W, H, 16, jnp.asarray([centre]), jnp.asarray([radius]))
    r, u, f = ref.look_at(eye, target)
    index = np.asarray(pt.index[0])
    kap = np.asarray(pt.kernel[0])
    world = np.asarray(pt.world[0])
    checked = 0
    for a in range(16):
        for b in range(16):
            if index[a, b] >= W * H:
                continue
            row, col = divmod(int(index[a, b]), W)
            d = ref.pixel_ray(eye, target, (0, 1, 0), 45.0, W, H, row, col)
            w, q, zf = ref.billboard_hit(np.asarray(eye, float), d, centre, radius, r, u, f)
            np.testing.assert_allclose(kap[a, b], ref.kernel(q), rtol=F64_RTOL, atol=F64_ATOL)
            np.testing.assert_allclose(world[a, b], w, rtol=F64_RTOL, atol=F64_ATOL)
            checked += ref.kernel(q) > 0.05
    assert checked > 20
    close64(pt.depth, [(centre - eye) @ f])


@pytest.mark.parametrize("p", [2.0, 3.0])
def test_soft_particle_fade_both_ends_and_inside(x64, p):
    """MODEL.md §4 soft particles C(x, p) = 0.5 (2 sat(x))^p for x <= 0.5, else
    1 - 0.5 (2 sat(1 - x))^p; x = (z_s - z_f)/delta with delta = 0.4, z_f = 1.7.
    p = 2: x = -0.3 -> 0; 0 -> 0; 0.2 -> 0.5 * 0.4^2 = 0.08; 0.5 -> 0.5;
           0.7 -> 1 - 0.5 * 0.6^2 = 0.82; 1 -> 1; 1.4 -> 1.
    p = 3: 0.2 -> 0.5 * 0.4^3 = 0.032; 0.7 -> 1 - 0.5 * 0.6^3 = 0.892."""
    x = np.array([-0.3, 0.0, 0.2, 0.5, 0.7, 1.0, 1.4])
    zs = 1.7 + 0.4 * x
    got = _splat.soft_particle(jnp.asarray(zs), 1.7, 0.4, p)
    hand = {2.0: [0, 0, 0.08, 0.5, 0.82, 1, 1], 3.0: [0, 0, 0.032, 0.5, 0.892, 1, 1]}[p]
    close64(got, hand)
    close64(got, [ref.soft_particle(v, p) for v in x])


def test_coverage_is_kernel_fade_soft_particle(x64):
    """MODEL.md §4 alpha / density = κ(q) f(a) φ per fragment: an opaque depth image that
    puts part of the billboard inside the soft-particle fade (z_s - z_f between 0 and
    delta), part behind the opaque scene (φ = 0) and part in front of it (φ = 1)."""
    W, H = 20, 16
    eye, target = (0.3, 0.5, 2.0), (-0.1, 0.2, 0.0)
    view = make_view(eye, target, (0, 1, 0), 45.0, W / H, 0.1, 50.0, dtype=jnp.float64)
    centre, radius, fade, delta = np.array([0.1, 0.35, -0.4]), 0.45, 0.62, 0.3
    r, u, f = ref.look_at(eye, target)
    zf = (centre - eye) @ f
    # the billboard covers columns 9..15; the opaque depth z_s = z_f + 0.08 (col - 10) puts
    # columns 9, 10 behind or at the fragment (phi = 0), 11..13 inside the fade, 14, 15
    # beyond it (phi = 1)
    depth = np.tile(zf + 0.08 * (np.arange(W) - 10.0), (H, 1))
    pt = patches(view, W, H, 16, jnp.asarray([centre]), jnp.asarray([radius]))
    cov = np.asarray(coverage(pt, jnp.asarray([fade]), jnp.asarray(depth), delta)[0])
    index = np.asarray(pt.index[0])
    phis = set()
    for a in range(16):
        for b in range(16):
            if index[a, b] >= W * H:
                continue
            row, col = divmod(int(index[a, b]), W)
            d = ref.pixel_ray(eye, target, (0, 1, 0), 45.0, W, H, row, col)
            _, q, _ = ref.billboard_hit(np.asarray(eye, float), d, centre, radius, r, u, f)
            phi = ref.soft_particle((depth[row, col] - zf) / delta)
            if ref.kernel(q) > 0:
                phis.add(round(phi, 3))
            np.testing.assert_allclose(cov[a, b], ref.kernel(q) * fade * phi,
                                       rtol=F64_RTOL, atol=F64_ATOL)
    assert 0.0 in phis and 1.0 in phis and len(phis) > 4


# --- MODEL.md §4 / §3 shadow-map lookups -----------------------------------------------

LIGHT = dict(eye=(0.4, 5.0, -0.3), target=(0.1, 0.0, 0.2), up=(0.0, 0.0, -1.0), fov_deg=50.0,
             near=0.5, far=20.0)
S = 8


def _light_view():
    L = LIGHT
    return make_view(L["eye"], L["target"], L["up"], L["fov_deg"], 1.0, L["near"], L["far"],
                     dtype=jnp.float64)


def _at(s, t, z):
    L = LIGHT
    return ref.point_at(s, t, z, L["eye"], L["target"], L["up"], L["fov_deg"])


# A map whose every texel holds a different depth: depth(row j, column i) = 3 + 0.1 i + 0.013 j
DISTINCT = 3.0 + 0.1 * np.arange(S)[None, :] + 0.013 * np.arange(S)[:, None]


def test_texel_coords_off_centre(x64):
    """MODEL.md §4 texel lookup: texel centres at (i + 0.5)/S, so u = s S - 0.5. S = 8,
    (s, t) = (0.3, 0.62): u = 1.9 -> i0 = 1, fu = 0.9; v = 4.46 -> j0 = 4, fv = 0.46;
    linear light depth z = 4.2 (the point is built at that depth)."""
    tc = texel_coords(_light_view(), S, jnp.asarray(_at(0.3, 0.62, 4.2)))
    assert (int(tc.i0), int(tc.j0)) == (1, 4)
    np.testing.assert_allclose([float(tc.fu), float(tc.fv), float(tc.z)], [0.9, 0.46, 4.2],
                               rtol=1e-12, atol=1e-12)
    assert bool(tc.inside)


def test_shadow_taps_indices_and_weights_off_centre(x64):
    """MODEL.md §4 the 4 taps (i0, j0), (i0+1, j0), (i0, j0+1), (i0+1, j0+1) with bilinear
    weights (1-fu)(1-fv), fu(1-fv), (1-fu)fv, fu fv at fu = 0.9, fv = 0.46:
    (0.054, 0.486, 0.046, 0.414) (transposed, fu <-> fv: (0.054, 0.046, 0.486, 0.414)).
    Depths read at (row, column) = (4, 1), (4, 2), (5, 1), (5, 2) of the distinct map:
    3.152, 3.252, 3.165, 3.265."""
    taps = shadow_taps(_light_view(), jnp.asarray(DISTINCT),
                       jnp.asarray(_at(0.3, 0.62, 4.2)))
    close64(taps.weights, [0.054, 0.486, 0.046, 0.414])
    close64(taps.depths, [3.152, 3.252, 3.165, 3.265])
    cols, rows, w, _ = ref.bilinear_taps(0.3, 0.62, S)
    close64(taps.weights, w)
    close64(taps.depths, DISTINCT[rows, cols])


@pytest.mark.parametrize("s, t, cols, rows", [
    # u = 0.03*8 - 0.5 = -0.26: i0 = -1, fu = 0.74; columns (-1, 0) clamp to (0, 0)
    (0.03, 0.41, [0, 0, 0, 0], [2, 2, 3, 3]),
    # u = 0.98*8 - 0.5 = 7.34: i0 = 7, columns (7, 8) clamp to (7, 7)
    (0.98, 0.41, [7, 7, 7, 7], [2, 2, 3, 3]),
    # v = 0.02*8 - 0.5 = -0.34: j0 = -1, rows (-1, 0) clamp to (0, 0)
    (0.67, 0.02, [4, 5, 4, 5], [0, 0, 0, 0]),
    # v = 0.99*8 - 0.5 = 7.42: j0 = 7, rows (7, 8) clamp to (7, 7)
    (0.67, 0.99, [4, 5, 4, 5], [7, 7, 7, 7]),
    # the corner s, t near 0: both clamp
    (0.01, 0.04, [0, 0, 0, 0], [0, 0, 0, 0]),
])
def test_shadow_taps_clamp_to_edge(x64, s, t, cols, rows):
    """MODEL.md §4 "lookups clamp to the edge", at each of the four borders and a corner:
    a tap past the edge reads the edge texel (not the opposite edge's, as a wrapped index
    would). The weights stay the bilinear ones of the unclamped fractions."""
    taps = shadow_taps(_light_view(), jnp.asarray(DISTINCT), jnp.asarray(_at(s, t, 4.2)))
    close64(taps.depths, DISTINCT[rows, cols])
    rc, rr, w, _ = ref.bilinear_taps(s, t, S)
    np.testing.assert_array_equal(rc, cols)
    np.testing.assert_array_equal(rr, rows)
    close64(taps.weights, w)
    assert bool(taps.inside)


def test_soft_step_margins_both_signs(x64):
    """MODEL.md §4 soft weight σ(margin / softness): softness 0.07,
    margin +0.05 -> σ(0.714285...) = 0.6713475; margin -0.03 -> σ(-0.428571...) =
    0.3944675; both from 1/(1 + e^-x)."""
    m = jnp.asarray([0.05, -0.03, 0.11, -0.08])
    want = [1 / (1 + math.exp(-v / 0.07)) for v in (0.05, -0.03, 0.11, -0.08)]
    close64(_shadow.soft_step(m, 0.07), want)
    np.testing.assert_allclose(want[:2], [0.6713475, 0.3944675], atol=1e-7)


def _taps_map(margins=(0.05, -0.03, 0.11, -0.08)):
    """The distinct map with the 2x2 block around (s, t) = (0.3, 0.62) replaced by depths
    chosen so that z_i + bias - z = margins for z = 4.2, bias = 0.02."""
    m = DISTINCT.copy()
    m[4, 1], m[4, 2], m[5, 1], m[5, 2] = (4.2 - 0.02 + d for d in margins)
    return m


def test_soft_lit_unequal_weights_and_margins(x64):
    """MODEL.md §4 lit(w) = Σ b_i σ((z_i + bias - z_w)/softness) with b = (0.054, 0.486,
    0.046, 0.414) and margins (+0.05, -0.03, +0.11, -0.08), softness 0.07."""
    taps = shadow_taps(_light_view(), jnp.asarray(_taps_map()),
                       jnp.asarray(_at(0.3, 0.62, 4.2)))
    sig = [1 / (1 + math.exp(-d / 0.07)) for d in (0.05, -0.03, 0.11, -0.08)]
    want = sum(b * s for b, s in zip((0.054, 0.486, 0.046, 0.414), sig))
    close64(_shadow.soft_lit(taps, 0.02, 0.07), want)
    cols, rows, w, _ = ref.bilinear_taps(0.3, 0.62, S)
    close64(_shadow.soft_lit(taps, 0.02, 0.07),
            ref.soft_lit(_taps_map()[rows, cols], w, 4.2, 0.02, 0.07))


def test_soft_lit_at_is_soft_lit_of_the_taps(x64):
    """The uncached sums' tap-by-tap soft weight (`_shadow.soft_lit_at`) is `soft_lit` of
    the stacked taps: at the hand-computed point above (centred and one-sided), at points
    whose taps clamp at each border, and outside the frustum (lit 1)."""
    light, smap = _light_view(), jnp.asarray(_taps_map())
    p = jnp.asarray(_at(0.3, 0.62, 4.2))
    sig = [1 / (1 + math.exp(-d / 0.07)) for d in (0.05, -0.03, 0.11, -0.08)]
    b = (0.054, 0.486, 0.046, 0.414)
    close64(_shadow.soft_lit_at(light, smap, p, 0.02, 0.07), sum(w * s for w, s in zip(b, sig)))
    # one-sided: 2 sigma(min(margin, 0) / softness), 1 on the taps in front
    one = [1.0 if d >= 0 else 2 / (1 + math.exp(-d / 0.07)) for d in (0.05, -0.03, 0.11, -0.08)]
    close64(_shadow.soft_lit_at(light, smap, p, 0.02, 0.07, True),
            sum(w * s for w, s in zip(b, one)))
    pts = jnp.stack([jnp.asarray(_at(s, t, z)) for s, t, z in
                     [(0.01, 0.5, 3.9), (0.99, 0.3, 4.4), (0.4, 0.01, 4.1), (0.67, 0.99, 4.3),
                      (0.3, 0.62, 4.2), (0.5, 0.5, 60.0)]])
    for one_sided in (False, True):
        got = _shadow.soft_lit_at(light, smap, pts, 0.02, 0.07, one_sided)
        close64(got, _shadow.soft_lit(shadow_taps(light, smap, pts), 0.02, 0.07, one_sided))
    assert float(got[-1]) == 1.0     # beyond the far plane


def test_hard_lit_pcf_unequal_weights(x64):
    """MODEL.md §3 mesh shadow factor s: 2x2 PCF of the hard test z <= z_i + bias. Margins
    z_i + bias - z = (+0.01, -0.03, +0.11, -0.08) pass, fail, pass, fail: s = 0.054 + 0.046
    = 0.1 (transposed weights would give 0.054 + 0.486 = 0.54; the test without the bias,
    where the first tap fails, 0.046)."""
    margins = (0.01, -0.03, 0.11, -0.08)
    depth_map = _taps_map(margins)
    taps = shadow_taps(_light_view(), jnp.asarray(depth_map), jnp.asarray(_at(0.3, 0.62, 4.2)))
    close64(_shadow.hard_lit(taps, 0.02), 0.1)
    cols, rows, w, _ = ref.bilinear_taps(0.3, 0.62, S)
    close64(_shadow.hard_lit(taps, 0.02), ref.hard_lit(depth_map[rows, cols], w, 4.2, 0.02))


def test_shadow_lookup_float32():
    """MODEL.md §4 taps and soft weight in float32 (the default), at the same point."""
    L = LIGHT
    lv = make_view(L["eye"], L["target"], L["up"], L["fov_deg"], 1.0, L["near"], L["far"])
    taps = shadow_taps(lv, jnp.asarray(_taps_map(), jnp.float32),
                       jnp.asarray(_at(0.3, 0.62, 4.2), jnp.float32))
    # fu, fv come from s * 8 - 0.5 in float32: an error of a few 1e-7 * 8
    close32(taps.weights, [0.054, 0.486, 0.046, 0.414], atol=1e-5)
    close32(_shadow.hard_lit(taps, 0.02), 0.1, atol=1e-5)


# --- MODEL.md §3 mesh shading ------------------------------------------------------------

def _fragments(eye, target, fov, W, H, tri):
    """The G-buffer of one triangle, by the reference's ray-triangle test at pixel centres:
    face 0 where hit (-1 elsewhere), perspective-correct barycentrics (those of the hit
    point), view depth (the ray parameter, since d . forward = 1)."""
    face = np.full((H, W), -1, np.int32)
    bary = np.zeros((H, W, 3))
    depth = np.full((H, W), 50.0)
    for row in range(H):
        for col in range(W):
            d = ref.pixel_ray(eye, target, (0, 1, 0), fov, W, H, row, col)
            hit = ref.ray_triangle(np.asarray(eye, float), d, *tri)
            if hit is not None:
                face[row, col], depth[row, col], bary[row, col] = 0, hit[0], hit[1]
    return face, bary, depth


def _mesh(tri, normals, albedo, ks, n, rim, scao_x):
    a = lambda x: jnp.asarray(np.asarray(x, np.float64)[None])
    return dict(triangles=a(tri), normals=a(normals), albedo=a(albedo), specular=a(ks),
                shininess=a(n), rim=a(rim), scao_x=a(scao_x))


def test_blinn_phong_hand_point(x64):
    """MODEL.md §3 C_mesh at a point worked out by hand. x = origin on the plane y = 0,
    N = (0, 1, 0), light at (0, 3, 4), eye at (4, 3, 0) (the centre pixel of a 3 x 3 image
    looking at the origin hits x exactly):
      L = (0, 0.6, 0.8), V = (0.8, 0.6, 0), L + V = (0.8, 1.2, 0.8), |L + V|^2 = 2.72,
      N.L = 0.6, N.V = 0.6, N.H = 1.2 / sqrt(2.72), (N.H)^2 = 1.44 / 2.72 = 9/17,
      n = 4: (N.H)^4 = 81/289 = 0.280276...   (with N.L instead: 0.6^4 = 0.1296)
      rim: sat(0.7 - 0.6)^4 = 1e-4
    With rho = (0.5, 0.3, 0.2), ks = 0.7, I_L = (1.2, 1.0, 0.8), rim colour (0.4, 0.6, 0.2),
    s = 1 (no shadow map), k_a = 0.25, ao = 1 (x = 0):
      C = rho (0.25 + 0.6 I) + 0.7 I 81/289 + 1e-4 rim."""
    tri = np.array([[-2.0, 0.0, -1.0], [1.0, 0.0, 3.0], [2.5, 0.0, -2.0]])
    eye = (4.0, 3.0, 0.0)
    face, bary, depth = _fragments(eye, (0.0, 0.0, 0.0), 30.0, 3, 3, tri)
    assert face[1, 1] == 0
    view = make_view(eye, (0, 0, 0), (0, 1, 0), 30.0, 1.0, 0.1, 50.0, dtype=jnp.float64)
    frags = Fragments(jnp.asarray(face), jnp.asarray(bary), jnp.asarray(depth))
    rho, i_l, rim = np.array([0.5, 0.3, 0.2]), np.array([1.2, 1.0, 0.8]), np.array([0.4, 0.6, 0.2])
    mesh = _mesh(tri, np.tile([0.0, 1.0, 0.0], (3, 1)), rho, 0.7, 4.0, rim, np.zeros(3))
    layer = mesh_layer(view, 3, 3, frags, mesh, jnp.asarray([0.0, 3.0, 4.0]), jnp.asarray(i_l),
                       None, None, 0.02, (0.0, 0.0, 0.0))
    img = np.asarray(mesh_color(layer, 0.25, 2.0, 0.5))
    hand = rho * (0.25 + 0.6 * i_l) + 0.7 * i_l * 81 / 289 + 1e-4 * rim
    close64(img[1, 1], hand)
    close64(layer.base[1, 1], rho * 0.6 * i_l + 0.7 * i_l * 81 / 289 + 1e-4 * rim)
    close64(ref.blinn_phong([0, 0, 0], [0, 1, 0], eye, [0, 3, 4], i_l, rho, 0.7, 4.0, rim, 1.0,
                            0.25, 1.0), hand)


# A tilted triangle, its corners' normals leaning different ways (so that the interpolated
# normal varies), a light and an eye placed for a visible specular lobe and grazing rim.
TRI = np.array([[-0.9, 0.1, -0.6], [0.8, -0.15, -0.4], [0.1, 0.35, 0.9]])
TRI_NORMALS = ref.normalize(np.array([[-0.25, 1.0, 0.1], [0.3, 1.0, -0.2], [0.05, 0.8, 0.45]]))
EYE, TARGET, FOV = (0.5, 1.2, 1.4), (0.0, 0.1, 0.1), 35.0
LIGHT_POS = np.array([-1.1, 1.6, 1.3])
SHADE = dict(albedo=np.array([0.55, 0.35, 0.25]), ks=0.65, n=7.3, rim=np.array([0.3, 0.5, 0.2]),
             I=np.array([1.1, 0.95, 0.8]), k_a=0.27, k_c=1.7, k_r=0.6)
SCAO_X = np.array([-0.3, 0.12, 0.25])      # per corner: concave at v0, ridges at v1, v2
MESH_LIGHT = dict(eye=tuple(LIGHT_POS), target=(0.0, 0.0, 0.1), up=(0.0, 1.0, 0.0),
                  fov_deg=70.0, near=0.3, far=10.0)


def _checker(size=6):
    """A linear-depth map of occluders close to the light (0.5) and empty texels (10):
    every mesh point is either well behind an occluder or well in front of nothing, so the
    hard test has no ties; its PCF is fractional wherever the taps mix."""
    rng = np.random.default_rng(2)
    return np.where(rng.uniform(size=(size, size)) < 0.4, 0.5, 10.0)


def _shade_case(dtype):
    W, H = 12, 10
    face, bary, depth = _fragments(EYE, TARGET, FOV, W, H, TRI)
    view = make_view(EYE, TARGET, (0, 1, 0), FOV, W / H, 0.1, 50.0, dtype=dtype)
    L = MESH_LIGHT
    lview = make_view(L["eye"], L["target"], L["up"], L["fov_deg"], 1.0, L["near"], L["far"],
                      dtype=dtype)
    c = lambda x: jnp.asarray(np.asarray(x), dtype)
    frags = Fragments(jnp.asarray(face), c(bary), c(depth))
    mesh = {k: c(v) for k, v in _mesh(TRI, TRI_NORMALS, SHADE["albedo"], SHADE["ks"], SHADE["n"],
                                      SHADE["rim"], SCAO_X).items()}
    layer = mesh_layer(view, W, H, frags, mesh, c(LIGHT_POS), c(SHADE["I"]), lview, c(_checker()),
                       0.02, (0.1, 0.2, 0.3))
    img = mesh_color(layer, SHADE["k_a"], SHADE["k_c"], SHADE["k_r"])
    want = np.tile([0.1, 0.2, 0.3], (H, W, 1))
    want_s = np.ones((H, W))
    wrong_spec = np.zeros((H, W, 3))
    no_rim = np.zeros((H, W, 3))
    for row in range(H):
        for col in range(W):
            if face[row, col] < 0:
                continue
            b = bary[row, col]
            x = b @ TRI
            nrm = b @ TRI_NORMALS
            s = ref.lookup(_checker(), x, MESH_LIGHT, 0.02)
            ao = ref.ambient_occlusion(b @ SCAO_X, SHADE["k_c"], SHADE["k_r"])
            args = (x, nrm, EYE, LIGHT_POS, SHADE["I"], SHADE["albedo"], SHADE["ks"], SHADE["n"],
                    SHADE["rim"], s, SHADE["k_a"], ao)
            want[row, col] = ref.blinn_phong(*args)
            wrong_spec[row, col] = ref.blinn_phong(*args, use_ndl_for_spec=True)
            no_rim[row, col] = ref.blinn_phong(*args[:8], np.zeros(3), *args[9:])
            want_s[row, col] = s
    return face, layer, np.asarray(img), want, want_s, wrong_spec, no_rim


def test_mesh_shading_matches_reference(x64):
    """MODEL.md §3 C_mesh = rho (k_a ao + I_L s max(N.L,0)) + ks I_L s max(N.H,0)^n
    + C_rim sat(0.7 - N.V)^4, per pixel of a 12 x 10 G-buffer of one tilted triangle with
    differently leaning corner normals, n = 7.3, the rim on, a PCF shadow factor from a
    random occluder map (fractional at many pixels), SCAO x interpolated from corner values
    of both signs; background where the triangle is missed."""
    face, layer, img, want, want_s, wrong, no_rim = _shade_case(jnp.float64)
    hit = face >= 0
    assert hit.sum() > 30 and (~hit).any()
    close64(img, want)
    close64(layer.shadow, want_s)
    # the pixels can tell N.H from N.L, s is fractional (0 < s < 1) at many, and the rim
    # (N.V < 0.7) is on at some
    assert np.abs(wrong - want)[hit].max() > 0.05
    assert ((want_s > 0.05) & (want_s < 0.95)).sum() >= 10
    assert (np.abs(want - no_rim).max(-1) > 1e-5).sum() >= 5


def test_mesh_shading_float32():
    """MODEL.md §3 C_mesh in float32 (the default dtype) at the same pixels."""
    face, layer, img, want, want_s, _, _ = _shade_case(jnp.float32)
    # measured 8e-7 (the specular power n = 7.3 multiplies the relative error of N.H)
    close32(img, want, rtol=2e-6, atol=2e-6)
    close32(layer.shadow, want_s)


# --- MODEL.md §7.3 crease normals ---------------------------------------------------------

def _hinge(theta_deg, c=2.0):
    """Two triangles on the edge v0 = (0,0,0) -> v1 = (0,0,1): face A = (v0, v1, v2) in the
    plane y = 0 with normal +y and area 0.5; face B = (v1, v0, v3), v3 = (-c, c tan(theta),
    0.6), normal (sin theta, cos theta, 0) (cross(v0 - v1, v3 - v1) = (h, c, 0), h = c tan
    theta) and area 0.5 c / cos(theta). The bend between them is theta, a valley (B rises
    on the -x side; the normals lean towards each other)."""
    h = c * math.tan(math.radians(theta_deg))
    v = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.3], [-c, h, 0.6]])
    return v, np.array([[0, 1, 2], [1, 0, 3]])


@pytest.mark.parametrize("theta", [20.0, 50.0])
def test_crease_normals_on_a_hinge(theta):
    """MODEL.md §7.3 per-corner normals: the area-weighted mean of the normals of the faces
    around the corner's vertex within crease_deg (30) of the face's own normal.
    theta = 20 < 30: on the shared edge both faces' corners get normalize(2 A_A n_A +
    2 A_B n_B) = normalize((0, 1, 0) + (c/cos t)(sin t, cos t, 0)) = normalize((c tan t,
    1 + c, 0)); the unshared corners keep their face's normal.
    theta = 50 > 30: no smoothing, every corner its own face's normal."""
    v, f = _hinge(theta)
    got = corner_normals(v, f, 30.0)
    t = math.radians(theta)
    n_a, n_b = np.array([0.0, 1.0, 0.0]), np.array([math.sin(t), math.cos(t), 0.0])
    if theta < 30:
        m = ref.normalize([2.0 * math.tan(t), 3.0, 0.0])
        want = np.array([[m, m, n_a], [m, m, n_b]])
    else:
        want = np.array([[n_a, n_a, n_a], [n_b, n_b, n_b]])
    np.testing.assert_allclose(got, want, rtol=F64_RTOL, atol=F64_ATOL)
    np.testing.assert_allclose(got, ref.crease_corner_normals(v, f, 30.0), rtol=F64_RTOL,
                               atol=F64_ATOL)


# --- MODEL.md §3.1 SCAO ------------------------------------------------------------------

def test_adjacency_of_a_hinge():
    """MODEL.md §3.1 adjacency [v0, o01, v1, o12, v2, o20]: face A = (0, 1, 2) has B's
    vertex 3 across (0, 1) and boundaries elsewhere (its own third vertex: 0 across (1, 2),
    1 across (2, 0)); face B = (1, 0, 3) has 2 across (1, 0), 1 across (0, 3), 0 across
    (3, 1)."""
    _, f = _hinge(60.0, c=1.0)
    want = [[0, 3, 1, 0, 2, 1], [1, 2, 0, 1, 3, 0]]
    np.testing.assert_array_equal(_scao.triangle_adjacency(f), want)
    np.testing.assert_array_equal(ref.adjacency(f), want)


def test_valley_hinge_exact_curvature(x64):
    """MODEL.md §3.1 on a concave hinge, by hand. theta = 60 deg, c = 1: v3 = (-1, sqrt 3,
    0.6), n_B = (sin 60, cos 60, 0), |cross| = 2 so A_B = 1; A_A = 0.5; the shared edge has
    length 1; the four other edges are boundaries (beta = 0, MODEL.md §7.1).
    Face A, edge v0 -> v1, t = (0, 0, 1): cross(n_A, n_B) = (0, 0, -sin 60), so
      beta = atan2(-sin 60, cos 60) = -pi/3 (a valley), H_A = 1 * (-pi/3) / (4 * 0.5) = -pi/6.
    Face B, edge v1 -> v0, t = (0, 0, -1): cross(n_B, n_A) = (0, 0, sin 60), beta = -pi/3,
      H_B = -pi/3 / (4 * 1) = -pi/12.
    lambda = 0.02 * |bbox diagonal| = 0.02 * |(2, sqrt 3, 1)| = 0.02 * sqrt 8;
    x = lambda H; ao = 1 / (1 + k_c (-x)) (concave), k_c = 1.7.
    smooth mode: shared vertices (A_A x_A + A_B x_B) / (A_A + A_B) = (0.5 x_A + x_B) / 1.5."""
    v, f = _hinge(60.0, c=1.0)
    adj = _scao.triangle_adjacency(f)
    h = _scao.face_curvature(v, adj)
    close64(h, [-math.pi / 6, -math.pi / 12])
    close64(ref.face_curvature(v, f), [-math.pi / 6, -math.pi / 12])
    lam = 0.02 * math.sqrt(8.0)
    close64(_scao.scao_scale(v), lam)
    x = lam * np.array([-math.pi / 6, -math.pi / 12])
    close64(_scao.ambient_occlusion(jnp.asarray(x), 1.7, 0.6), 1 / (1 - 1.7 * x))
    shared = (0.5 * x[0] + x[1]) / 1.5
    close64(_scao.vertex_curvature(x, f, v), [shared, shared, x[0], x[1]])
    close64(_scao.mesh_scao(v, f, "flat"), [[x[0]] * 3, [x[1]] * 3])
    close64(_scao.mesh_scao(v, f, "smooth"), [[shared, shared, x[0]], [shared, shared, x[1]]])


def test_tetrahedron_ridge_exact_curvature(x64):
    """MODEL.md §3.1 on a closed convex mesh (no boundary), by hand. A regular tetrahedron
    with edge length l = 2 sqrt 2: the angle between two faces' outward normals is
    arccos(-1/3) (their dot is -1/3), a ridge, so beta = +arccos(-1/3) on every edge;
    A = sqrt(3)/4 l^2 = 2 sqrt 3; H = 3 l beta / (4 A) = 3 * 2 sqrt 2 * beta / (8 sqrt 3)
    = (sqrt 6 / 4) arccos(-1/3) = 1.170...; x = lambda H with lambda = 0.02 * |(2, 2, 2)|;
    ao = 1 + k_r x (convex)."""
    v = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])
    f = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    for a, b, c in f:  # outward winding: cross(b - a, c - a) points away from the centre
        assert np.cross(v[b] - v[a], v[c] - v[a]) @ (v[a] + v[b] + v[c]) > 0
    want = math.sqrt(6.0) / 4.0 * math.acos(-1.0 / 3.0)
    h = _scao.face_curvature(v, _scao.triangle_adjacency(f))
    close64(h, [want] * 4)
    close64(ref.face_curvature(v, f), [want] * 4)
    x = 0.02 * math.sqrt(12.0) * want
    close64(_scao.mesh_scao(v, f, "flat"), np.full((4, 3), x))
    close64(_scao.ambient_occlusion(jnp.asarray(x), 1.7, 0.6), 1 + 0.6 * x)


def test_ambient_occlusion_values(x64):
    """MODEL.md §3.1 ao = (1 + k_r max(x, 0)) / (1 + k_c max(-x, 0)), k_c = 2.5, k_r = 0.4:
    x = -0.3 -> 1 / 1.75 = 0.571428...; x = 0.2 -> 1.08; x = 0 -> 1."""
    close64(_scao.ambient_occlusion(jnp.asarray([-0.3, 0.2, 0.0]), 2.5, 0.4),
            [1 / 1.75, 1.08, 1.0])


# --- MODEL.md §4 alpha-additive compositing ---------------------------------------------

def test_alpha_additive_frame_of_four_particles():
    """MODEL.md §4 C = C_background + Σ_particles Σ_fragments α c, α = density κ(q) f(a) φ,
    c = ρ_s (A_s + I_L lit), through the public prepare/render on
    tests/scenes/formulas_composite.toml (no mesh: lit = 1, opaque depth = far so φ = 1).

    After the one warm-up step (jitter 0): v = u up + b dt up = 0.52 up, so each particle
    is p0 + 0.52 dt up = p0 + 0.026 up; its age is dt (phase 0) or 11 dt (phase 10), its
    radius 0.3 + 0.25 a, its fade f(0.05) = 0.05/0.3 = 1/6 and f(0.55) = 0.45/0.6 = 0.75.
    Every pixel's value is summed here over the 4 billboards by the reference's own ray /
    billboard-plane intersection."""
    scene = jsmoke.load_scene(SCENES / "formulas_composite.toml")
    prep = jsmoke.prepare(scene)
    params = jsmoke.Params.from_scene(scene)
    img = np.asarray(jsmoke.render_jit(params, prep.frame(0), prep.cfg), np.float64)

    sm, r, cam = scene.smoke, scene.render, scene.camera
    L = ref.life_steps(sm.lifetime, r.dt)
    assert L == 20
    slots = ref.slot_positions(sm.center, sm.spacing, *sm.grid)
    pos, vel, k = ref.initial_particles(slots, sm.per_slot, sm.rise_speed, L, r.dt)
    pos, vel = ref.particle_step(pos, vel, np.zeros_like(pos), r.dt, sm.rise_speed, sm.buoyancy,
                                 sm.drag, sm.jitter, sm.spawn_jitter)
    a = ref.age(k, 1, L, r.dt)
    rad, fade = ref.radius_and_fade(a, sm.radius, sm.growth, sm.lifetime, sm.fade_in,
                                    sm.fade_out)
    np.testing.assert_allclose(fade, [1 / 6, 0.75, 1 / 6, 0.75], rtol=1e-12)
    right, up, fwd = ref.look_at(cam.eye, cam.target, cam.up)
    eye = np.asarray(cam.eye, np.float64)
    want = np.zeros((r.height, r.width, 3))
    overlap = 0
    for row in range(r.height):
        for col in range(r.width):
            d = ref.pixel_ray(cam.eye, cam.target, cam.up, cam.fov_deg, r.width, r.height,
                              row, col)
            frags = []
            for i in range(len(pos)):
                _, q, zf = ref.billboard_hit(eye, d, pos[i], rad[i], right, up, fwd)
                frags.append(dict(
                    density=scene.params.density, kappa=ref.kernel(q), fade=fade[i],
                    phi=ref.soft_particle((cam.far - zf) / sm.soft_fade_distance),
                    albedo=sm.albedo, ambient=scene.params.smoke_ambient,
                    intensity=scene.light.intensity, lit=1.0))
            overlap += sum(fr["kappa"] * fr["fade"] > 0 for fr in frags) >= 2
            want[row, col] = ref.composite(r.background, frags)
    assert overlap >= 10          # pixels where two or more billboards add up
    assert (want > np.asarray(r.background) + 0.01).any(axis=-1).sum() > 50
    close32(img, want, atol=2e-6)


def test_eight_bit_encoding():
    """MODEL.md §4 an 8-bit file holds round(255 sat(C)): C = -0.2 -> 0; 0.002 -> round(0.51)
    = 1; 0.61 -> round(155.55) = 156; 0.2 -> 51; 1.3 -> 255 (no ties: the rounding rule of
    halves is not the point here)."""
    got = to_8bit(np.array([[[-0.2, 0.002, 0.61], [0.2, 1.3, 1.0]]], np.float32))
    np.testing.assert_array_equal(got, [[[0, 1, 156], [51, 255, 255]]])
    assert got.dtype == np.uint8


# --- MODEL.md §1 orbiting light, §7.4 frames and steps ---------------------------------

def test_orbiting_light_and_frame_steps():
    """MODEL.md §1 p_L(t) = c + r (cos wt, 0, sin wt) + h up with t = n dt (§7.4), and frame
    f drawn after step warmup + f * steps_per_frame. c = (0.3, 0.1, -0.2), r = 2.5, h = 1.7,
    w = 0.8, dt = 0.05, n = 7: wt = 0.28, cos = 0.9610554383107709, sin = 0.27635564856411376,
    p_L = (0.3 + 2.4026385957769274, 1.8, -0.2 + 0.6908891214102844).
    warmup 3, 4 steps a frame, 3 frames: steps 3, 7, 11."""
    scene = jsmoke.load_scene(None, [
        "light.orbit={center=[0.3, 0.1, -0.2], radius=2.5, height=1.7, angular_speed=0.8}",
        "render.dt=0.05", "render.warmup_steps=3", "render.steps_per_frame=4",
        "render.frames=3"])
    np.testing.assert_allclose(light_position(scene, 7),
                               [2.702638595776927, 1.8, 0.49088912141028435], rtol=1e-12)
    np.testing.assert_array_equal(frame_steps(scene.render), [3, 7, 11])
    np.testing.assert_array_equal(frame_steps(RenderSettings(warmup_steps=5, frames=2)), [5, 6])
