"""`jsmoke fit`: recover the model's parameters from target images (see README: fitting).

Targets come from files (--target, .npy float linear RGB or PNG) or, without --target, are
rendered by the GL reference back end (or --target-backend jax) at the scene's [params], in
which case those are the truth the report compares against. The start is --init, else the
scene's [init], else each fitted parameter x1.5.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from ._common import EXIT_FAILED, UserError, add_scene_args

START_FACTOR = 1.5


def add_parser(subparsers) -> argparse.ArgumentParser:
    from .._fit import SOLVERS
    p = subparsers.add_parser(
        "fit", help="fit density, softness and the SCAO constants to target images",
        description="Fit the model's parameters to target images with optimistix. Without "
        "--target the targets are rendered at the scene's [params] (by the GL back end unless "
        "--target-backend jax) and the report compares the fit with them.")
    add_scene_args(p)
    p.add_argument("--target", dest="targets", action="extend", nargs="+", default=[],
                   metavar="FILE", help=".npy (H,W,3) or (F,H,W,3) float linear RGB, or PNG; "
                   "frames x views images in all, frame-major, in the order given")
    p.add_argument("--target-encoding", choices=("auto", "linear", "srgb"), default="auto",
                   help="how target files encode light: auto (8/16-bit images sRGB-decoded, "
                   "float .npy/.exr linear), linear (integers only scaled), srgb")
    p.add_argument("--params", default=None, metavar="NAME,NAME",
                   help="parameters to fit (default: those of the passes the scene builds)")
    p.add_argument("--init", dest="init", action="append", default=[], metavar="NAME=VALUE",
                   help="start value of a parameter (default: the scene's [init], else x1.5)")
    p.add_argument("--solver", choices=SOLVERS, default="lm")
    p.add_argument("--max-steps", type=int, default=None,
                   help="step budget (default per solver: lm, gn, dogleg 50; bfgs 200; "
                   "nelder-mead 1000)")
    p.add_argument("--rtol", type=float, default=1e-5, help="tolerance on the scaled unknowns")
    p.add_argument("--atol", type=float, default=1e-4)
    p.add_argument("--target-backend", choices=("gl", "jax"), default="gl",
                   help="back end that renders the targets when no --target is given")
    p.add_argument("--no-auto-freeze", dest="auto_freeze", action="store_false",
                   help="keep fitting parameters found unidentifiable (default: refit with "
                   "them frozen at their start, said in the report)")
    p.add_argument("--report", default=None, metavar="REPORT.json", help="write the report")
    p.add_argument("--save-params", default=None, metavar="PARAMS.toml",
                   help="write the fitted parameters as a [params] table (jsmoke render "
                   "--params reads it; any scene accepts it)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write panel.png (target | start | fit | |fit-target| x 10) and "
                   "loss.png here")
    p.add_argument("-q", "--quiet", action="store_true", help="no per-step progress")
    p.set_defaults(func=cmd_fit)
    return p


# --- argument parsing ----------------------------------------------------------------------

def parse_names(text: str | None, default: tuple) -> tuple:
    from .._fit import FitError, check_names
    if text is None:
        return default
    try:
        return check_names(tuple(n.strip() for n in text.split(",") if n.strip()))
    except FitError as e:
        raise UserError(f"--params: {e}") from None


def parse_init(items: list) -> dict:
    from .._fit import FitError, check_params
    out = {}
    for it in items:
        if "=" not in it:
            raise UserError(f"--init {it}: expected name=value")
        k, v = (s.strip() for s in it.split("=", 1))
        try:
            val = float(v)
        except ValueError:
            raise UserError(f"--init {it}: {v!r} is not a number") from None
        try:
            out.update(check_params({k: val}, f"--init {it}: "))
        except FitError as e:
            raise UserError(str(e)) from None
    return out


def default_names(cfg) -> tuple:
    """`jsmoke._fit.default_names` (kept here for the callers that import it from here)."""
    from .._fit import default_names as names
    return names(cfg)


def start_values(scene, names, init: dict) -> dict:
    """Start of each fitted parameter: --init, else the scene's [init], else START_FACTOR x
    the scene's [params]. Frozen parameters stay at [params] unless --init names them."""
    given = dict(scene.init)
    start = {n: given.get(n, START_FACTOR * getattr(scene.params, n)) for n in names}
    start.update(init)
    return start


