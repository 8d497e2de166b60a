"""Basin of convergence: how often each solver recovers the default scene's parameters from
starts further and further off, drawn as a chart.

    python fitting/basin.py [--size 96] [--starts 20] [--levels 0.1,0.25,0.5,1,2,3]
                            [--solvers lm,gn,dogleg,bfgs,nelder-mead] [--seed 0]
                            [--rungs "over,over + opacity,..."] [--rung-starts 10]
                            [--csv docs/basin.csv] [--png docs/basin.png]
    python fitting/basin.py --solvers "" --csv docs/basin_rungs.csv --png docs/basin_rungs.png
                                                    # the rungs' rows alone

Targets are rendered by the JAX path at the scene's [params] (the model itself: a start that
the solver brings back is recovered to float32 rounding). At perturbation level d each of
the six parameters starts at p * (1 + d) or p / (1 + d), the sign drawn at random per
parameter and start (seeded): 300% means 4x too large or 4x too small, 10% within 1.1x. The
same starts are given to every solver. A start counts as a success when the fit reports
convergence and every parameter is within BAR (relative) of the truth. A fit that reports
convergence with a parameter off by more is counted apart: "flagged" when its
identifiability report names a parameter the images do not pin there (softness on the
hard-shadow plateau, where its gradient vanishes), "silent" when nothing says so. The
rest are fits that report their failure. Each solver gets its own step budget (MAX_STEPS);
one compile per solver serves all its starts.

The solvers' rows are the scene's own rung (the default scene's is the thesis's additive
model). Then one row per rung of the model ladder (docs/MODEL.md 8; `--rungs`, by the names
`jsmoke fit --ladder` prints, plus "wboit" and "wboit + opacity"), fitted by LM alone: each
rung's targets rendered by the JAX path at [params] with that rung's settings, its own
parameters (the lit gain too where the rung fits it), the same levels, `--rung-starts`
starts (the opacity rungs cost ~10x a step of the additive one).

Writes one CSV row per (solver, level) and the chart; prints the table.
"""

import argparse
import csv
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import jsmoke
from jsmoke._fit import MAX_STEPS, SOLVERS, default_names, fit
from jsmoke._ladder import OIT_RUNGS, RUNGS
from jsmoke._render import render_params

ROOT = Path(__file__).resolve().parent.parent
# the test size of tests/test_fit.py (a 64-texel shadow map, a bound that holds 96 px)
SMALL = ["smoke.per_slot=24", "light.shadow_map_size=64", "render.splat_bound=24"]
BAR = 1e-3
#: the ladder's rungs by name, and the order-independent blend beside the exact one
BASIN_RUNGS = {r.name: r for r in RUNGS + OIT_RUNGS}
DEFAULT_RUNGS = ("additive + falloff", "over", "wboit", "over + falloff", "over + opacity",
                 "over + opacity + falloff")


