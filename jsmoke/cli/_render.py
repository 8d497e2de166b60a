"""`jsmoke render`: frames of a scene, by the JAX path or the GL reference."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ._common import add_scene_args, load


def add_parser(sub):
    r = sub.add_parser("render", help="render frames of a scene")
    add_scene_args(r)
    r.add_argument("-o", "--output", default=None,
                   help="output .png (one frame) or .gif/.mp4 (animation)")
    r.add_argument("--raw", default=None, metavar="OUT.npy",
                   help="also write the float linear-RGB frame(s), (H,W,3) or (F,H,W,3)")
    r.add_argument("--backend", choices=("jax", "gl"), default="jax")
    r.add_argument("--params", default=None, metavar="PARAMS.toml",
                   help="take [params] from this file (what jsmoke fit --save-params writes)")
    r.add_argument("--loop", action="store_true",
                   help="JAX: draw each frame as it comes with the compiled frame loop "
                   "(particle steps, shadow map, shading and smoke in one program a frame, "
                   "nothing prepared ahead): the first frame in seconds")
    r.add_argument("-v", "--verbose", action="store_true",
                   help="print the execution layout the JAX path resolved for this device")
    r.set_defaults(func=cmd_render)
    return r


def cmd_render(args) -> int:
    from tqdm import tqdm

    from .._io import check_writable, stream_frames, write_frames, write_raw
    from .._params import Params

    scene, frames = load(args)
    if args.params:
        from .._scene import read_params_file, with_params
        scene = with_params(scene, read_params_file(args.params))
    out = Path(args.output) if args.output else Path("jsmoke.png" if frames == 1 else "jsmoke.gif")
    check_writable(out, frames)
    if args.raw:
        check_writable(args.raw, frames, kinds=(".npy",))
    params = Params.from_scene(scene)
    if args.loop and args.backend != "jax":
        from ._common import UserError
        raise UserError("--loop is the JAX path's frame loop; drop --backend gl")
    fps = 1.0 / (scene.render.dt * scene.render.steps_per_frame)
    if args.loop and not args.raw:
        # each frame goes to the writer as the loop draws it; none is kept as floats
        stats = {}
        stream_frames(out, loop_frames(scene, params, frames, progress=tqdm, stats=stats),
                      frames, fps=fps, color=scene.color())
    else:
        if args.loop:   # --raw wants every float frame: kept
            stats = {}
            imgs = np.stack(list(loop_frames(scene, params, frames, progress=tqdm,
                                             stats=stats)))
        else:
            imgs, stats = render_frames(scene, params, frames, args.backend, progress=tqdm)
        if args.verbose and "layout" in stats:
            print(stats["layout"])
        if args.verbose and args.backend == "jax":
            from .._stored_jit import result_stats as kept
            from .._stored_jit import stats as stored
            print(f"stored executables: {stored['loaded']} read back, {stored['compiled']} "
                  f"compiled ({stored['stored']} written); kept stage outputs: "
                  f"{kept['read']} read back, {kept['written']} written")
        write_frames(out, imgs, fps=fps, color=scene.color())
        if args.raw:
            write_raw(args.raw, imgs[0] if frames == 1 else imgs)
    r = scene.render
    if args.loop:
        # each later frame timed from its turn to its arrival on the host, the next frame
        # dispatched first (drawn while the consumer takes this one)
        wait = ", each the wait for it with the next one dispatched" if frames > 1 else ""
        print(f"jax loop: {frames} frame(s) at {r.width}x{r.height}, {scene.smoke.count} "
              f"particles; setup {stats['setup']:.2f} s, first frame {stats['first']:.2f} s "
              f"after setup (compile included), then {1e3 * stats['per_frame']:.1f} ms a frame "
              f"(median of {stats['timed']}{wait}); wrote {out}"
              + (f" and {args.raw}" if args.raw else ""))
        return 0
    print(f"{args.backend}: {frames} frame(s) at {r.width}x{r.height}, "
          f"{scene.smoke.count if scene.smoke else 0} particles; prepare {stats['prepare']:.2f} s, "
          f"compile {stats['compile']:.2f} s, per frame {1e3 * stats['per_frame']:.1f} ms "
          f"(median of {stats['timed']}"
          + (f" batches on {stats['devices']} devices" if stats.get("devices", 1) > 1 else "")
          + f"); wrote {out}" + (f" and {args.raw}" if args.raw else ""))
    return 0


def render_frames(scene, params, frames: int, backend: str = "jax", progress=None):
    """Render `frames` frames of camera 0; returns ([F, H, W, 3] float32, timing dict).
    With several JAX devices the frames are split across them and rendered in batches of
    one frame per device; per_frame is then a batch's time / its frames (see _sharding)."""
    if backend == "gl":
        from ..gl import GLRenderer
        t0 = time.perf_counter()
        with GLRenderer() as gl:
            t1 = time.perf_counter()
            # the first draw makes llvmpipe (or the driver) compile the shaders: time the
            # second run, whole (upload, particle steps, passes, readback) over its frames
            gl.render_scene(scene, params, frames=frames, views=(0,))
            t2 = time.perf_counter()
            res = gl.render_scene(scene, params, frames=frames, views=(0,))
            t3 = time.perf_counter()
        return res.frames, {"prepare": t1 - t0, "compile": (t2 - t1) - (t3 - t2),
                            "per_frame": (t3 - t2) / frames, "timed": frames}
    from .._stored_jit import programs_key, read_ahead

    # the stored executables this render used last time read back while it prepares
    with read_ahead("render", programs_key(scene), frames):
        return _render_jax(scene, params, frames, progress)


