"""Multi-device scaling: frames per second of render and seconds per fit for 1, 2, 4 and 8
devices (as many of those as jax.devices() offers), on the default scene with the thesis's
orbiting light, K = --frames items split across the devices (jsmoke._sharding).

    python benchmarks/scaling.py --out scaling-out                  # on a multi-GPU machine
    python benchmarks/scaling.py --simulate-cpu 4 --size 48 --frames 6 --particles 256 \\
        --max-steps 10 --out /tmp/scaling                        # a check of the script

Strong scaling: the same K items for every device count. Render: `render_stack` on one
device, `render_sharded` on several; compile time apart, then the median of --repeats
timed calls after block_until_ready; frames/s = K / that. Fit: `fit(..., devices=n)` of the
default parameters from a start 50% off, run twice, the second (compiled) solve timed.
Writes DIR/scaling.csv and DIR/scaling.json and prints a table. Simulated CPU devices share
one host's cores: their numbers check the script, they are not a scaling result.
"""

import argparse
import csv
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ORBIT = "light.orbit={center=[0.0, 0.0, -0.7], radius=3.0, height=2.0, angular_speed=0.8}"
COUNTS = (1, 2, 4, 8)
COLUMNS = ("devices", "devices_used", "items", "items_per_device", "render_compile_s", "render_s",
           "render_fps", "render_speedup", "fit_compile_s", "fit_solve_s", "fit_steps",
           "fit_s_per_step", "fit_speedup", "fit_converged", "fit_max_relative_error")


def time_render(params, prep, devices, repeats):
    """(compile seconds, median seconds of one call rendering all K items)."""
    import jax

    from jsmoke._bench import median_seconds
    from jsmoke._render import render_stack
    from jsmoke._sharding import render_sharded, replicate, shard_frames
    # fresh jits: the library's own may hold this scene compiled already (the targets)
    if len(devices) == 1:
        t0 = time.perf_counter()
        exe = jax.jit(render_stack, static_argnames=("cfg",)).lower(
            params, prep.frames, prep.cfg).compile()
        t_compile = time.perf_counter() - t0
        return t_compile, median_seconds(lambda: exe(params, prep.frames), repeats)
    sh = shard_frames(prep.frames, devices)
    jax.block_until_ready(sh)
    p = replicate(params, sh)
    t0 = time.perf_counter()
    exe = jax.jit(render_sharded, static_argnames=("cfg",)).lower(p, sh, prep.cfg).compile()
    t_compile = time.perf_counter() - t0
    return t_compile, median_seconds(lambda: exe(p, sh), repeats)


