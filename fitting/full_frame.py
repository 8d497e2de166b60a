"""The whole frame fitted to the physically based reference, the meshes' parameters free, and
where the residual that is left comes from.

    python fitting/full_frame.py [--out docs] [--reference data/references/default_128.npy]

The default scene at 128 x 128 on the rung the committed references choose (over + opacity
+ falloff, one-sided soft weight), every parameter free (the smoke's and the meshes' SCAO
constants), fitted by `jsmoke fit` to the reference over the whole frame (no mask, no
plate; weighted by the reference's noise; no auto-freeze: a parameter the images do not
constrain is reported at the value the solve left it, not refitted from its start). The
fitted model is then split as the residual is: pixels with smoke (coverage sum >= 0.3, as
`--mask smoke`) and pixels without; and the model's meshes alone (density 0) against the
reference's clean plate (the same path-traced view without smoke), which is the meshes'
own model error (SCAO against true ambient occlusion, interreflected light, and the
specular and rim terms the export drops), beside the smoke's. Twice: with the scene's
materials, and with every mesh's specular and rim off, as the reference's diffuse BSDFs
are. Writes full_frame.json and full_frame.png (one row a case: reference | fit |
|fit - reference| x 10 | |meshes - plate| x 10) to --out.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RUNG = ['render.soft_weight="one_sided"', 'smoke.blend="over"',
        'light.falloff="inverse_square"', 'smoke.shadows="opacity"']
SIZE = ["render.width=128", "render.height=128"]


def rms(a, w=None) -> float:
    a = np.asarray(a, np.float64)
    if w is None:
        return float(np.sqrt(np.mean(a ** 2)))
    w = np.broadcast_to(np.asarray(w, bool)[..., None], a.shape)
    return float(np.sqrt(np.mean(a[w] ** 2)))


def matte(scene) -> list[str]:
    """Overrides that drop every mesh's specular and rim terms, which the reference's
    diffuse BSDFs do not have."""
    return [line for i in range(len(scene.meshes))
            for line in (f"mesh.{i}.specular=0", f"mesh.{i}.rim=[0, 0, 0]")]


def fit_case(ref: Path, overrides: list[str], max_steps: int) -> tuple[dict, float]:
    """(`jsmoke fit`'s report, wall seconds) for the whole frame, every parameter free."""
    sets = [a for s in overrides for a in ("--set", s)]
    with tempfile.TemporaryDirectory() as tmp:
        rep_path = Path(tmp) / "report.json"
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "jsmoke", "fit", *sets, "--target", str(ref), "-q",
               "--no-auto-freeze", "--max-steps", str(max_steps), "--report", str(rep_path)]
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        print(done.stdout)
        if not rep_path.is_file():      # no fit at all (a failed fit still writes its report)
            raise SystemExit(f"full_frame: jsmoke fit failed:\n{done.stderr}")
        return json.loads(rep_path.read_text()), wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reference", default=str(ROOT / "data/references/default_128.npy"))
    ap.add_argument("--out", default=str(ROOT / "docs"))
    ap.add_argument("--max-steps", type=int, default=300)
    args = ap.parse_args(argv)
    ref = Path(args.reference)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    import imageio.v3 as iio
    import matplotlib

    import jsmoke
    from jsmoke._color import display
    from jsmoke._render import render_params
    from jsmoke._weights import smoke_mask
    from jsmoke.cli._fit import _labelled

    target = np.load(ref).reshape(-1, 128, 128, 3)
    noise = np.load(ref.with_name(ref.stem + ".noise.npy")).reshape(target.shape)
    plate = np.load(ref.with_name(ref.stem + "_plate.npy")).reshape(target.shape)
    base = jsmoke.load_scene(None, SIZE + RUNG)
    cases = {"the scene's materials": SIZE + RUNG,
             "specular and rim off (the reference's materials)": SIZE + RUNG + matte(base)}
    mag = lambda d: matplotlib.colormaps["magma"](np.clip(10 * np.abs(d).mean(-1), 0, 1))[..., :3]
    results, tiles = {}, []
    for name, overrides in cases.items():
        report, wall = fit_case(ref, overrides, args.max_steps)
        scene = jsmoke.load_scene(None, overrides)
        prep = jsmoke.prepare(scene)
        fitted = {k: float(v) for k, v in report["params_fit"].items()}
        model = np.asarray(render_params(prep, fitted))
        meshes = np.asarray(render_params(prep, dict(fitted, density=0.0)))
        smoke = np.asarray(smoke_mask(prep.frames.smoke.coverage_sum)) > 0
        clear = ~smoke
        resid = model - target
        rows = {
            "whole frame": (rms(resid), rms(noise)),
            "smoke pixels": (rms(resid, smoke), rms(noise, smoke)),
            "pixels without smoke": (rms(resid, clear), rms(noise, clear)),
            "the model's meshes (density 0) against the plate, pixels without smoke":
                (rms(meshes - plate, clear), None),
            "the same, smoke pixels": (rms(meshes - plate, smoke), None),
        }
        ss = resid ** 2
        share_clear = float(ss[np.broadcast_to(clear[..., None], ss.shape)].sum() / ss.sum())
        # each mesh's pixels: those whose colour moves when its albedo is zeroed
        parts = {}
        for i, m in enumerate(scene.meshes):
            dark = jsmoke.prepare(jsmoke.load_scene(None, overrides + [
                f"mesh.{i}.albedo=[0, 0, 0]", f"mesh.{i}.rim=[0, 0, 0]"]))
            px = np.abs(np.asarray(render_params(dark, dict(fitted, density=0.0)))
                        - meshes).max(-1) > 0
            parts[m.name or f"mesh {i}"] = float(ss[px].sum() / ss.sum())
        results[name] = dict(
            overrides=overrides, fit_wall_s=wall, converged=report.get("converged"),
            failure=report.get("failure"), steps=report.get("num_steps"),
            params_fitted=report.get("params_fitted"), params_fit=fitted,
            unidentifiable=(report.get("identifiability") or {}).get("unidentifiable"),
            rmse={k: v[0] for k, v in rows.items()},
            noise_rms={k: v[1] for k, v in rows.items() if v[1] is not None},
            share_of_squared_residual_without_smoke=share_clear,
            share_of_squared_residual_by_mesh=parts,
            smoke_pixels=int(smoke.sum()), pixels=int(smoke.size))
        color = scene.color()
        tiles.append(np.concatenate([display(target[0], color), display(model[0], color),
                                     mag(resid[0]), mag((meshes - plate)[0])], 1))
        print(f"{name}: fit {wall:.1f} s wall, converged {report.get('converged')}, "
              f"steps {report.get('num_steps')}; {report.get('failure') or ''}")
        print("fitted: " + ", ".join(f"{k} {v:.4g}" for k, v in fitted.items()))
        print("| pixels | RMSE | noise RMS |\n| --- | --- | --- |")
        for k, (e, n) in rows.items():
            print(f"| {k} | {e:.4f} | {'' if n is None else f'{n:.4f}'} |")
        print(f"share of the squared residual on pixels without smoke: {share_clear:.2f} "
              f"({int(clear.sum())} of {clear.size} pixels); by mesh: "
              + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()) + "\n")
    (out / "full_frame.json").write_text(json.dumps(dict(
        reference=str(ref.relative_to(ROOT)), cases=results), indent=1))
    img = np.repeat(np.repeat(np.concatenate(tiles, 0), 2, 0), 2, 1)
    img = np.round(255 * np.clip(img, 0, 1)).astype(np.uint8)
    labels = ["reference", "fit (whole frame)", "|fit - reference| x10",
              "|meshes - plate| x10"]
    iio.imwrite(out / "full_frame.png", _labelled(img, labels, img.shape[1] // 4))
    print(f"wrote {out / 'full_frame.json'} and {out / 'full_frame.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
