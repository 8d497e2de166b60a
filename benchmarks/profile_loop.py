"""Where the frame loop's time goes: one size of `benchmarks/loop.py`'s rows, its step
traced with `jax.profiler` over a few frames after warm-up, the device's kernels summed by
name.

    python benchmarks/profile_loop.py [--size 512:64] [--frames 6] [--out DIR]
                                      [--set KEY=VALUE ...] [--layout KEY=VALUE ...]

Prints the median frame (each waited for), the frame dispatched back to back, the device's
busy time a frame and the top kernels (time and launches a frame); with --out
it also writes the step's optimised HLO (`step_hlo.txt.gz`, to map a fusion's name to its
ops) and the summary (`profile.json`).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from jsmoke import _bench_frames as BF


def kernel_times(trace_dir: str) -> tuple[dict, float, int, dict]:
    """(seconds by kernel name, device busy seconds, device events, events by kernel name) of
    the device events in a `jax.profiler` trace (perfetto JSON). A kernel's name is its
    fusion's in the optimised HLO (`--out` writes it), which names the ops it holds: the
    GPU's trace events carry no op names of their own."""
    path = sorted(glob.glob(f"{trace_dir}/**/*.trace.json.gz", recursive=True))[-1]
    with gzip.open(path) as f:
        events = json.load(f)["traceEvents"]
    device_pids = {e["pid"] for e in events if e.get("ph") == "M"
                   and e.get("name") == "process_name"
                   and re.search(r"/device:(GPU|TPU)", str(e.get("args", {}).get("name", "")))}
    by_name, counts = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e.get("pid") in device_pids:
            by_name[e["name"]] += float(e.get("dur", 0.0)) * 1e-6
            counts[e["name"]] += 1
    return dict(by_name), sum(by_name.values()), sum(counts.values()), dict(counts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="512:64")
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--out", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--layout", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args(argv)
    from jsmoke._frame import resolve_layout
    from jsmoke._loop import make_loop
    from jsmoke._params import Params
    from jsmoke._scene import load_scene
    layout = BF.layout_with(args.layout) or resolve_layout()
    w, k = BF.parse_size(args.size)
    scene = load_scene(BF.ORBIT, BF.loop_settings(w, k) + list(args.set))
    params = Params.from_scene(scene)
    frames = 2 + 3 * args.frames
    loop = make_loop(scene, frames, layout=layout)
    st, img = loop.step(params, loop.initial)
    img.block_until_ready()
    times = []
    for _ in range(args.frames):
        t = time.perf_counter()
        st, img = loop.step(params, st)
        img.block_until_ready()
        times.append(time.perf_counter() - t)
    # the same number of frames dispatched back to back, waited for once at the end: the
    # frame's cost with no idle device between frames
    t = time.perf_counter()
    for _ in range(args.frames):
        st, img = loop.step(params, st)
    img.block_until_ready()
    stream = (time.perf_counter() - t) / args.frames
    tdir = tempfile.mkdtemp(prefix="jsmoke-profile-")
    with jax.profiler.trace(tdir, create_perfetto_trace=True):
        for _ in range(args.frames):
            st, img = loop.step(params, st)
        img.block_until_ready()
    loop.check(st)
    by_name, busy, count, counts = kernel_times(tdir)
    n = args.frames
    print(f"device: {jax.devices()[0].device_kind}; {scene.smoke.count:,} particles at {w}²")
    print(loop.describe())
    print(f"frame (median of {n}): {1e3 * float(np.median(times)):.2f} ms; device busy "
          f"{1e3 * busy / n:.2f} ms a frame, {count / n:.0f} device events a frame; "
          f"back to back {1e3 * stream:.2f} ms a frame")
    print("by kernel (ms a frame):")
    for name, s in sorted(by_name.items(), key=lambda kv: -kv[1])[:args.top]:
        print(f"  {1e3 * s / n:9.3f}  {counts[name] / n:5.0f}x  {name[:100]}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        hlo = loop.step.lower(params, st).compile().as_text()
        with gzip.open(out / "step_hlo.txt.gz", "wt") as f:
            f.write(hlo)
        (out / "profile.json").write_text(json.dumps({
            "device": str(jax.devices()[0].device_kind), "size": w,
            "particles": scene.smoke.count, "layout": loop.describe(),
            "frame_ms": 1e3 * float(np.median(times)), "stream_ms": 1e3 * stream,
            "busy_ms": 1e3 * busy / n,
            "events_a_frame": count / n,
            "by_kernel_ms": {k: 1e3 * v / n for k, v in by_name.items()}}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
