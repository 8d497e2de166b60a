"""Why fits to the Mitsuba reference get the smoke's density wrong: one effect at a time.

    pip install -e '.[mitsuba]'     # and the system's libLLVM, e.g. apt-get install libllvm19
    python fitting/density_bias.py [--out DIR] [--size 64]

The default scene at 64 x 64, path traced by `jsmoke reference` with the light paths cut
down one effect at a time: black smoke (albedo 0: transmittance and the smoke's shadow on
the meshes only) under the environment and the point light, each alone; smoke that
scatters once (`--max-depth 2`: no interreflection, no multiple scattering) under the point
light alone and with the environment; smoke that scatters many times (`--max-depth 16`, the
committed references' setting) under the point light alone and with the environment. Each
reference has its own clean plate (the same lighting and depth, density 0), and each is
fitted by the rung the committed references choose (over + opacity + falloff, one-sided
soft weight, smoke mask, the reference's noise, the plate): the density against the 0.035
built into the medium says which effect biases it, and by how much.

Renders that exist in DIR are reused (the same command gives the same file: fixed seeds).
On a 2-core CPU shared with other work the renders took 21 minutes, the seven fits 8.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DENSITY = 0.035
BLACK = "smoke.albedo=[0,0,0]"
NO_ENV = "params.scao_ambient=0"
NO_LIGHT = "light.intensity=[0,0,0]"
RUNG = ['render.soft_weight="one_sided"', 'smoke.blend="over"',
        'light.falloff="inverse_square"', 'smoke.shadows="opacity"']

#: name -> (what it isolates, reference --set lines, max depth, spp, plate name, fitted
#: parameters, the model's extra --set lines)
CASES = {
    "absorber": ("black smoke, environment + light", [BLACK], 16, 512, "plate",
                 "density", [BLACK]),
    "absorber_env": ("black smoke, environment only", [BLACK, NO_LIGHT], 16, 256,
                     "plate_env", "density", [BLACK, NO_LIGHT]),
    "absorber_light": ("black smoke, light only", [BLACK, NO_ENV], 16, 256, "plate_light",
                       "density", [BLACK, NO_ENV]),
    "single_light": ("single scattering, light only", [NO_ENV], 2, 256, "plate_light_d2",
                     "density,lit_gain", [NO_ENV, "params.smoke_ambient=0"]),
    "single": ("single scattering, environment + light", [], 2, 512, "plate_d2",
               "density,smoke_ambient,lit_gain", []),
    "multiple_light": ("multiple scattering, light only", [NO_ENV], 16, 256, "plate_light",
                       "density,smoke_ambient,lit_gain", [NO_ENV]),
    "multiple": ("multiple scattering, environment + light (as committed)", [], 16, 512,
                 "plate", "density,smoke_ambient,lit_gain", []),
}

#: plate name -> (reference --set lines, max depth, spp)
PLATES = {
    "plate": ([], 16, 1024),
    "plate_d2": ([], 2, 1024),
    "plate_env": ([NO_LIGHT], 16, 512),
    "plate_light": ([NO_ENV], 16, 512),
    "plate_light_d2": ([NO_ENV], 2, 512),
}


def _sets(lines):
    return [a for s in lines for a in ("--set", s)]


def _reference(out: Path, sets, depth, spp, size):
    if out.exists():
        return
    cmd = [sys.executable, "-m", "jsmoke", "reference", "-o", str(out), "--spp", str(spp),
           "--max-depth", str(depth), "-q",
           *_sets([f"render.width={size}", f"render.height={size}", *sets])]
    print(" ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


def _fit(target: Path, plate: Path, names: str, sets, size, report: Path) -> dict:
    cmd = [sys.executable, "-m", "jsmoke", "fit", "--target", str(target), "--plate",
           str(plate), "--mask", "smoke", "--params", names, "--max-steps", "200",
           "--report", str(report), "-q",
           *_sets([f"render.width={size}", f"render.height={size}", *RUNG, *sets])]
    subprocess.run(cmd, check=False, cwd=ROOT, capture_output=True, text=True)
    return json.loads(report.read_text())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="density-bias", help="where the renders and reports go")
    ap.add_argument("--size", type=int, default=64, help="image width and height")
    ap.add_argument("--only", action="append", choices=sorted(CASES), default=None)
    args = ap.parse_args(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.only or CASES:
        what, sets, depth, spp, plate, names, model = CASES[name]
        psets, pdepth, pspp = PLATES[plate]
        _reference(out / f"{plate}.npy", psets + ["params.density=0"], pdepth, pspp, args.size)
        _reference(out / f"{name}.npy", sets, depth, spp, args.size)
        rep = _fit(out / f"{name}.npy", out / f"{plate}.npy", names, model, args.size,
                   out / f"{name}.fit.json")
        fitted = {k: rep["params_fit"][k] for k in rep["params_fitted"]}
        rows.append((what, fitted, rep["noise_floor"]["smoke_ratio"], rep["result"]))
        print(f"{what}: {rep['result']}, "
              + ", ".join(f"{k} {v:.4g}" for k, v in fitted.items())
              + f" (density {fitted['density'] / DENSITY - 1:+.0%}), smoke RMSE / noise "
              f"{rep['noise_floor']['smoke_ratio']:.2f}", flush=True)
    print("\n| light paths | density (built 0.035) | lit gain | smoke ambient | RMSE / noise |")
    print("|---|---|---|---|---|")
    for what, fitted, ratio, _ in rows:
        d = fitted["density"]
        print(f"| {what} | {d:.4f} ({d / DENSITY - 1:+.0%}) | "
              f"{fitted.get('lit_gain', float('nan')):.3f} | "
              f"{fitted.get('smoke_ambient', float('nan')):.3f} | {ratio:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