def starts(truth: dict, names, level: float, count: int, seed: int):
    rng = np.random.default_rng([seed, int(round(level * 1000))])
    for _ in range(count):
        signs = rng.choice([-1.0, 1.0], size=len(names))
        yield {**truth, **{n: truth[n] * (1.0 + level) ** s for n, s in zip(names, signs)}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default=None, help="scene TOML (default: the bundled one)")
    ap.add_argument("--size", type=int, default=96, help="image width = height in pixels")
    ap.add_argument("--starts", type=int, default=20, help="starts per level and solver")
    ap.add_argument("--levels", default="0.1,0.25,0.5,1,2,3",
                    help="relative perturbations (1 = 100%%)")
    ap.add_argument("--solvers", default=",".join(SOLVERS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rungs", default=",".join(DEFAULT_RUNGS),
                    help="ladder rungs fitted by LM, one row each (empty: none); known: "
                    + ", ".join(BASIN_RUNGS))
    ap.add_argument("--rung-starts", type=int, default=10, help="starts per level and rung")
    ap.add_argument("--csv", default=str(ROOT / "docs" / "basin.csv"))
    ap.add_argument("--png", default=str(ROOT / "docs" / "basin.png"))
    a = ap.parse_args(argv)
    levels = [float(x) for x in a.levels.split(",")]
    solvers = [s.strip() for s in a.solvers.split(",") if s.strip()]     # "": rungs only
    for s in solvers:
        if s not in SOLVERS:
            ap.error(f"unknown solver {s!r} (known: {', '.join(SOLVERS)})")
    rungs = [x.strip() for x in a.rungs.split(",") if x.strip()]
    for x in rungs:
        if x not in BASIN_RUNGS:
            ap.error(f"unknown rung {x!r} (known: {', '.join(BASIN_RUNGS)})")

    size = [f"render.width={a.size}", f"render.height={a.size}"] + SMALL
    rows = []
    series = [(solver, None) for solver in solvers] + [("lm", x) for x in rungs]
    for rung in [None] + rungs:
        todo = [sv for sv, rg in series if rg == rung]
        if not todo:
            continue
        extra = [] if rung is None else list(BASIN_RUNGS[rung].overrides)
        scene = jsmoke.load_scene(a.scene, size + extra)
        t0 = time.perf_counter()
        prepared = jsmoke.prepare(scene)
        names = default_names(prepared.cfg)     # the rung's own: lit gain with over, wboit
        truth = {k: getattr(scene.params, k) for k in jsmoke.PARAM_NAMES}
        targets = render_params(prepared, truth)
        count = a.starts if rung is None else a.rung_starts
        print(f"{scene.path} at {a.size}x{a.size}, {scene.smoke.count} particles, rung "
              f"{rung or 'of the scene'}; JAX targets at [params]; fitting {', '.join(names)}; "
              f"{count} starts per level; prepared in {time.perf_counter() - t0:.1f} s",
              flush=True)
        for solver in todo:
            rows += basin_rows(prepared, targets, truth, names, solver, rung, levels, count,
                               a.seed)
    out = Path(a.csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {out}")
    chart(rows, series, levels, Path(a.png), a.size)
    print(f"wrote {a.png}")
    print()
    print(table(rows, series, levels))
    return 0


def basin_rows(prepared, targets, truth, names, solver, rung, levels, count, seed) -> list:
    """One row per level: how the solver's fits from `count` starts ended."""
    rows, compile_s = [], 0.0
    tag = solver if rung is None else f"{solver}, {rung}"
    for level in levels:
        ok = flagged = silent = failed = 0
        steps, secs, reasons = [], [], {}
        for init in starts(truth, names, level, count, seed):
            res = fit(prepared, targets, names, init, truth, solver=solver,
                      max_steps=MAX_STEPS[solver])
            compile_s += res.seconds_compile
            err = res.max_relative_error
            steps.append(res.num_steps)
            secs.append(res.seconds_solve)
            if res.converged and err is not None and err < BAR:
                ok += 1
                continue
            if res.converged and res.identifiability.get("unidentifiable"):
                flagged += 1
                key = "flagged: " + ",".join(res.identifiability["unidentifiable"])
            elif res.converged:
                silent += 1
                key = "silent"
            else:
                failed += 1
                key = res.result
            reasons[key] = reasons.get(key, 0) + 1
        row = dict(solver=solver, rung=rung or "", parameters=len(names),
                   perturbation=level, starts=count, success=ok,
                   success_rate=ok / count, converged_flagged=flagged,
                   converged_silent=silent, failed_reported=failed,
                   median_steps=statistics.median(steps),
                   median_solve_seconds=round(statistics.median(secs), 4),
                   max_steps=MAX_STEPS[solver],
                   outcomes="; ".join(f"{k}: {v}" for k, v in sorted(reasons.items())))
        rows.append(row)
        print(f"  {tag:24s} {100 * level:5.0f}%  success {ok:3d}/{count}  "
              f"flagged {flagged:2d}  silent {silent:2d}  failed {failed:2d}  median steps "
              f"{row['median_steps']:6.1f}  {row['outcomes']}", flush=True)
    print(f"  {tag}: compile {compile_s:.1f} s")
    return rows


def _label(solver, rung) -> str:
    return solver if rung is None else f"{solver}, {rung}"


def chart(rows, series, levels, path: Path, size: int):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.0, 4.2), dpi=110)
    markers = dict(zip(SOLVERS, "osD^v"))
    for solver, rung in series:
        r = [row for row in rows if row["solver"] == solver and row["rung"] == (rung or "")]
        lm = solver == "lm" and rung is None
        ax.plot([100 * row["perturbation"] for row in r],
                [100 * row["success_rate"] for row in r],
                marker=markers.get(solver, "o") if rung is None else "x",
                ls="-" if rung is None else "--",
                label=f"{_label(solver, rung)} ({r[0]['parameters']} params, "
                f"{r[0]['starts']} starts)", zorder=3 if lm else 2, lw=2.4 if lm else 1.5)
    ax.set_xscale("log")
    ax.set_xticks([100 * x for x in levels])
    ax.set_xticklabels([f"{100 * x:g}%" for x in levels])
    ax.set_ylim(-3, 103)
    ax.set_xlabel("start perturbation (each parameter x or / (1 + d))")
    ax.set_ylabel("success rate, % of starts")
    ax.set_title(f"Basin of convergence, default scene {size}x{size}: "
                 + ("solvers on the additive rung (solid), " if any(r is None for _, r in series)
                    else "") + "LM on each rung (dashed)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def table(rows, series, levels) -> str:
    head = "| solver, rung | params | " + " | ".join(f"{100 * x:g}%" for x in levels) + " |"
    lines = [head, "|" + " --- |" * (len(levels) + 2)]
    for solver, rung in series:
        cells = []
        for x in levels:
            r = next(row for row in rows if row["solver"] == solver and
                     row["rung"] == (rung or "") and math.isclose(row["perturbation"], x))
            cell = f"{r['success']}/{r['starts']}"
            if r["converged_flagged"]:
                cell += f" ({r['converged_flagged']} flagged)"
            if r["converged_silent"]:
                cell += f" (**{r['converged_silent']} silent**)"
            cells.append(cell)
        lines.append(f"| {_label(solver, rung)} | {r['parameters']} | " + " | ".join(cells)
                     + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