def _render_jax(scene, params, frames: int, progress):
    import jax

    from .._prepare import prepare
    from .._render import render_jit
    from .._sharding import frame_devices, render_batched

    t0 = time.perf_counter()
    # each frame is drawn once, at these parameters: no fragment cache unless one is asked for
    prep = prepare(scene, frames=frames, views=(0,), once=True)
    jax.block_until_ready(prep.frames)
    t1 = time.perf_counter()
    sm = prep.frames.smoke
    cached = prep.cfg.cached or (sm is not None and sm.opacity is not None)
    layout = (f"{prep.cfg.layout.describe()}; splat bound {prep.cfg.splat_bound}; fragments "
              + ("cached" if cached else "not cached"))
    devices = frame_devices(None, frames)
    if len(devices) > 1:
        imgs, t_compile, times = render_batched(params, prep.frames, prep.cfg, devices, progress)
        return imgs, {"prepare": t1 - t0, "compile": t_compile,
                      "per_frame": float(np.median(times)), "timed": len(times),
                      "devices": len(devices), "layout": layout}
    first = prep.frame(0)
    img = render_jit(params, first, prep.cfg)
    img.block_until_ready()
    t2 = time.perf_counter()
    out = []
    times = []
    it = range(frames)
    if progress is not None and frames > 1:
        it = progress(it, desc="render", unit="frame")
    for k in it:
        if k == 0:       # drawn already, by the call that compiled (timed apart, below)
            out.append(np.asarray(img))
            continue
        fr = prep.frame(k)
        ta = time.perf_counter()
        im = render_jit(params, fr, prep.cfg)
        im.block_until_ready()
        times.append(time.perf_counter() - ta)
        out.append(np.asarray(im))
    if frames == 1:  # a few runs, so that the figure is a steady-state median
        for _ in range(5):
            ta = time.perf_counter()
            render_jit(params, first, prep.cfg).block_until_ready()
            times.append(time.perf_counter() - ta)
    return np.stack(out), {"prepare": t1 - t0, "compile": t2 - t1,
                           "per_frame": float(np.median(times)), "timed": len(times),
                           "layout": layout}


def loop_frames(scene, params, frames: int, progress=None, stats: dict | None = None):
    """Yield `frames` frames [H, W, 3] float32 of camera 0, each on the host as soon as the
    compiled frame loop (`_loop`) has drawn it; frame k + 1 is dispatched before frame k is
    handed out, so that the device draws it while the consumer writes frame k. When the
    last is out, `stats` (a dict, if given) holds the timings: setup (what the frames
    share), first (the first frame, its compile included), per_frame (median over the later
    frames of the time the stream waited for each, the next frame's dispatch included: the
    frame's cost beyond what the consumer took, as little as its transfer where the
    consumer is the slower; or of 5 reruns of the first, each waited for, when there is
    one)."""
    from .._loop import make_loop
    stats = {} if stats is None else stats
    t0 = time.perf_counter()
    lp = make_loop(scene, frames)
    t1 = time.perf_counter()
    # the loop's own stream (`FrameLoop.run`): each frame checked before it comes, the next
    # one dispatched first
    stream = lp.run(params)
    first = np.asarray(next(stream))     # on the host: the frame is ready
    t2 = time.perf_counter()
    stats.update(setup=t1 - t0, first=t2 - t1)
    yield first
    times = []
    it = range(1, frames)
    if progress is not None and frames > 1:
        it = progress(it, desc="render", unit="frame")
    for _ in it:
        ta = time.perf_counter()
        frame = np.asarray(next(stream))
        times.append(time.perf_counter() - ta)
        yield frame
    if frames == 1:
        for _ in range(5):
            ta = time.perf_counter()
            np.asarray(lp.step(params, lp.initial)[1])
            times.append(time.perf_counter() - ta)
    stats.update(per_frame=float(np.median(times)), timed=len(times))
