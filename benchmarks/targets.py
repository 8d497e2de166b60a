"""Speed targets beside the measured figures, from a `jsmoke bench` run's summary.

    jsmoke bench --out bench-out          # or python benchmarks/bench.py --out bench-out
    python benchmarks/targets.py bench-out/summary_cpu.json [bench-out/bench_cpu.csv]

The targets are the project's own aims for the fit step (docs/bench/HISTORY.md has how
each was met or missed); nothing here is asserted, the lines are printed.
"""

import argparse
import csv
import json
from pathlib import Path


def _num(v):
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def targets_report(base: dict, raster: dict | None, fit: dict | None, gpu: bool,
                   max_compile_s: float | None = None) -> list[str]:
    out = []
    if gpu:
        out.append(f"forward frame, {base['width']}^2, {base['particles']} particles: "
                   f"{base['forward_ms']:.3f} ms (target <= 1 ms)")
        out.append(f"forward + 5 Jacobian columns: {base['forward_jac_ms']:.3f} ms "
                   "(target <= 3 ms)")
        if fit:
            out.append(f"whole LM fit after compile: {fit['seconds_solve']:.3f} s "
                       "(target <= 1 s)")
        if raster:
            out.append(f"G-buffer + shadow map, {raster['faces']} faces at {raster['size']}^2: "
                       f"{raster['gbuffer_and_shadow_ms']:.3f} ms (target <= 1 ms)")
        if _num(base.get("gl_smoke_ms")):
            out.append(f"smoke pass JAX {base['smoke_ms']:.3f} ms vs GL "
                       f"{base['gl_smoke_ms']:.3f} ms: "
                       f"{base['gl_smoke_ms'] / base['smoke_ms']:.1f}x (target >= 10x)")
    else:
        if _num(base.get("gl_frame_ms")):
            ratio = base["forward_ms"] / base["gl_frame_ms"]
            out.append(f"{base['width']}^2, {base['particles']} particles: JAX frame "
                       f"{base['forward_ms']:.1f} ms vs GL {base['gl_frame_ms']:.1f} ms: ratio "
                       f"{ratio:.2f} (target <= 1.0)")
        if max_compile_s is not None:
            out.append(f"compile of the render: {max_compile_s:.1f} s max over the sweep "
                       "(target <= 30 s)")
        if fit:
            out.append(f"compile of the fit: {fit['seconds_compile']:.1f} s (target <= 30 s)")
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("summary", help="summary_{cpu,gpu}.json written by jsmoke bench")
    ap.add_argument("csv", nargs="?", default=None, help="bench_{cpu,gpu}.csv (compile times)")
    a = ap.parse_args()
    summary = json.loads(Path(a.summary).read_text())
    gpu = "gpu" in Path(a.summary).stem
    comp = None
    if a.csv:
        with open(a.csv) as f:
            comp = max(float(r["compile_forward_s"]) for r in csv.DictReader(f))
    lines = targets_report(summary["base"], summary.get("raster"), summary.get("fit"), gpu, comp)
    print(f"targets on {summary['device']}:")
    print("\n".join("  " + x for x in lines))


if __name__ == "__main__":
    main()
