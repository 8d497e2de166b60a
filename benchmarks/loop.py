"""The device frame loop, end to end: setup, the first frame (compile included), then the
steady frame time, against the prepared path (prepare all frames, then render each).

    python benchmarks/loop.py [--sizes 256:16 512:64 1024:256] [--frames 24] [--out DIR]
                              [--set KEY=VALUE ...]

A size is WIDTH:K, K thousand particles (the orbit scene's emitter grid grown to hold
them); the light orbits, so every frame draws its shadow map. Medians over the frames after
the first, each timed to `block_until_ready`; the GL back end's frame on the same machine beside
them. Prints a markdown table and writes loop.json.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def settings(width: int, kparticles: int) -> list[str]:
    per = 128
    slots = max(1, round(kparticles * 1024 / per))
    nx = max(1, int(math.sqrt(slots)))
    nz = max(1, slots // nx)
    return [f"render.width={width}", f"render.height={width}", f"smoke.grid=[{nx},{nz}]",
            f"smoke.per_slot={per}", "smoke.spacing=0.05"]


def run(width: int, kparticles: int, frames: int, sets=()) -> dict:
    from jsmoke._loop import make_loop
    from jsmoke._params import Params
    from jsmoke._prepare import prepare
    from jsmoke._render import render_jit
    from jsmoke._scene import load_scene
    scene = load_scene(ROOT / "data/scenes/orbit.toml",
                       settings(width, kparticles) + list(sets))
    params = Params.from_scene(scene)
    t0 = time.perf_counter()
    loop = make_loop(scene, frames)
    jax.block_until_ready(loop.initial)
    t1 = time.perf_counter()
    st, img = loop.step(params, loop.initial)
    img.block_until_ready()
    t2 = time.perf_counter()
    times = []
    for _ in range(frames - 1):
        ta = time.perf_counter()
        st, img = loop.step(params, st)
        img.block_until_ready()
        times.append(time.perf_counter() - ta)
    out = {"size": width, "particles": scene.smoke.count, "frames": frames,
           "loop_setup_s": t1 - t0, "loop_first_frame_s": t2 - t1,
           "loop_frame_ms": 1e3 * float(np.median(times))}
    t3 = time.perf_counter()
    prep = prepare(scene, frames=frames, views=(0,))
    jax.block_until_ready(prep.frames)
    t4 = time.perf_counter()
    render_jit(params, prep.frame(0), prep.cfg).block_until_ready()
    t5 = time.perf_counter()
    rt = []
    for k in range(1, frames):
        ta = time.perf_counter()
        render_jit(params, prep.frame(k), prep.cfg).block_until_ready()
        rt.append(time.perf_counter() - ta)
    out.update(prepare_s=t4 - t3, prepared_first_frame_s=t5 - t3,
               prepared_render_ms=1e3 * float(np.median(rt)))
    out.update(gl_frames(scene, frames))
    return out


def gl_frames(scene, frames: int) -> dict:
    """The GL back end's whole frame on the same machine: the same scene and frames, every
    pass on the GPU (transform-feedback particles, the orbiting light's shadow map, mesh,
    smoke), per frame; with the readback of the frame to the host apart. The first call
    compiles the shaders and is not counted. Empty where GL cannot start."""
    from jsmoke.gl import GLRenderer, gl_available
    ok, why = gl_available()
    if not ok:
        print(f"GL back end not timed: {why}")
        return {}
    with GLRenderer() as gl:
        gl.render_scene(scene, frames=2)
        res = gl.render_scene(scene, frames=frames)
        info = gl.info
    return {"gl_frame_ms": 1e3 * res.frame_seconds(readback=False) / frames,
            "gl_readback_ms": 1e3 * res.seconds.get("readback", 0.0) / frames,
            "gl_renderer": info}


def gl_cell(r: dict) -> str:
    if "gl_frame_ms" not in r:
        return "-"
    return f"{r['gl_frame_ms']:.2f} ms (+ {r['gl_readback_ms']:.2f} ms)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["256:16", "512:64", "1024:256"])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--out", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a scene override for every size, e.g. smoke.shadows=opacity")
    args = ap.parse_args(argv)
    rows = []
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    print("| size | particles | loop setup | loop first frame | loop frame | prepare (all frames) "
          "| prepared first frame | prepared render | GL frame (+ readback) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for s in args.sizes:
        w, k = (int(x) for x in s.split(":"))
        r = run(w, k, args.frames, args.set)
        rows.append(r)
        print(f"| {w}² | {r['particles']:,} | {r['loop_setup_s']:.2f} s | "
              f"{r['loop_first_frame_s']:.2f} s | {r['loop_frame_ms']:.2f} ms | "
              f"{r['prepare_s']:.2f} s | {r['prepared_first_frame_s']:.2f} s | "
              f"{r['prepared_render_ms']:.2f} ms | {gl_cell(r)} |", flush=True)
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "loop.json").write_text(json.dumps(
            {"device": str(jax.devices()[0].device_kind), "sets": args.set, "rows": rows},
            indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
