"""`jsmoke bench`: speed against accuracy on this machine (sweeps, CSV, charts)."""

from __future__ import annotations

import json
from pathlib import Path

from ._common import UserError


def add_parser(sub):
    b = sub.add_parser("bench", help="speed against accuracy: sweeps, charts, a summary")
    b.add_argument("--out", default="bench-out", help="folder for CSV, charts and summary")
    b.add_argument("--quick", action="store_true",
                   help="tiny settings, 3 repeats, no solver chart, two knobs unless "
                        "--knobs: a check of the benchmark")
    b.add_argument("--repeats", type=int, default=10)
    b.add_argument("--no-gl", action="store_true", help="skip the GL back end")
    b.add_argument("--no-solvers", action="store_true", help="skip the per-solver fit chart")
    b.add_argument("--knobs", default=None, metavar="K1,K2",
                   help="sweep only these knobs, in this order (particles, size, shadow_map, "
                        "bound_scale, shadow_mode, scao_mode, rung; base: none); the base "
                        "row always")
    b.add_argument("--loop", nargs="+", default=None, metavar="WIDTH:K",
                   help="time the frame loop end to end instead of the sweep: the orbit "
                        "scene at WIDTH^2 with K thousand particles, against the prepared "
                        "path and the GL frame (e.g. --loop 256:16 512:64); writes loop.json")
    b.add_argument("--frames", type=int, default=24, help="frames a --loop row draws")
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a scene override for every --loop row, e.g. smoke.shadows=opacity")
    b.add_argument("--startup", action="store_true",
                   help="time start-up instead of the sweep: `jsmoke render` and the "
                        "README's main command, each run twice with an empty compile cache "
                        "of their own (first run, second run); writes startup.json")
    b.set_defaults(func=cmd_bench)
    return b


def cmd_frames(args) -> int:
    """--loop and --startup: the end-to-end rows (`_bench_frames`)."""
    from .. import _bench_frames as BF

    sizes = []
    if args.loop:
        if args.frames < 2:
            raise UserError("--frames must be >= 2 (the first frame compiles)")
        try:
            sizes = [BF.parse_size(s) for s in args.loop]
        except ValueError as e:
            raise UserError(f"--loop: {e}") from None
    import jax

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    device = f"{jax.devices()[0].device_kind} ({jax.default_backend()})"
    print(f"bench on {device}, jax {jax.__version__}; writing {out}/")
    if args.startup:
        rows = BF.startup_rows()
        print("| command | first run | second run |\n|---|---|---|")
        for r in rows:
            print(BF.startup_line(r))
        (out / "startup.json").write_text(json.dumps({"device": device, "rows": rows},
                                                     indent=2))
        print(f"wrote {out}/startup.json")
    if sizes:
        rows = []
        print(BF.LOOP_HEADER)
        for w, k in sizes:
            rows.append(BF.loop_row(w, k, args.frames, args.set, with_gl=not args.no_gl))
            print(BF.loop_line(rows[-1]), flush=True)
        (out / "loop.json").write_text(json.dumps(
            {"device": device, "sets": args.set, "rows": rows}, indent=2))
        print(f"wrote {out}/loop.json")
    return 0


def cmd_bench(args) -> int:
    from .._stored_jit import outputs_not_kept

    if args.startup:        # the commands run as a user runs them, kept outputs and all
        return cmd_frames(args)
    # what the benchmarks time is the stages' work, not a read of an earlier run's outputs
    with outputs_not_kept():
        return cmd_frames(args) if args.loop else _cmd_sweep(args)


def _cmd_sweep(args) -> int:
    from dataclasses import asdict

    import jax

    from .. import _bench as B

    out = Path(args.out)
    gpu = jax.default_backend() == "gpu"
    tag = "gpu" if gpu else "cpu"
    knobs = tuple(k for k in args.knobs.split(",") if k) if args.knobs else None
    known = [k for k, _ in B.sweeps(gpu, args.quick)[1] if k != "base"]
    unknown = [k for k in knobs or () if k not in known + ["base"]]
    if unknown:
        raise UserError(f"--knobs: unknown {', '.join(unknown)} (known: {', '.join(known)})")
    print(f"bench on {jax.devices()[0].device_kind} ({tag}); writing {out}/")
    # the two quick measurements first, so that a sweep cut short still leaves them
    repeats = min(args.repeats, 3) if args.quick else args.repeats
    if args.quick:
        # the raster and the fit on the sweep's base scene, whose stages the base row then
        # does not compile again (on a 2-core CPU compiling is most of a cold quick run)
        scene = B.scene_for((), **B.sweeps(gpu, True)[0])
        raster = B.bench_raster_scene(scene, repeats=repeats)
        print(f"G-buffer + shadow map: {raster}")
        fit = B.fit_seconds(scene=scene)
    else:
        raster = B.bench_raster(size=512, shadow_map=512, repeats=repeats)
        print(f"G-buffer + shadow map: {raster}")
        fit = B.fit_seconds(None, ["render.width=512", "render.height=512",
                                   "smoke.per_slot=7282", "render.splat_bound=96"]
                            if gpu else [])
    print(f"fit: {fit}")
    rows = B.run_sweep(out, gpu=gpu, quick=args.quick, repeats=repeats,
                       with_gl=not args.no_gl, knobs=knobs)
    if not (args.no_solvers or args.quick):
        B.run_solvers(out, None, ["render.width=96", "render.height=96",
                      "smoke.per_slot=24", "render.splat_bound=24"], tag=tag)
    base = next(asdict(r) for r in rows if r.knob == "base")
    (out / f"summary_{tag}.json").write_text(json.dumps(
        dict(device=rows[0].device, raster=raster, fit=fit, base=base), indent=2))
    print(f"wrote {out}/bench_{tag}.csv, bench_{tag}.png and summary_{tag}.json")
    return 0
