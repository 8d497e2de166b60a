"""The `jsmoke` command line. Every user error is one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

EXIT_USAGE = 2


class UserError(Exception):
    """Anything the user can fix: printed as one line, exit code 2."""


def _user_errors():
    """The exception types that mean bad input rather than a bug."""
    from ._io import OutputError
    from ._scene import SceneError
    from ._splat import FootprintError
    kinds = [SceneError, FootprintError, OutputError, UserError]
    try:
        from .gl import GLUnavailable
        kinds.append(GLUnavailable)
    except ImportError:
        pass
    return tuple(kinds)


def _add_scene_args(p: argparse.ArgumentParser):
    p.add_argument("scene", nargs="?", default=None,
                   help="scene TOML file (default: the bundled data/scenes/default.toml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene key, e.g. --set render.width=128 (TOML values)")
    p.add_argument("--frames", type=int, default=None, help="number of frames")


def _load(args):
    from ._scene import load_scene
    scene = load_scene(args.scene, args.overrides)
    frames = args.frames if args.frames is not None else scene.render.frames
    if frames < 1:
        raise UserError(f"--frames must be >= 1, got {frames}")
    return scene, frames


def cmd_render(args) -> int:
    from tqdm import tqdm

    from ._io import check_writable, write_frames, write_raw
    from ._render import Params

    scene, frames = _load(args)
    out = Path(args.output) if args.output else Path("jsmoke.png" if frames == 1 else "jsmoke.gif")
    check_writable(out, frames)
    if args.raw:
        check_writable(args.raw, frames, kinds=(".npy",))
    params = Params.from_scene(scene)
    imgs, stats = render_frames(scene, params, frames, args.backend, progress=tqdm)
    write_frames(out, imgs, fps=1.0 / (scene.render.dt * scene.render.steps_per_frame))
    if args.raw:
        write_raw(args.raw, imgs[0] if frames == 1 else imgs)
    r = scene.render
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
        from .gl import GLRenderer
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
    import jax

    from ._render import prepare, render_jit
    from ._sharding import frame_devices, render_batched

    t0 = time.perf_counter()
    prep = prepare(scene, frames=frames, views=(0,))
    jax.block_until_ready(prep.frames)
    t1 = time.perf_counter()
    devices = frame_devices(None, frames)
    if len(devices) > 1:
        imgs, t_compile, times = render_batched(params, prep.frames, prep.cfg, devices, progress)
        return imgs, {"prepare": t1 - t0, "compile": t_compile,
                      "per_frame": float(np.median(times)), "timed": len(times),
                      "devices": len(devices)}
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
        fr = prep.frame(k)
        ta = time.perf_counter()
        im = render_jit(params, fr, prep.cfg)
        im.block_until_ready()
        times.append(time.perf_counter() - ta)
        out.append(np.asarray(im))
    if frames == 1:  # a few more runs, so that the figure is a steady-state median
        times = []
        for _ in range(5):
            ta = time.perf_counter()
            render_jit(params, first, prep.cfg).block_until_ready()
            times.append(time.perf_counter() - ta)
    return np.stack(out), {"prepare": t1 - t0, "compile": t2 - t1,
                           "per_frame": float(np.median(times)), "timed": len(times)}


def cmd_compare(args) -> int:
    from ._compare import compare, format_table, jax_buffers
    from ._io import check_writable, write_frames
    from ._render import Params, prepare
    from .gl import GLRenderer

    scene, frames = _load(args)
    diff = Path(args.diff)
    check_writable(diff, 1)
    params = Params.from_scene(scene)
    t0 = time.perf_counter()
    prep = prepare(scene, frames=frames)
    jx = jax_buffers(scene, prep, params)
    t1 = time.perf_counter()
    with GLRenderer() as gl:
        res = gl.render_scene(scene, params, frames=frames, mesh=prep.mesh)
    t2 = time.perf_counter()
    rows = compare(res, jx)
    r = scene.render
    print(f"{scene.path}: {frames} frame(s) x {len(scene.cameras)} camera(s) at "
          f"{r.width}x{r.height}, {scene.smoke.count if scene.smoke else 0} particles; "
          f"JAX {t1 - t0:.1f} s (with compile), GL {t2 - t1:.1f} s")
    print(format_table(rows))
    # the diff image: GL | JAX | 10 x |GL - JAX| of the first frame
    a, b = res.frames[0], jx["frames"][0]
    write_frames(diff, np.concatenate([a, b, 10.0 * np.abs(a - b)], axis=1))
    print(f"wrote {diff} (GL | JAX | 10 x |difference|, frame 0)")
    return 0 if all(row.ok for row in rows) else 1


def cmd_bench(args) -> int:
    import jax

    from . import _bench as B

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
    raster = B.bench_raster(size=128 if args.quick else 512, repeats=args.repeats)
    print(f"G-buffer + shadow map: {raster}")
    over = ["render.width=64", "render.height=64", "smoke.per_slot=16",
            "render.splat_bound=24"] if args.quick else \
        (["render.width=512", "render.height=512", "smoke.per_slot=7282",
          "render.splat_bound=96"] if gpu else [])
    fit = B.fit_seconds(None, over)
    print(f"fit: {fit}")
    rows = B.run_sweep(out, gpu=gpu, quick=args.quick, repeats=args.repeats,
                       with_gl=not args.no_gl, knobs=knobs)
    if not args.no_solvers:
        B.run_solvers(out, None, over if args.quick else ["render.width=96", "render.height=96",
                      "smoke.per_slot=24", "render.splat_bound=24"], tag=tag)
    lines = B.targets_report(rows, raster, fit, gpu)
    import json
    (out / f"summary_{tag}.json").write_text(json.dumps(
        dict(device=rows[0].device, raster=raster, fit=fit, targets=lines), indent=2))
    print("\n".join(["targets:"] + ["  " + x for x in lines]))
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line naming the cause (like every other user error)
    instead of the usage block and a second line. Subparsers inherit the class."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"jsmoke: error: {self.prog}: {message} (see {self.prog} -h)\n")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="jsmoke", description="Real-time smoke with external "
                                 "shadows and SCAO, in JAX, with a moderngl reference path.")
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render frames of a scene")
    _add_scene_args(r)
    r.add_argument("-o", "--output", default=None,
                   help="output .png (one frame) or .gif/.mp4 (animation)")
    r.add_argument("--raw", default=None, metavar="OUT.npy",
                   help="also write the float linear-RGB frame(s), (H,W,3) or (F,H,W,3)")
    r.add_argument("--backend", choices=("jax", "gl"), default="jax")
    r.set_defaults(func=cmd_render)
    c = sub.add_parser("compare", help="render both back ends and compare buffer by buffer")
    _add_scene_args(c)
    c.add_argument("--diff", default="jsmoke-diff.png",
                   help="diff image GL | JAX | 10 x |difference| (default jsmoke-diff.png)")
    c.set_defaults(func=cmd_compare)
    b = sub.add_parser("bench", help="speed against accuracy: sweeps, charts, speed targets")
    b.add_argument("--out", default="bench-out", help="folder for CSV, charts and summary")
    b.add_argument("--quick", action="store_true", help="tiny settings (a smoke test)")
    b.add_argument("--repeats", type=int, default=10)
    b.add_argument("--no-gl", action="store_true", help="skip the GL back end")
    b.add_argument("--no-solvers", action="store_true", help="skip the per-solver fit chart")
    b.add_argument("--knobs", default=None, metavar="K1,K2",
                   help="sweep only these knobs, in this order (particles, size, shadow_map, "
                        "bound_scale, shadow_mode, scao_mode; base: none); the base row "
                        "always")
    b.set_defaults(func=cmd_bench)
    from ._fit_cli import add_fit_parser
    add_fit_parser(sub)
    return ap



def main(argv=None) -> int:
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:     # a usage error (printed) or --help: the exit code, in-process
        return e.code if isinstance(e.code, int) else EXIT_USAGE
    try:
        return args.func(args)
    except _user_errors() as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"jsmoke: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("jsmoke: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