def load_targets(paths: list, count: int | None, views: int, width: int, height: int,
                 encoding: str = "auto"):
    """Read and stack target files: (images [K, H, W, 3] linear, weights [K, H, W] or None,
    clip: whether the model is clipped to [0, 1] like a quantised target, notes: one line
    per file). K must be a multiple of `views` and, when `count` is given, equal to it."""
    from .._io import read_target, residual_weights
    arrs, weights, notes = [], [], []
    clip = False
    for p in paths:
        t = read_target(p, encoding=encoding)
        a = t.image
        if a.shape[-3:-1] != (height, width):
            raise UserError(f"--target {p}: expected {width}x{height} images (shape "
                            f"{'(F, ' if a.ndim == 4 else '('}{height}, {width}, 3)), got shape "
                            f"{tuple(a.shape)}")
        w = residual_weights(t)
        w = np.ones(a.shape[:-1], np.float32) if w is None else w
        arrs.append(a[None] if a.ndim == 3 else a)
        weights.append(w[None] if w.ndim == 2 else w)
        clip = clip or bool(t.quantised)
        notes.append(t.summary())
    images = np.concatenate(arrs, 0)
    w = np.concatenate(weights, 0)
    if count is not None and images.shape[0] != count:
        raise UserError(f"--target: expected {count} image(s) ({count // views} frame(s) x "
                        f"{views} view(s)) of shape ({height}, {width}, 3), got "
                        f"{images.shape[0]}")
    if images.shape[0] % views:
        raise UserError(f"--target: {images.shape[0]} image(s) do not split into {views} views")
    return images, (None if np.all(w == 1.0) else w), clip, notes


# --- outputs -------------------------------------------------------------------------------

