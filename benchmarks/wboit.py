"""docs/wboit.png: weighted blended OIT (blend = "wboit", MODEL.md 8.6) against the exact
sorted rung (blend = "over", 8.1) on the default scene, for error and speed.

    python benchmarks/wboit.py [--size 256] [--repeats 10] [--rounds 3] [--out docs/wboit.png]
                               [--set k=v]

For each case (the default scene at its density, at 4x, and at 4x with opacity shadow maps,
falloff and the one-sided weight, the rung the ladder chooses) and each blend: the JAX
forward frame and the forward frame + 5 Jacobian columns (jax.jacfwd, what an LM step
costs) from a prepared scene, the GL frame (particles, shadow, opacity, mesh, smoke,
readback) and its smoke pass, and the device frame loop's step (`jsmoke render --loop`,
which builds the fragments, and for over sorts them, every frame; with opacity maps, their
layers too):
medians after warm-up and block_until_ready, compile apart,
the two blends timed in turn `rounds` times (the median of all), as the machine's load
drifts; and the error of wboit against over (RMSE and PSNR over the frame, and RMSE over the
pixels the smoke covers, R < 0.99), from each back end. Writes the chart and a JSON of the
numbers beside it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DENSITY = 0.035          # the default scene's [params] density
CASES = (
    ("default", []),
    ("4x density", [f"params.density={4 * DENSITY}"]),
    ("4x, opacity\nshadows, falloff", [
        f"params.density={4 * DENSITY}", 'smoke.shadows="opacity"',
        'light.falloff="inverse_square"', 'render.soft_weight="one_sided"',
        "params.lit_gain=0.45"]),
)
BLENDS = ("over", "wboit")


def errors(a, b, covered) -> dict:
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    mse = float(np.mean(d * d))
    return dict(rmse=float(np.sqrt(mse)), psnr_db=float(10 * np.log10(1.0 / mse)),
                rmse_smoke=float(np.sqrt(np.mean(d[covered] ** 2))),
                max_abs=float(np.abs(d).max()))


def main(argv=None) -> int:
    import jax
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jsmoke import _wboit
    from jsmoke._bench import compile_frame_and_jacobian, median_seconds
    from jsmoke._color import display
    from jsmoke._loop import make_loop
    from jsmoke._params import Params
    from jsmoke._prepare import prepare
    from jsmoke._scene import load_scene
    from jsmoke.gl import GLRenderer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "docs/wboit.png"))
    ap.add_argument("--set", dest="extra", action="append", default=[])
    a = ap.parse_args(argv)
    size = [f"render.width={a.size}", f"render.height={a.size}"] + a.extra

    gl = GLRenderer()
    rows, shown = [], {}
    for case, sets in CASES:
        tag = case.replace("\n", " ")
        frames, gl_frames, runs = {}, {}, {}
        for blend in BLENDS:
            scene = load_scene(None, size + sets + [f'smoke.blend="{blend}"'])
            prep = prepare(scene)
            jax.block_until_ready(prep.frames)
            p, fr, cfg = Params.from_scene(scene), prep.frame(0), prep.cfg
            fwd, c_fwd, jac_c, vec, c_jac = compile_frame_and_jacobian(p, fr, cfg)
            frames[blend] = np.asarray(fwd(p, fr))
            res = gl.render_scene(scene, mesh=prep.mesh)     # compiles the shaders
            gl_frames[blend] = res.frames[0]
            if blend == "wboit":
                covered = np.asarray(_wboit.revealage(p, fr)) < 0.99
            loop = make_loop(scene, 1)
            jax.block_until_ready(loop.step(p, loop.initial))    # its compile
            runs[blend] = dict(scene=scene, mesh=prep.mesh, fwd=lambda f=fwd, p=p, fr=fr: f(p, fr),
                               jac=lambda j=jac_c, v=vec, fr=fr: j(v, fr), c_fwd=c_fwd,
                               c_jac=c_jac, loop=loop, p=p,
                               t=dict(forward=[], jac=[], gl_frame=[], gl_smoke=[], loop=[]))
        # the blends timed in turn, `rounds` times: the machine's load drifts between them
        for _ in range(a.rounds):
            for blend in BLENDS:
                r = runs[blend]
                r["t"]["forward"].append(median_seconds(r["fwd"], a.repeats))
                r["t"]["jac"].append(median_seconds(r["jac"], max(3, a.repeats // 2)))
                lp, pp = r["loop"], r["p"]
                r["t"]["loop"].append(median_seconds(
                    lambda lp=lp, pp=pp: lp.step(pp, lp.initial)[1], a.repeats))
                for _ in range(max(3, a.repeats // 2)):
                    # every pass of the frame, as `jsmoke bench` counts them; the over
                    # rung's smoke pass includes its host sort, wboit's its composite
                    res = gl.render_scene(r["scene"], mesh=r["mesh"])
                    r["t"]["gl_frame"].append(res.frame_seconds())
                    r["t"]["gl_smoke"].append(res.seconds["smoke"])
        for blend in BLENDS:
            r = runs[blend]
            ms = {k: 1e3 * float(np.median(v)) if v else None for k, v in r["t"].items()}
            rows.append(dict(case=case, blend=blend, particles=r["scene"].smoke.count,
                             width=r["scene"].render.width, forward_ms=ms["forward"],
                             forward_jac_ms=ms["jac"], gl_frame_ms=ms["gl_frame"],
                             gl_smoke_ms=ms["gl_smoke"], loop_frame_ms=ms["loop"],
                             compile_forward_s=r["c_fwd"],
                             compile_jac_s=r["c_jac"]))
            print(f"{tag:32s} {blend:6s} forward {ms['forward']:7.2f} ms  forward+jac "
                  f"{ms['jac']:7.2f} ms  GL frame {ms['gl_frame']:7.1f} ms (smoke pass "
                  f"{ms['gl_smoke']:6.1f} ms); loop frame {ms['loop'] or float('nan'):7.1f} ms; "
                  f"compile {r['c_fwd']:.2f} s / {r['c_jac']:.2f} s",
                  flush=True)
        err = dict(jax=errors(frames["wboit"], frames["over"], covered),
                   gl=errors(gl_frames["wboit"], gl_frames["over"], covered),
                   covered_share=float(covered.mean()))
        rows[-1]["error_vs_over"] = err
        print(f"{tag:32s} wboit vs over: JAX RMSE {err['jax']['rmse']:.2e} "
              f"(PSNR {err['jax']['psnr_db']:.1f} dB, smoke pixels {err['jax']['rmse_smoke']:.2e},"
              f" max {err['jax']['max_abs']:.3f}); GL RMSE {err['gl']['rmse']:.2e}", flush=True)
        shown[case] = (frames, load_scene(None, size + sets).color())
    gl_info = gl.info
    gl.release()

    out = Path(a.out)
    info = dict(device=jax.devices()[0].device_kind, gl=gl_info, size=a.size,
                repeats=a.repeats, rounds=a.rounds, rows=rows)
    out.with_suffix(".json").write_text(json.dumps(info, indent=1))

    last = CASES[1][0]          # the largest error of the three
    frames, color = shown[last]
    fig = plt.figure(figsize=(13, 7.6))
    grid = fig.add_gridspec(2, 3, height_ratios=[1.0, 0.8])
    for i, (title, img) in enumerate((
            (f"over (sorted), {last}", display(frames["over"], color)),
            ("wboit (eq. 8 weight, no sort)", display(frames["wboit"], color)),
            ("|wboit - over| x 10", np.clip(10 * np.abs(frames["wboit"] - frames["over"])
                                            .max(-1), 0, 1)))):
        ax = fig.add_subplot(grid[0, i])
        ax.imshow(img, cmap="magma" if img.ndim == 2 else None, vmin=0, vmax=1)
        ax.set_title(title, fontsize=10)
        ax.axis("off")
    names = [c for c, _ in CASES]
    x = np.arange(len(names))
    ax = fig.add_subplot(grid[1, 0])
    errs = [next(r for r in rows if r["case"] == c and "error_vs_over" in r)["error_vs_over"]
            for c in names]
    ax.bar(x - 0.2, [e["jax"]["rmse"] for e in errs], 0.4, color="0.6", label="whole frame")
    ax.bar(x + 0.2, [e["jax"]["rmse_smoke"] for e in errs], 0.4, color="0.2",
           label="smoke pixels (R < 0.99)")
    ax.set_xticks(x, names, fontsize=8)
    ax.set_ylabel("RMSE of wboit against over")
    ax.legend(fontsize=8)
    for j, (key, label) in enumerate((("forward_ms", "JAX forward"),
                                      ("forward_jac_ms", "JAX forward + 5 Jacobian columns"),
                                      ("gl_frame_ms", "GL frame"))):
        if j == 0:
            continue
        ax = fig.add_subplot(grid[1, j])
        for k, blend in enumerate(BLENDS):
            vals = [next(r[key] for r in rows if r["case"] == c and r["blend"] == blend)
                    for c in names]
            ax.bar(x + (k - 0.5) * 0.4, vals, 0.4, label=blend)
        if key == "forward_jac_ms":     # the forward frame drawn inside its bar
            for k, blend in enumerate(BLENDS):
                vals = [next(r["forward_ms"] for r in rows
                             if r["case"] == c and r["blend"] == blend) for c in names]
                ax.bar(x + (k - 0.5) * 0.4, vals, 0.4, fill=False, hatch="//",
                       label="forward alone" if k == 0 else None)
        ax.set_xticks(x, names, fontsize=8)
        ax.set_ylabel(f"{label}, ms (median)")
        ax.legend(fontsize=8)
    fig.suptitle(f"weighted blended OIT against sorted over: default scene {a.size}², "
                 f"{rows[0]['particles']} particles; JAX on {info['device']}, GL on "
                 f"{gl_info.split(' (')[0]} (medians; machine shared)", fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