def time_fit(prep, targets, truth, devices, max_steps, runs):
    from jsmoke._fit import fit
    from jsmoke._params import perturbed
    from jsmoke.cli._fit import default_names
    names = default_names(prep.cfg)
    init = perturbed(truth, names, [1.5 if i % 2 == 0 else 0.5 for i in range(len(names))])
    compile_s, res = 0.0, None
    for _ in range(runs):
        res = fit(prep, targets, names, init, truth, max_steps=max_steps, devices=devices)
        compile_s += res.seconds_compile
    return compile_s, res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256, help="image width = height in pixels")
    ap.add_argument("--particles", type=int, default=16384)
    ap.add_argument("--shadow-map", type=int, default=512)
    ap.add_argument("--frames", type=int, default=16, help="K: frames (one camera) to split")
    ap.add_argument("--max-steps", type=int, default=20, help="fit: solver steps at most")
    ap.add_argument("--repeats", type=int, default=10, help="timed render calls (median)")
    ap.add_argument("--fit-runs", type=int, default=2,
                    help="fits per device count; the last one's solve is reported")
    ap.add_argument("--devices", default=",".join(map(str, COUNTS)),
                    help="device counts to try (those above jax.device_count() are skipped)")
    ap.add_argument("--simulate-cpu", type=int, default=0, metavar="N",
                    help="N simulated CPU devices (XLA_FLAGS); numbers check the script only")
    ap.add_argument("--no-fit", dest="fit", action="store_false", help="render timings only")
    ap.add_argument("--out", default="scaling-out", metavar="DIR")
    a = ap.parse_args(argv)
    if a.simulate_cpu:
        # must precede jax's first backend initialisation, hence the imports below
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={a.simulate_cpu}")
        os.environ["JAX_PLATFORMS"] = "cpu"
    import jax

    import jsmoke
    from jsmoke._params import Params
    from jsmoke._render import render_params

    devs = jax.devices()
    counts = sorted({int(c) for c in a.devices.split(",") if c.strip()})
    counts = [c for c in counts if 1 <= c <= len(devs)]
    simulated = devs[0].platform == "cpu" and len(devs) > 1
    note = ("SIMULATED CPU devices sharing one host's cores: these timings check the script, "
            "they are NOT a scaling result" if simulated else
            "one CPU device: nothing to scale" if devs[0].platform == "cpu" else
            f"{len(devs)} x {devs[0].device_kind}")

    base = jsmoke.load_scene()
    slots = base.smoke.grid[0] * base.smoke.grid[1]
    # a fixed bound scaled to the size, with a few pixels' margin ("auto" measures it)
    bound = base.render.splat_bound if base.render.splat_bound == "auto" else \
        max(16, int(np.ceil(base.render.splat_bound * a.size / base.render.height)))
    scene = jsmoke.load_scene(None, [f"render.width={a.size}", f"render.height={a.size}",
                                     f"smoke.per_slot={max(1, a.particles // slots)}",
                                     f"render.splat_bound={bound}",
                                     f"light.shadow_map_size={a.shadow_map}", ORBIT,
                                     f"render.frames={a.frames}"])
    t0 = time.perf_counter()
    prep = jsmoke.prepare(scene)
    jax.block_until_ready(prep.frames)
    t_prep = time.perf_counter() - t0
    truth = {k: getattr(scene.params, k) for k in jsmoke.PARAM_NAMES}
    params = Params.make(**truth)
    targets = render_params(prep, truth) if a.fit else None

    rows = []
    for n in counts:
        use = list(devs[:n])
        used = min(n, prep.count)  # a device beyond K would render padding only
        row = {"devices": n, "devices_used": used, "items": prep.count,
               "items_per_device": -(-prep.count // used)}
        rc, rt = time_render(params, prep, use, a.repeats)
        row.update(render_compile_s=rc, render_s=rt, render_fps=prep.count / rt)
        if a.fit:
            fc, res = time_fit(prep, targets, truth, use, a.max_steps, a.fit_runs)
            row.update(fit_compile_s=fc, fit_solve_s=res.seconds_solve, fit_steps=res.num_steps,
                       fit_s_per_step=res.seconds_solve / max(res.num_steps, 1),
                       fit_converged=res.converged,
                       fit_max_relative_error=res.max_relative_error)
        rows.append(row)
        print(f"  {n} device(s): render {row['render_fps']:.1f} frames/s"
              + (f", fit {row['fit_solve_s']:.2f} s" if a.fit else ""), file=sys.stderr)
    one = next((r for r in rows if r["devices"] == 1), None)
    for r in rows:
        if one is not None:
            r["render_speedup"] = one["render_s"] / r["render_s"]
            if a.fit:
                r["fit_speedup"] = one["fit_solve_s"] / r["fit_solve_s"]

    meta = dict(note=note, simulated=simulated, platform=devs[0].platform,
                device_kind=str(devs[0].device_kind), device_count=len(devs),
                jax=jax.__version__, host=platform.node(), size=a.size,
                particles=scene.smoke.count, frames=a.frames, items=prep.count,
                buckets=prep.cfg.buckets, fragment_cache=prep.cfg.cached,
                shadow_mode=prep.cfg.shadow_mode, prepare_s=t_prep, max_steps=a.max_steps,
                repeats=a.repeats, fit_runs=a.fit_runs)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scaling.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    with open(out / "scaling.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)

    print(f"# {note}")
    print(f"# {a.size}x{a.size}, {scene.smoke.count} particles, K = {prep.count} frames, "
          f"jax {jax.__version__}; prepare {t_prep:.1f} s (one device)")
    head = ("devices", "render frames/s", "speedup", "fit s", "steps", "s/step", "speedup")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        fit_cells = (f"{r['fit_solve_s']:.3f}", str(r["fit_steps"]),
                     f"{r['fit_s_per_step']:.4f}", f"{r.get('fit_speedup', float('nan')):.2f}") \
            if a.fit else ("-",) * 4
        dev = str(r["devices"]) + ("" if r["devices_used"] == r["devices"] else
                                   f" ({r['devices_used']} used)")
        print(f"| {dev} | {r['render_fps']:.2f} | "
              f"{r.get('render_speedup', float('nan')):.2f} | " + " | ".join(fit_cells) + " |")
    print(f"wrote {out / 'scaling.csv'} and {out / 'scaling.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