def _json_safe(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return _json_safe(x.item())
    return x


def write_text(path: Path, text: str):
    """A text file, whole or not at all (an OSError becomes a one-line OutputError)."""
    from .._io import OutputError, atomic_write
    try:
        atomic_write(path, lambda t: Path(t).write_text(text))
    except OSError as e:
        raise OutputError(f"{path}: cannot write: {e.strerror or e}") from None


def write_png(path: Path, img: np.ndarray):
    """An 8-bit image as it is (no colour pipeline), whole or not at all."""
    import imageio.v3 as iio

    from .._io import atomic_write
    atomic_write(path, lambda t: iio.imwrite(t, img))


def write_report(path: Path, report: dict):
    write_text(path, json.dumps(_json_safe(report), indent=2, allow_nan=False) + "\n")


PANEL_LABELS = ("target", "start", "fit", "|fit - target|")


def panel(targets, start, fitted, color, gain: float = 10.0, min_tile: int = 128) -> np.ndarray:
    """uint8 [rows * h, 4 * w, 3]: target | start | fit | |fit - target| x gain, one row per
    frame/view, each tile labelled. The images go through the scene's colour pipeline
    (`color`, a ColorSettings); the difference (mean over channels, x gain, clipped at 1) is
    drawn with the magma colour map. Small images are enlarged (nearest pixel) to at least
    `min_tile` pixels high."""
    import matplotlib

    from .._color import display

    targets, start, fitted = (np.asarray(a, np.float32) for a in (targets, start, fitted))
    diff = matplotlib.colormaps["magma"](
        np.clip(gain * np.abs(fitted - targets).mean(-1), 0.0, 1.0))[..., :3]
    rows = [np.concatenate([display(t, color), display(s, color), display(f, color), d], 1)
            for t, s, f, d in zip(targets, start, fitted, diff)]
    img = np.concatenate(rows, 0)
    k = max(1, -(-min_tile // targets.shape[1]))
    if k > 1:
        img = np.repeat(np.repeat(img, k, 0), k, 1)
    tile_w = img.shape[1] // 4
    labels = [*PANEL_LABELS[:3], f"{PANEL_LABELS[3]} x{gain:g}"]
    return _labelled(np.round(255.0 * np.clip(img, 0.0, 1.0)).astype(np.uint8), labels, tile_w)


def _labelled(img: np.ndarray, labels, tile_w: int) -> np.ndarray:
    """img with each column's label written in its top-left corner (same size out)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = img.shape[:2]
    dpi = 100
    fig = plt.figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    try:
        ax = fig.add_axes((0, 0, 1, 1))
        ax.imshow(img, interpolation="nearest")
        ax.set_axis_off()
        for i, label in enumerate(labels):
            ax.text(i * tile_w + 4, 4, label, color="white", fontsize=8, va="top",
                    bbox=dict(facecolor="black", alpha=0.6, pad=1.5, linewidth=0))
        fig.canvas.draw()
        out = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    finally:
        plt.close(fig)
    return out


def write_loss_curve(path: Path, res):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .._io import atomic_write
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    h = np.asarray(res.history, np.float64)
    ax.semilogy(np.arange(h.size), np.maximum(h, 1e-30), marker=".")
    ax.set_xlabel("solver step")
    ax.set_ylabel("loss  0.5 |r|^2")
    ax.set_title(f"{res.solver}: {'converged' if res.converged else 'failed'}, "
                 f"{res.num_steps} steps")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    try:
        atomic_write(path, lambda t: fig.savefig(t, format="png"))
    finally:
        plt.close(fig)


def _check_outputs(args):
    from .._io import OutputError, check_writable
    report = out = None
    if args.out:
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise OutputError(f"--out {out}: exists and is not a folder")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"--out {out}: cannot create: {e.strerror or e}") from None
    if args.report:
        report = Path(args.report)
        if report.suffix.lower() != ".json":
            raise UserError(f"--report {report}: must be a .json file")
        check_writable(report, 1, kinds=(".json",))
    if args.save_params:
        check_writable(args.save_params, 1, kinds=(".toml",))
    return report, out


# --- the command ---------------------------------------------------------------------------

def render_targets(scene, prepared, frames: int, backend: str) -> np.ndarray:
    from .._params import Params
    params = Params.from_scene(scene)
    if backend == "jax":
        from .._render import render_params
        return render_params(prepared, params.as_dict())
    try:
        from ..gl import GLRenderer
    except ImportError as e:
        raise UserError(f"the GL back end cannot be loaded ({e}); use --target-backend jax "
                        "or give --target") from None
    with GLRenderer() as gl:
        res = gl.render_scene(scene, params, frames=frames, views=tuple(range(len(scene.cameras))))
    return np.asarray(res.frames, np.float32)


def cmd_fit(args) -> int:
    from .._fit import FitError, fit
    from .._params import PARAM_NAMES
    from .._prepare import prepare
    from .._render import render_params
    from .._scene import load_scene

    if args.max_steps is not None and args.max_steps < 1:
        raise UserError(f"--max-steps must be >= 1, got {args.max_steps}")
    for name in ("rtol", "atol"):     # argparse's float() takes nan and inf
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise UserError(f"--{name} must be finite and > 0, got {v}")
    report_path, out_dir = _check_outputs(args)
    scene = load_scene(args.scene, args.overrides)
    if args.frames is not None and args.frames < 1:
        raise UserError(f"--frames must be >= 1, got {args.frames}")
    init = parse_init(args.init)
    views = len(scene.cameras)
    r = scene.render

    targets = weights = None
    clip = False
    frames = args.frames if args.frames is not None else r.frames
    if args.targets:
        count = None if args.frames is None else frames * views
        targets, weights, clip, notes = load_targets(args.targets, count, views, r.width,
                                                     r.height, args.target_encoding)
        for line in notes:
            print(f"target: {line}")
        frames = targets.shape[0] // views

    # names the user gives are checked before the seconds of preparation
    names = parse_names(args.params, None) if args.params is not None else None
    prepared = prepare(scene, frames=frames)
    names = names or default_names(prepared.cfg)
    start = start_values(scene, names, init)
    truth = None
    if targets is None:
        targets = render_targets(scene, prepared, frames, args.target_backend)
        truth = {k: getattr(scene.params, k) for k in PARAM_NAMES}
    source = [str(p) for p in args.targets] or f"rendered by {args.target_backend} at [params]"
    shown = ", ".join(source) if isinstance(source, list) else source

    print(f"fit: {', '.join(names)} to {prepared.count} image(s) ({frames} frame(s) x {views} "
          f"view(s)) at {r.width}x{r.height}; targets {shown}; "
          f"solver {args.solver}")

    def progress(step, loss, size):
        if not args.quiet:
            print(f"  step {step:3d}  loss {loss:.6e}  |du| {size:.3e}", flush=True)

    try:
        res = fit(prepared, targets, names, start, truth, solver=args.solver,
                  max_steps=args.max_steps, rtol=args.rtol, atol=args.atol, progress=progress,
                  auto_freeze=args.auto_freeze, weights=weights, clip_model=clip)
    except FitError as e:
        raise UserError(str(e)) from None

    _print_table(res)
    if res.auto_frozen:
        print(f"auto-frozen at their start (unidentifiable): {', '.join(res.auto_frozen)}")
    elif res.identifiability.get("unidentifiable"):
        print(f"unidentifiable: {', '.join(res.identifiability['unidentifiable'])}")
    print(res.summary())

    if args.save_params:
        from .._scene import params_toml
        write_text(Path(args.save_params), params_toml(res.params_fit))
        print(f"wrote {args.save_params}")
    if report_path is not None:
        rep = res.to_report()
        rep.update(scene=str(scene.path), frames=frames, views=views,
                   size=[r.width, r.height], targets=source)
        write_report(report_path, rep)
        print(f"wrote {report_path}")
    if out_dir is not None:
        start_img = render_params(prepared, res.params_init)
        fit_img = render_params(prepared, _finite_or(res.params_fit, res.params_init))
        write_png(out_dir / "panel.png", panel(targets, start_img, fit_img, scene.color()))
        write_loss_curve(out_dir / "loss.png", res)
        print(f"wrote {out_dir / 'panel.png'} and {out_dir / 'loss.png'}")
    if not res.converged:
        print(f"jsmoke: fit failed: {res.failure}", file=sys.stderr)
        return EXIT_FAILED
    return 0


def _finite_or(params: dict, fallback: dict) -> dict:
    return {k: v if math.isfinite(v) else fallback[k] for k, v in params.items()}


def _print_table(res):
    err = res.relative_error or {}
    print(f"  {'parameter':14s} {'true':>11s} {'start':>11s} {'fit':>11s} {'rel. error':>10s}")
    for k in res.params_fit:
        t = (res.params_true or {}).get(k)
        tag = "" if k in res.fitted else "  (frozen)"
        print(f"  {k:14s} {'' if t is None else f'{t:11.6g}':>11s} {res.params_init[k]:11.6g} "
              f"{res.params_fit[k]:11.6g} {f'{err[k]:.2e}' if k in err else '':>10s}{tag}")
