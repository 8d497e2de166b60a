"""Fits to the committed physically based references (data/references/, Mitsuba 3 volpath;
no Mitsuba needed here): the model ladder on the default scene at its density and at 4x,
with the smoke mask, the references' noise and their clean plate.

What is asserted is what the ladder measures today (docs/MODEL.md 9, README "Fitting to a
physically based reference"): the additive rung is reported as the wrong model (its density
collapses and its smoke-pixel RMSE stays far above the noise), the chosen rung absorbs and
shadows itself and comes within 1.5x (1x density) and 2x (4x) of the noise floor, and its
density lies within 40% of the density built into the medium. Measured: 1x, over + opacity
+ falloff, 1.36x the noise, density 26% low; 4x, over + opacity, 1.29x, 35% low (with
falloff 1.29x, 24% low). The density's bias is the model's, not the fit's: README "Fitting
to a physically based reference" says what is known of it.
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
    # name: (target, density built into the medium, bound on the chosen rung's ratio)
    "1x": ("default_128.npy", 0.035, 1.5),
    "4x": ("default_128_x4.npy", 0.14, 2.0),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def ladder(request, tmp_path_factory):
    target, density, bound = CASES[request.param]
    report = tmp_path_factory.mktemp("ladder") / "ladder.json"
    p = subprocess.run(
        [sys.executable, "-m", "jsmoke", "fit", *BASE, "--set", f"params.density={density}",
         "--target", str(REFS / target), "--plate", str(REFS / "default_128_plate.npy"),
         "--mask", "smoke", "--ladder", "--max-steps", "100", "--report", str(report)],
        capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr
    assert "chosen:" in p.stdout
    return json.loads(report.read_text()), density, bound


def test_the_additive_rung_is_the_wrong_model(ladder):
    rep, density, _ = ladder
    rungs = {r["rung"]: r for r in rep["rungs"]}
    for name in ("additive", "additive + falloff"):
        r = rungs[name]
        # additive smoke can only add light: against smoke that darkens, its best fit
        # deletes the smoke, and the residual stays several times the noise
        assert r["params"]["density"] < 1e-3 * density, r
        assert r["smoke_ratio"] > 4.0, r
        assert rep["chosen"] != name


def test_the_chosen_rung_reaches_the_noise_floor(ladder):
    rep, density, bound = ladder
    chosen = {r["rung"]: r for r in rep["rungs"]}[rep["chosen"]]
    assert "opacity" in chosen["rung"] and "over" in chosen["rung"]
    assert chosen["smoke_ratio"] <= bound, chosen
    assert abs(chosen["params"]["density"] / density - 1.0) < 0.40, chosen
    # and every absorbing rung beats both additive ones by far
    ratios = {r["rung"]: r["smoke_ratio"] for r in rep["rungs"]}
    assert max(v for k, v in ratios.items() if k.startswith("over")) < \
        0.5 * min(v for k, v in ratios.items() if k.startswith("additive"))


def test_opacity_shadows_lower_the_residual(ladder):
    rep, _, _ = ladder
    ratio = {r["rung"]: r["smoke_ratio"] for r in rep["rungs"]}
    assert ratio["over + opacity + falloff"] < ratio["over + falloff"]
    assert ratio["over + opacity"] < ratio["over"]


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
