"""The physically based reference (jsmoke reference, Mitsuba 3): the medium's construction
checked by hand in numpy, the export against jsmoke's own formulas where the two must agree
(the light's irradiance at its target, the smoke's transmittance), and the command.

The Mitsuba tests need `pip install -e '.[mitsuba]'` and the system's libLLVM; elsewhere they
skip with the reason, except under CI=true, where a missing Mitsuba fails them. Mitsuba runs
in `jsmoke reference` subprocesses only: Dr.Jit's LLVM and XLA's in one long-lived process
(the test run's) crashed XLA's compilation-cache writes later in the run.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jsmoke import _reference as ref
from jsmoke._mesh import load_meshes
from jsmoke._scene import load_scene

SCENES = Path(__file__).parent / "scenes"
PLANE = SCENES / "reference_plane.toml"
IN_CI = os.environ.get("CI", "").lower() == "true"

def _probe() -> tuple[bool, str]:
    p = subprocess.run([sys.executable, "-c", "from jsmoke._reference import mitsuba; mitsuba()"],
                       capture_output=True, text=True, timeout=120)
    lines = [s for s in p.stderr.strip().splitlines() if s.strip()]
    return p.returncode == 0, (lines[-1] if lines else f"exit {p.returncode}")


MI_OK, MI_WHY = _probe()

needs_mitsuba = pytest.mark.skipif(not MI_OK and not IN_CI, reason=MI_WHY)


def _require():
    if not MI_OK:   # only reached under CI=true: a missing Mitsuba is a failure there
        pytest.fail(f"Mitsuba is required under CI: {MI_WHY}")


# --- the medium, in numpy ------------------------------------------------------------------

def _line_integral(grid: ref.Grid, x: float, y: float) -> float:
    """Optical depth along z through the grid at (x, y), by the voxel sum (nearest column)."""
    i = int((x - grid.lo[0]) / grid.voxel[0])
    j = int((y - grid.lo[1]) / grid.voxel[1])
    return float(grid.sigma_t[:, j, i].astype(np.float64).sum() * grid.voxel[2])


@pytest.mark.parametrize("q", [0.0, 0.5, 0.8])
def test_particle_optical_depth_is_the_billboard_alpha(q):
    # tau along a line at billboard coordinate q = density f kappa(q), kappa = (1 - q^2)^2:
    # the 3D kernel (1 - r^2)^(3/2) with KERNEL_NORM = 8 / (3 pi) projects onto it exactly
    r, dens, fade = 0.5, 0.7, 0.8
    g = ref.voxelise(np.zeros((1, 3)), np.array([r]), np.array([fade]), dens, voxel=r / 120)
    x = q * r + 0.5 * g.voxel[0]    # through a voxel column's centre
    x -= (x - g.lo[0]) % g.voxel[0] - 0.5 * g.voxel[0]
    qq = abs(x) / r
    want = dens * fade * max(1 - qq * qq, 0) ** 2
    assert _line_integral(g, x, 0.5 * g.voxel[1] - (-g.lo[1]) % g.voxel[1] + 0.0) \
        == pytest.approx(want, rel=2e-2, abs=1e-4)


def test_kernel_norm_against_a_wrong_power():
    # the same integral with the 2D kernel's power (2) in 3D projects to (16/15)(1-q^2)^(5/2):
    # not kappa; the chosen power 3/2 is what makes KERNEL_NORM exact
    u = np.linspace(-1, 1, 200001)
    du = u[1] - u[0]
    assert ref.KERNEL_NORM * np.sum((1 - u * u) ** 1.5) * du == pytest.approx(1.0, rel=1e-6)
    assert ref.KERNEL_NORM * np.sum((1 - u * u) ** 2) * du != pytest.approx(1.0, rel=1e-2)


def test_voxels_add_particles_and_skip_dead_ones():
    pos = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [5.0, 5.0, 5.0]])
    g2 = ref.voxelise(pos[:2], np.full(2, 0.4), np.array([1.0, 1.0]), 1.0, voxel=0.05)
    g1 = ref.voxelise(pos[:1], np.full(1, 0.4), np.array([1.0]), 1.0, voxel=0.05,
                      box=ref.Box(g2.lo, g2.hi, ()))
    # a dead particle (fade 0) adds nothing and does not grow the grid's box beyond the box
    g3 = ref.voxelise(pos, np.full(3, 0.4), np.array([1.0, 1.0, 0.0]), 1.0, voxel=0.05,
                      box=ref.Box(g2.lo, g2.hi, ()))
    np.testing.assert_array_equal(g3.sigma_t, g2.sigma_t)
    assert g1.sigma_t.sum() == pytest.approx(g2.sigma_t.sum() / 2, rel=1e-3)


def _trilinear(grid: ref.Grid, points, half_voxel_shift: float = 0.0):
    """sigma_t at world points [M, 3] as Mitsuba's gridvolume reads it: trilinear, value i
    at (i + 0.5) / n of the box (Dr.Jit's Texture3f), clamped at the edges. A nonzero
    `half_voxel_shift` (in voxels) reads it at another convention (corners: -0.5)."""
    s = grid.sigma_t.astype(np.float64)
    u = (points - grid.lo) / grid.voxel - 0.5 - half_voxel_shift      # [M, 3] in x, y, z
    n = np.asarray(s.shape[::-1])
    i0 = np.clip(np.floor(u).astype(int), 0, n - 1)
    i1 = np.clip(i0 + 1, 0, n - 1)
    f = np.clip(u - np.floor(u), 0.0, 1.0)
    f = np.where(u < 0, 0.0, np.where(u > n - 1, 1.0, f))
    out = 0.0
    for cx in (0, 1):
        for cy in (0, 1):
            for cz in (0, 1):
                ix = i1[:, 0] if cx else i0[:, 0]
                iy = i1[:, 1] if cy else i0[:, 1]
                iz = i1[:, 2] if cz else i0[:, 2]
                w = (f[:, 0] if cx else 1 - f[:, 0]) * (f[:, 1] if cy else 1 - f[:, 1]) * \
                    (f[:, 2] if cz else 1 - f[:, 2])
                out = out + w * s[iz, iy, ix]
    return out


def _grid_and_analytic_tau(voxel):
    """Optical depths along 40 rays from a perspective eye at odd angles through four
    overlapping particles of unequal radius and fade: (the analytic density sum f
    kappa(d_i / r_i), d_i the distance from particle i's centre to the ray; the trilinear
    grid's at Mitsuba's convention; the grid's read half a voxel off), each [40]."""
    rng = np.random.default_rng(3)
    pos = np.array([[0.1, 0.9, -0.6], [-0.12, 1.05, -0.75], [0.05, 1.2, -0.5],
                    [0.22, 0.8, -0.9]])
    rad = np.array([0.15, 0.22, 0.12, 0.3])
    fade = np.array([1.0, 0.6, 0.9, 0.35])
    dens = 0.7
    g = ref.voxelise(pos, rad, fade, dens, voxel=voxel)
    eye = np.array([1.3, 1.6, 4.1])
    targets = pos[rng.integers(0, 4, 40)] + rng.uniform(-0.2, 0.2, (40, 3))
    want, got, shifted = [], [], []
    for tgt in targets:
        d = (tgt - eye) / np.linalg.norm(tgt - eye)
        v = pos - eye
        dist2 = np.maximum(np.sum(v * v, 1) - (v @ d) ** 2, 0.0) / rad ** 2
        want.append(dens * np.sum(fade * np.maximum(1 - dist2, 0) ** 2))
        t0 = np.linalg.norm(tgt - eye) - 1.0     # the ray's stretch through the grid's box
        x = eye + (t0 + (np.arange(4000) + 0.5) / 4000 * 2.0)[:, None] * d
        got.append(_trilinear(g, x).sum() * 2.0 / 4000)
        shifted.append(_trilinear(g, x, -0.5).sum() * 2.0 / 4000)
    return tuple(map(np.asarray, (want, got, shifted)))


def test_grid_line_integrals_along_oblique_rays_are_the_billboards_tau():
    # fine voxels (the smallest radius / 10): the optical depth Mitsuba integrates through
    # the trilinear grid is the billboards' tau line by line; values read at voxel corners
    # instead of centres (half a voxel off) would miss by far more than the bar
    want, got, shifted = _grid_and_analytic_tau(0.012)
    hit = want > 0.05
    assert hit.sum() >= 25
    np.testing.assert_allclose(got[hit], want[hit], rtol=0.05, atol=0.01)
    assert got[hit].sum() == pytest.approx(want[hit].sum(), rel=0.005)
    assert np.max(np.abs(shifted[hit] - want[hit]) / want[hit]) > 0.2


def test_default_voxels_keep_tau_on_average_not_line_by_line():
    # the export's default (the smallest live radius / VOXELS_PER_RADIUS = 2.5 voxels): the
    # trilinear reconstruction blurs a puff of 2.5 voxels a radius by about a voxel, so a
    # line through the smallest one misses by up to ~60% (measured 58%, RMS 18% over these
    # lines), while the sum over the lines keeps within ~5% (it conserves each puff's
    # mass). In the default scene, many larger puffs overlapping, the grid's tau is within
    # 1% of the analytic one over the smoke pixels (README, "Fitting to a physically based
    # reference").
    want, got, _ = _grid_and_analytic_tau(None)
    hit = want > 0.05
    assert got[hit].sum() == pytest.approx(want[hit].sum(), rel=0.07)
    rel = np.abs(got[hit] / want[hit] - 1)
    assert rel.max() < 0.8


def test_notes_say_how_many_bounces_the_reference_has():
    scene = load_scene(PLANE)
    smoke_note = lambda depth: [n for n in ref.scene_notes(scene, None, depth)
                                if n.startswith("smoke:")][0]
    assert "multiple scattering" in smoke_note(16)
    assert "single scattering only" in smoke_note(2)
    assert "no scattering" in smoke_note(1)


def test_medium_box_takes_in_the_meshes_that_reach_into_it():
    scene = load_scene(PLANE)
    mesh = load_meshes(scene.meshes, scene.render.scao_mode, scene.path)
    pos = np.array([[0.0, 1.0, 0.0]])
    near = ref.medium_box(pos, np.array([0.6]), mesh)     # reaches the backdrop at z = -0.5
    far = ref.medium_box(pos, np.array([0.2]), mesh)
    assert near.parts == (0,) and far.parts == ()
    assert near.lo[0] <= -3.0 and near.hi[0] >= 3.0       # the whole backdrop is inside
    assert far.hi[0] < 1.0


# --- Mitsuba -------------------------------------------------------------------------------

class _Out:
    def __init__(self, target, noise, meta):
        self.target, self.noise, self.meta = target, noise, meta


def _render(tmp_path, sets=(), spp=64, batches=4):
    """`jsmoke reference` of the plane scene (seed 1, max depth 8): target [1, H, W, 3],
    noise [1, H, W, 3] and the metadata."""
    out = tmp_path / f"ref{abs(hash(tuple(sets))) % 10**8}.npy"
    cmd = [sys.executable, "-m", "jsmoke", "reference", str(PLANE), "-o", str(out), "--spp",
           str(spp), "--batches", str(batches), "--seed", "1", "--max-depth", "8", "-q"]
    for x in sets:
        cmd += ["--set", x]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    return _Out(np.load(out)[None], np.load(out.with_name(out.stem + ".noise.npy"))[None],
                json.loads(out.with_suffix(".json").read_text()))


@needs_mitsuba
def test_irradiance_matches_at_the_light_target(tmp_path):
    # no smoke, no ambient, a plane facing the light: at the pixel looking at the light's
    # target Mitsuba's diffuse plane gives jsmoke's rho I_L (N.L = 1), the intensity export
    # pi I_L d0^2 undone by the BSDF's 1/pi and the 1/d0^2 falloff
    _require()
    from jsmoke._camera import pixel_rays
    from jsmoke._setup import camera_view
    scene = load_scene(PLANE, ["params.density=0.0"])
    out = _render(tmp_path, ["params.density=0.0"], spp=128)
    # the expected radiance of each pixel centre's point x on the plane z = -0.5:
    # rho I_L (d0 / |x - p_L|)^2 cos(theta), d0 = |target - p_L|
    view = camera_view(scene)
    rays = np.asarray(pixel_rays(view, 32, 32), np.float64)
    eye = np.asarray(view.eye, np.float64)
    x = eye + rays * ((-0.5 - eye[2]) / rays[..., 2])[..., None]
    p_light = np.asarray(scene.light.position)
    d0 = np.linalg.norm(np.asarray(scene.light.target) - p_light)
    to_light = p_light - x
    d = np.linalg.norm(to_light, axis=-1)
    shade = (d0 / d) ** 2 * (to_light[..., 2] / d)
    want = shade[..., None] * (np.array([0.6, 0.5, 0.4]) * np.array([1.0, 0.9, 0.8]))
    c = slice(12, 20)          # the central 8 x 8 pixels (all on the plane)
    np.testing.assert_allclose(out.target[0, c, c].mean((0, 1)), want[c, c].mean((0, 1)),
                               rtol=0.03)
    assert np.all(out.noise >= 0) and out.meta["spp"] == 128


@needs_mitsuba
def test_transmittance_matches_the_over_rung(tmp_path):
    # black smoke (albedo 0) in front of the lit plane: Mitsuba's image over the smoke-free
    # one is the medium's transmittance; jsmoke's over rung says exp(-density sum kappa f)
    # (the plane lies beyond the soft-particle fade distance, and the puff's shadow misses
    # the plane, so that the light's path is clear)
    _require()
    from jsmoke._prepare import prepare
    scene = load_scene(PLANE)
    clear = _render(tmp_path, ["params.density=0.0"])
    smoky = _render(tmp_path)
    # Mitsuba's pixels are area means, jsmoke's centre samples: the model's transmittance is
    # averaged over 4 x 4 samples of each pixel (a 128 x 128 render), as exp is not linear
    big = load_scene(PLANE, ["render.width=128", "render.height=128"])
    cov = np.asarray(prepare(big).frames.smoke.coverage_sum[0], np.float64)
    t_model = np.exp(-scene.params.density * cov).reshape(32, 4, 32, 4).mean((1, 3))
    t_ref = smoky.target[0].mean(-1) / np.maximum(clear.target[0].mean(-1), 1e-6)
    covered = t_model < 0.9
    assert covered.sum() > 20, "the puff covers too few pixels to test"
    assert t_ref[covered].mean() == pytest.approx(t_model[covered].mean(), abs=0.02)
    # the puff's shape, pixel by pixel (Monte Carlo noise of ~0.05 a pixel at this spp)
    assert np.corrcoef(t_ref[covered], t_model[covered])[0, 1] > 0.8
    # and the medium is not the billboards' coverage at twice or half the density
    for wrong in (0.5, 2.0):
        t_wrong = np.exp(-wrong * scene.params.density * cov).reshape(32, 4, 32, 4).mean((1, 3))
        assert abs(t_ref[covered].mean() - t_wrong[covered].mean()) > 0.05


@needs_mitsuba
def test_reference_command_writes_target_noise_and_metadata(tmp_path):
    _require()
    out = tmp_path / "ref.npy"
    p = subprocess.run([sys.executable, "-m", "jsmoke", "reference", str(PLANE), "-o", str(out),
                        "--spp", "8", "--batches", "2", "--max-depth", "4", "-q"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    target = np.load(out)
    noise = np.load(tmp_path / "ref.noise.npy")
    meta = json.loads((tmp_path / "ref.json").read_text())
    assert target.shape == noise.shape == (32, 32, 3)
    assert np.all(np.isfinite(target)) and noise.max() > 0
    assert meta["spp"] == 8 and meta["batches"] == 2 and meta["seconds"][0] > 0
    assert math.isclose(meta["noise_rms"], float(np.sqrt(np.mean(noise.astype(np.float64) ** 2))),
                        rel_tol=1e-5)


def test_reference_command_refuses_bad_arguments(tmp_path):
    for extra, words in ((["--spp", "0"], "--spp must be >= 1"),
                         (["--batches", "1"], "--batches must be >= 2"),
                         (["-o", str(tmp_path / "x.png")], ".npy")):
        args = ["-o", str(tmp_path / "r.npy")] + extra if extra[0] != "-o" else extra
        p = subprocess.run([sys.executable, "-m", "jsmoke", "reference", str(PLANE), *args],
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, p.stderr
        assert words in p.stderr and p.stderr.count("\n") == 1, p.stderr
