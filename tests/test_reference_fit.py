"""Fits to the committed physically based references (data/references/, Mitsuba 3 volpath;
no Mitsuba needed here): the model ladder on the default scene at its density and at 4x,
with the smoke mask, the references' noise and their clean plate.

What is asserted is what must hold (docs/MODEL.md 9, README "Fitting to a physically based
reference"): the additive rung is reported as the wrong model (its density collapses and its
smoke-pixel RMSE stays far above the noise); the chosen rung absorbs, shadows itself and
scatters the light of the surfaces around it (bounce, MODEL.md 8.7), comes within 1.5x (1x
density) and 2x (4x) of the noise floor, and its density lies within 10% (1x) and 20% (4x)
of the density built into the medium. Measured: 1x, 1.26x the noise, density 7.8% low; 4x,
1.19x, 0.4% high. The rungs without bounce get the density 24-35% low: on a reference that
has only the light path they have (the point light scattered once, `default_64_single`) the
same rung gets it within 5%, and the light paths they lack are measured one by one in
README "Fitting to a physically based reference" and docs/MODEL.md 9.2. The ladder starts
the shadow's softness at 0.3, the hard side where these images leave it unpinned (the
scene file's note), and the bounce rung holds it there (auto-frozen): from 0.9 its LM
spends its steps walking it down. The density does not hang on that value (held at 0.1,
0.3 or 0.6: 0.0323 at 1x; 0.1405-0.1410 at 4x), which one test checks at 0.6.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
REFS = ROOT / "data" / "references"
BASE = ["--set", "render.width=128", "--set", "render.height=128",
        "--set", "render.soft_weight=one_sided"]

CASES = {
    # name: (target, density built into the medium, bound on the chosen rung's ratio, bound
    # on its density's relative error): the bounds of what must hold (README "Fitting to a
    # physically based reference"); measured 1.26x and -7.8%, 1.19x and +0.4%
    "1x": ("default_128.npy", 0.035, 1.5, 0.10),
    "4x": ("default_128_x4.npy", 0.14, 2.0, 0.20),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def ladder(request, tmp_path_factory):
    target, density, bound, off = CASES[request.param]
    report = tmp_path_factory.mktemp("ladder") / "ladder.json"
    p = subprocess.run(
        [sys.executable, "-m", "jsmoke", "fit", *BASE, "--set", f"params.density={density}",
         "--target", str(REFS / target), "--plate", str(REFS / "default_128_plate.npy"),
         "--mask", "smoke", "--ladder", "--max-steps", "100", "--init", "softness=0.3",
         "--report", str(report)],
        capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr
    assert "chosen:" in p.stdout
    return json.loads(report.read_text()), density, bound, off


def test_the_additive_rung_is_the_wrong_model(ladder):
    rep, density, _, _ = ladder
    rungs = {r["rung"]: r for r in rep["rungs"]}
    for name in ("additive", "additive + falloff"):
        r = rungs[name]
        # additive smoke can only add light: against smoke that darkens, its best fit
        # deletes the smoke, and the residual stays several times the noise
        assert r["params"]["density"] < 1e-3 * density, r
        assert r["smoke_ratio"] > 4.0, r
        assert rep["chosen"] != name


def test_the_chosen_rung_reaches_the_noise_floor(ladder):
    rep, density, bound, off = ladder
    rungs = {r["rung"]: r for r in rep["rungs"]}
    chosen = rungs[rep["chosen"]]
    # the smoke absorbs, shadows itself and scatters the surfaces' light: without that light
    # the density is 24-35% low (MODEL.md 9.2), with it inside the bounds
    assert chosen["rung"] == "over + opacity + falloff + bounce", rep["chosen"]
    assert chosen["usable"] and chosen["params"]["bounce_gain"] > 0.1, chosen
    assert chosen["smoke_ratio"] < rungs["over + opacity + falloff"]["smoke_ratio"]
    assert chosen["smoke_ratio"] <= bound, chosen
    assert abs(chosen["params"]["density"] / density - 1.0) < off, chosen
    # and every absorbing rung beats both additive ones by far
    ratios = {r["rung"]: r["smoke_ratio"] for r in rep["rungs"]}
    assert max(v for k, v in ratios.items() if k.startswith("over")) < \
        0.5 * min(v for k, v in ratios.items() if k.startswith("additive"))


def test_the_bounce_rungs_density_does_not_hang_on_the_held_softness(tmp_path):
    # the ladder's bounce rung holds softness at its start (0.3: the images leave it
    # unpinned); held at the scene's 0.6 instead, the density is the same to 1% (measured
    # 0.0323 at 0.1, 0.3 and 0.6) and still within the bound
    report = tmp_path / "bounce.json"
    p = subprocess.run(
        [sys.executable, "-m", "jsmoke", "fit", *BASE, "--set", "smoke.blend=over", "--set",
         "light.falloff=inverse_square", "--set", "smoke.shadows=opacity", "--set",
         "smoke.bounce=0.0625", "--set", "params.softness=0.6", "--target",
         str(REFS / "default_128.npy"), "--plate", str(REFS / "default_128_plate.npy"),
         "--mask", "smoke", "--params", "density,smoke_ambient,lit_gain,bounce_gain",
         "--max-steps", "100", "--report", str(report), "-q"],
        capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    rep = json.loads(report.read_text())
    assert rep["result"] == "successful", rep["failure"]
    assert rep["params_fit"]["density"] == pytest.approx(0.035, rel=0.10), rep["params_fit"]
    assert rep["noise_floor"]["smoke_ratio"] < 1.5, rep["noise_floor"]


def test_opacity_shadows_lower_the_residual(ladder):
    rep, _, _, _ = ladder
    ratio = {r["rung"]: r["smoke_ratio"] for r in rep["rungs"]}
    assert ratio["over + opacity + falloff"] < ratio["over + falloff"]
    assert ratio["over + opacity"] < ratio["over"]


def test_single_scattered_point_light_gives_the_built_density(tmp_path):
    # the one light path the model has exactly (docs/MODEL.md 9.2): the point light alone
    # (no environment), scattered once (max depth 2; its plate the same). The rung the
    # references choose recovers the medium's density and the isotropic phase's 1/4 as the
    # lit gain; measured on this reference (1024 spp) 0.0345 (-1%) and 0.267 (+7%), 1.35x
    # the noise (at 256 spp, fitting/density_bias.py: 0.0344 and 0.254). With the environment or
    # multiple scattering the same fit is 15-30% low (README), so this is what pins the
    # export (kernel, voxels, light intensity, falloff) and the model's light path to each
    # other.
    report = tmp_path / "single.json"
    p = subprocess.run(
        [sys.executable, "-m", "jsmoke", "fit", "--set", "render.width=64", "--set",
         "render.height=64", "--set", "render.soft_weight=one_sided", "--set",
         "smoke.blend=over", "--set", "light.falloff=inverse_square", "--set",
         "smoke.shadows=opacity", "--set", "params.scao_ambient=0", "--set",
         "params.smoke_ambient=0", "--target", str(REFS / "default_64_single.npy"),
         "--plate", str(REFS / "default_64_single_plate.npy"), "--mask", "smoke",
         "--params", "density,lit_gain", "--max-steps", "100", "--report", str(report), "-q"],
        capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    rep = json.loads(report.read_text())
    fit = rep["params_fit"]
    assert rep["result"] == "successful", rep["failure"]
    assert fit["density"] == pytest.approx(0.035, rel=0.05), fit
    assert fit["lit_gain"] == pytest.approx(0.25, rel=0.10), fit
    assert rep["noise_floor"]["smoke_ratio"] < 1.5, rep["noise_floor"]


@pytest.mark.parametrize("args, words", [
    (["--noise", str(REFS / "orbit_128.noise.npy")], "expected shape (128, 128, 3) or (1,"),
    (["--mask", str(REFS / "default_128.json")], "use a .npy, .png or .jpg file"),
    (["--plate", str(REFS / "orbit_128_plate.npy")], "plate: expected shape"),
])
def test_bad_noise_mask_plate_are_one_line_errors(args, words):
    p = subprocess.run([sys.executable, "-m", "jsmoke", "fit", *BASE[:4], "--target",
                        str(REFS / "default_128.npy"), "--max-steps", "1", "-q", *args],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr
    assert words in p.stderr and p.stderr.count("\n") == 1, p.stderr


def test_plate_needs_a_target():
    p = subprocess.run([sys.executable, "-m", "jsmoke", "fit", "--plate",
                        str(REFS / "default_128_plate.npy")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--plate goes with --target" in p.stderr, p.stderr


def test_density_profile_finds_the_built_density_where_the_model_is_exact(tmp_path):
    # fitting/density_profile.py solves the smoke ambient and lit gain linearly at each
    # density; on the reference with only the model's light path (the point light scattered
    # once) its least must be the medium's density and its lit gain the isotropic phase's
    # 1/4, as the LM fit's above (measured: 0.0353, g 0.276, A_s -0.002)
    import csv
    import importlib.util
    spec = importlib.util.spec_from_file_location("density_profile",
                                                  ROOT / "fitting" / "density_profile.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--size", "64", "--target", str(REFS / "default_64_single.npy"),
                     "--plate", str(REFS / "default_64_single_plate.npy"), "--terms", "",
                     "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader((tmp_path / "profile.csv").read_text().splitlines()))
    assert {r["terms"] for r in rows} == {"model"} and len(rows) == len(mod.GRID)
    i = min(range(len(rows)), key=lambda k: float(rows[k]["ratio"]))
    d = mod.least([{k: float(v) for k, v in r.items() if k in ("density", "ratio")}
                   for r in rows], i)
    assert d == pytest.approx(0.035, rel=0.05), rows
    assert float(rows[i]["lit_gain"]) == pytest.approx(0.25, rel=0.15), rows[i]
    assert abs(float(rows[i]["smoke_ambient"])) < 0.02, rows[i]
    assert float(rows[i]["ratio"]) < 1.5, rows[i]
