"""End-to-end speed as a user meets it (`jsmoke bench --loop`, `jsmoke bench --startup`):

- the frame loop (`_loop`): setup, the first frame (compile included), then the steady frame
  time of the orbit scene at a size and particle count, against the prepared path (prepare
  every frame, then render each) and the GL back end's whole frame on the same machine;
- start-up: the wall time of `jsmoke render` and of the README's main command (`jsmoke fit
  --report ... --out ...`), each run twice in a fresh process with an empty compile cache
  of its own: the first run compiles, the second reads back what the first kept.

Medians over the frames after the first, each timed to `block_until_ready`; the loop's frames
also as streamed (`FrameLoop.run`, each frame copied to the host, the next dispatched
first): all of them, the first included, over their count. Nothing here is asserted; the
rows are printed and written as JSON.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

from ._scene import DATA_DIR

if TYPE_CHECKING:
    from ._frame import Layout

ORBIT = DATA_DIR / "scenes" / "orbit.toml"


def parse_size(text: str) -> tuple[int, int]:
    """"WIDTH:K" -> (width, K): K thousand particles (1 K = 1024)."""
    try:
        w, k = (int(x) for x in text.split(":"))
    except ValueError:
        raise ValueError(f"a loop size is WIDTH:K (K thousand particles), got {text!r}") \
            from None
    if w < 8 or k < 1:
        raise ValueError(f"a loop size needs WIDTH >= 8 and K >= 1, got {text!r}")
    return w, k


def layout_with(items) -> Layout | None:
    """This device's `_frame.Layout` with fields set from KEY=VALUE strings (an integer
    VALUE as int, else str), or None when there are none (the device's own layout)."""
    if not items:
        return None
    import dataclasses

    from ._frame import resolve_layout
    fields = {}
    for item in items:
        key, _, value = item.partition("=")
        fields[key] = int(value) if value.lstrip("-").isdigit() else value
    return dataclasses.replace(resolve_layout(), **fields)


def loop_settings(width: int, kparticles: int) -> list[str]:
    """Overrides of the orbit scene for a square frame of `width` pixels and about
    `kparticles` * 1024 particles: the emitter grid grown to hold them, 128 a slot."""
    per = 128
    slots = max(1, round(kparticles * 1024 / per))
    nx = max(1, int(math.sqrt(slots)))
    nz = max(1, slots // nx)
    return [f"render.width={width}", f"render.height={width}", f"smoke.grid=[{nx},{nz}]",
            f"smoke.per_slot={per}", "smoke.spacing=0.05"]


def loop_row(width: int, kparticles: int, frames: int, sets=(), with_gl: bool = True,
             layout=None, with_prepared: bool = True) -> dict:
    """One row: the loop's setup, first frame and median frame (in `layout`, a
    `_frame.Layout`, default this device's); prepare's time for all the frames and the
    prepared render's first and median frame (when with_prepared); the GL frame (when
    with_gl and GL starts). No stage's kept outputs are read or written (what is timed is
    the stages' work)."""
    from ._stored_jit import outputs_not_kept
    with outputs_not_kept():
        return _loop_row(width, kparticles, frames, sets, with_gl, layout, with_prepared)


def _loop_row(width, kparticles, frames, sets, with_gl, layout, with_prepared) -> dict:
    import jax
    import numpy as np

    from ._loop import make_loop
    from ._params import Params
    from ._prepare import prepare
    from ._render import render_jit
    from ._scene import load_scene
    scene = load_scene(ORBIT, loop_settings(width, kparticles) + list(sets))
    params = Params.from_scene(scene)
    t0 = time.perf_counter()
    loop = make_loop(scene, frames, layout=layout)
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
    loop.check(st)     # every frame timed was drawn whole
    # the frames again as `FrameLoop.run` streams them, each to the host (the next frame
    # dispatched before this one is waited for): the frame as a consumer of the stream
    # meets it, each frame's copy and the check of its flags included
    ta = time.perf_counter()
    for img in loop.run(params):
        np.asarray(img)
    stream = time.perf_counter() - ta
    out = {"size": width, "particles": scene.smoke.count, "frames": frames,
           "loop_setup_s": t1 - t0, "loop_first_frame_s": t2 - t1,
           "loop_frame_ms": 1e3 * float(np.median(times)) if times else float("nan"),
           "loop_stream_ms": 1e3 * stream / frames,
           "layout": loop.describe()}
    if not with_prepared:
        return out | (gl_frames(scene, frames) if with_gl else {})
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
               prepared_render_ms=1e3 * float(np.median(rt)) if rt else float("nan"))
    if with_gl:
        out.update(gl_frames(scene, frames))
    return out


def gl_frames(scene, frames: int) -> dict:
    """The GL back end's whole frame on the same machine: the same scene and frames, every
    pass on the GPU (transform-feedback particles, the orbiting light's shadow map, mesh,
    smoke), per frame; with the readback of the frame to the host apart. The first call
    compiles the shaders and is not counted. Empty where GL cannot start."""
    from .gl import GLRenderer, gl_available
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


LOOP_HEADER = ("| size | particles | loop setup | loop first frame | loop frame | loop frame, "
               "streamed | prepare (all frames) | prepared first frame | prepared render | "
               "GL frame (+ readback) |\n"
               "|---|---|---|---|---|---|---|---|---|---|")


def loop_line(r: dict) -> str:
    gl = (f"{r['gl_frame_ms']:.2f} ms (+ {r['gl_readback_ms']:.2f} ms)"
          if "gl_frame_ms" in r else "-")
    prep = (f"{r['prepare_s']:.2f} s | {r['prepared_first_frame_s']:.2f} s | "
            f"{r['prepared_render_ms']:.2f} ms" if "prepare_s" in r else "- | - | -")
    stream = f"{r['loop_stream_ms']:.2f} ms" if "loop_stream_ms" in r else "-"
    return (f"| {r['size']}² | {r['particles']:,} | {r['loop_setup_s']:.2f} s | "
            f"{r['loop_first_frame_s']:.2f} s | {r['loop_frame_ms']:.2f} ms | "
            f"{stream} | {prep} | {gl} |")


#: The commands `--startup` times, as a user types them (after `jsmoke`): a frame of the
#: bundled default scene, and the README's main command.
STARTUP_COMMANDS = {
    "render": ["render", "-o", "frame.png"],
    "main command (fit)": ["fit", "--report", "report.json", "--out", "fit-out"],
}


def startup_rows(commands: dict | None = None, runs: int = 2) -> list[dict]:
    """Each command run `runs` times in a new Python process (`python -m jsmoke`), in a
    fresh temporary folder with an empty compile cache of its own (JSMOKE_CACHE_DIR): run 1
    compiles, later runs read back. Returns one dict per command: name, argv, wall seconds
    of each run, exit codes, and the last line of a failed run's stderr."""
    rows = []
    for name, argv in (commands or STARTUP_COMMANDS).items():
        with tempfile.TemporaryDirectory(prefix="jsmoke-startup-") as tmp:
            env = dict(os.environ, JSMOKE_CACHE_DIR=str(Path(tmp) / "cache"))
            walls, codes, err = [], [], ""
            for _ in range(runs):
                t = time.perf_counter()
                p = subprocess.run([sys.executable, "-m", "jsmoke", *argv], cwd=tmp, env=env,
                                   capture_output=True, text=True)
                walls.append(time.perf_counter() - t)
                codes.append(p.returncode)
                if p.returncode and not err:
                    lines = p.stderr.strip().splitlines()
                    err = lines[-1] if lines else f"exit {p.returncode}"
        rows.append({"command": name, "argv": ["jsmoke", *argv], "wall_s": walls,
                     "exit_codes": codes, "error": err})
    return rows


def startup_line(r: dict) -> str:
    walls = " | ".join(f"{w:.2f} s" for w in r["wall_s"])
    bad = f" (failed: {r['error']})" if any(r["exit_codes"]) else ""
    return f"| `{' '.join(r['argv'])}` | {walls} |{bad}"
