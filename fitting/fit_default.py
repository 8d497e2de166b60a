"""Recover the default scene's parameters from a rendered target, logging the parameter
error beside the loss at every solver step (after nvdiffrast's samples/torch/cube.py).

    python fitting/fit_default.py [--size 96] [--target-backend jax|gl] [--solver lm]
                                  [--perturb 0.5] [--seed 0] [--params a,b] [--json out.json]

The target is rendered at the scene's [params] (by the JAX path, or the GL reference with
--target-backend gl); each fitted parameter starts at p * (1 +- perturb), signs drawn from
--seed. Prints one line per step: step, loss, |du|, and the relative error of each fitted
parameter; then the summary. Uses the library API only (jsmoke._fit.fit).
"""

import argparse
import json
import math
import sys

import numpy as np

import jsmoke
from jsmoke._fit import SOLVERS, fit
from jsmoke._render import render_params


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default=None, help="scene TOML (default: the bundled one)")
    ap.add_argument("--size", type=int, default=96, help="image width = height in pixels")
    ap.add_argument("--target-backend", choices=("jax", "gl"), default="jax")
    ap.add_argument("--solver", choices=SOLVERS, default="lm")
    ap.add_argument("--max-steps", type=int, default=50)
    ap.add_argument("--perturb", type=float, default=0.5, help="relative start offset")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--params", default=None, help="comma-separated names (default: all)")
    ap.add_argument("--json", default=None, help="write the report here")
    a = ap.parse_args(argv)

    base = jsmoke.load_scene(a.scene)
    # a fixed footprint bound is kept proportional to the image height ("auto" measures it)
    bound = base.render.splat_bound if base.render.splat_bound == "auto" else \
        max(8, int(math.ceil(base.render.splat_bound * a.size / base.render.height)) + 2)
    scene = jsmoke.load_scene(a.scene, [f"render.width={a.size}", f"render.height={a.size}",
                                        f"render.splat_bound={bound}"])
    prepared = jsmoke.prepare(scene)
    truth = {k: getattr(scene.params, k) for k in jsmoke.PARAM_NAMES}
    # every parameter the scene draws (the bounce gain only with [smoke] bounce)
    names = tuple(a.params.split(",")) if a.params else tuple(
        n for n in jsmoke.PARAM_NAMES if n != "bounce_gain" or prepared.cfg.bounce_px > 0)

    if a.target_backend == "gl":
        from jsmoke.gl import GLRenderer
        with GLRenderer() as gl:
            targets = gl.render_scene(scene, truth).frames
    else:
        targets = render_params(prepared, truth)

    rng = np.random.default_rng(a.seed)
    signs = rng.choice([-1.0, 1.0], size=len(names))
    init = {n: truth[n] * (1.0 + s * a.perturb) for n, s in zip(names, signs)}

    print(f"{scene.path} at {a.size}x{a.size}, targets from {a.target_backend}; fitting "
          f"{', '.join(names)} with {a.solver}")
    print("step  " + f"{'loss':>11s} {'|du|':>9s}  " + "  ".join(f"{n[:12]:>12s}" for n in names))

    # The solver reports (step, loss, |du|); the parameters per step come back in the
    # result's trajectory, so the error columns are printed from it after the solve.
    steps = []
    res = fit(prepared, targets, names, init, truth, solver=a.solver, max_steps=a.max_steps,
              progress=lambda k, loss, du: steps.append((k, loss, du)), auto_freeze=True)
    rows = [(0, res.history[0], 0.0)] + steps[-res.num_steps:] if res.num_steps else []
    for (k, loss, du), p in zip(rows, res.trajectory):
        errs = "  ".join(f"{abs(p[n] - truth[n]) / truth[n]:12.3e}" if n in p else f"{'-':>12s}"
                         for n in names)
        print(f"{k:4d}  {loss:11.4e} {du:9.2e}  {errs}")
    print(res.summary())
    if res.auto_frozen:
        print(f"auto-frozen (unidentifiable): {', '.join(res.auto_frozen)}")
    for n in res.fitted:
        print(f"  {n:14s} true {truth[n]:.6g}  start {res.params_init[n]:.6g}  "
              f"fit {res.params_fit[n]:.6g}  rel. error {res.relative_error[n]:.2e}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res.to_report(), f, indent=2, default=str)
    return 0 if res.converged else 1


if __name__ == "__main__":
    sys.exit(main())
