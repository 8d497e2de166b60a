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
    from .._solvers import SOLVERS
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
    p.add_argument("--mask", default=None, metavar="smoke|FILE",
                   help="compare only these pixels: 'smoke' (where the smoke's coverage sum is "
                   ">= 0.3) or a .npy/.png of weights in [0, 1], (H, W) or one per image")
    p.add_argument("--noise", default=None, metavar="FILE|none",
                   help="the targets' per-pixel standard error (default: TARGET.noise.npy "
                   "beside a target, as jsmoke reference writes); residuals are weighted by "
                   "its inverse variance and the report gives the noise floor; 'none' to "
                   "ignore it")
    p.add_argument("--plate", default=None, metavar="PLATE.npy",
                   help="a clean plate: the same view(s) without smoke (.npy, like the "
                   "targets); the model's smoke is composited over it instead of over the "
                   "model's meshes, whose parameters are then not fitted")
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
    p.add_argument("--ladder", action="store_true",
                   help="fit each rung of the model ladder (additive, over, each with and "
                   "without light falloff) to the targets, tabulate and chart them, and "
                   "choose the smallest rung that explains the targets (within 1.25x the "
                   "noise RMS on smoke pixels)")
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
    from .._stored_jit import programs_key, read_ahead

    if args.max_steps is not None and args.max_steps < 1:
        raise UserError(f"--max-steps must be >= 1, got {args.max_steps}")
    for name in ("rtol", "atol"):     # argparse's float() takes nan and inf
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise UserError(f"--{name} must be finite and > 0, got {v}")
    report_path, out_dir = _check_outputs(args)
    if args.ladder:
        return cmd_ladder(args, report_path, out_dir)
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

    if args.plate and not args.targets:
        raise UserError("--plate goes with --target (the plate is the targets' view without "
                        "smoke)")
    # names the user gives are checked before the seconds of preparation
    names = parse_names(args.params, None) if args.params is not None else None
    # the stored executables this fit used last time read back while it prepares
    with read_ahead("fit", programs_key(scene), frames, args.solver):
        prepared = prepare(scene, frames=frames)
        names = names or default_names(prepared.cfg)
        if args.plate:
            prepared, names = plated(args.plate, prepared, names)
        start = start_values(scene, names, init)
        truth = None
        if targets is None:
            targets = render_targets(scene, prepared, frames, args.target_backend)
            truth = {k: getattr(scene.params, k) for k in PARAM_NAMES}
        source = [str(p) for p in args.targets] or f"rendered by {args.target_backend} at [params]"
        shown = ", ".join(source) if isinstance(source, list) else source

        weights, noise, mask = pixel_weights(args, prepared, weights)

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
    floor = noise_floor(prepared, targets, res, noise, mask)
    if floor:
        print(floor.pop("line"))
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
                   size=[r.width, r.height], targets=source, mask=args.mask,
                   noise_floor=floor or None)
        from .._stored_jit import result_stats as kept
        from .._stored_jit import stats as stored
        # this process's compiled programs: read back from disk, or compiled (and written);
        # and the outputs of prepare's stages read back or written (`stored_jit(keep=True)`)
        rep["stored_executables"] = dict(stored)
        rep["kept_stage_outputs"] = dict(kept)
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


def plated(path, prepared, names):
    """(prepared with the plate in place of the mesh colour, names without the mesh
    parameters the plate makes inert)."""
    from .._io import read_target
    from .._plate import MESH_PARAMS, PlateError, with_plate
    try:
        prepared = with_plate(prepared, read_target(path).image)
    except PlateError as e:
        raise UserError(f"--plate {path}: {e}") from None
    kept = tuple(n for n in names if n not in MESH_PARAMS)
    if not kept:
        raise UserError(f"--plate {path}: leaves no parameter to fit")
    print(f"plate: {path} (the meshes' colour; not fitted: "
          f"{', '.join(n for n in names if n in MESH_PARAMS) or 'none'})")
    return prepared, kept


def pixel_weights(args, prepared, weights):
    """(weights [K, H, W] or None, noise [K, H, W, 3] or None, mask [K, H, W] or None): the
    target files' own weights times the --mask times the noise's inverse variance."""
    from .._weights import (
        MaskError,
        inverse_variance,
        noise_sidecar,
        read_mask,
        read_noise,
        smoke_mask,
    )
    shape = (prepared.count, prepared.cfg.height, prepared.cfg.width)
    try:
        mask = None
        if args.mask == "smoke":
            if not prepared.cfg.has_smoke:
                raise UserError("--mask smoke: the scene has no smoke")
            mask = smoke_mask(prepared.frames.smoke.coverage_sum)
            if not mask.any():
                raise UserError("--mask smoke: no pixel has smoke")
        elif args.mask is not None:
            mask = read_mask(args.mask, shape)
        noise = None
        if args.noise not in (None, "none"):
            noise = read_noise(args.noise, shape)
        elif args.noise is None and args.targets:
            found = [noise_sidecar(t) for t in args.targets]
            if all(found):
                noise = np.concatenate([read_noise(f, (None,) + shape[1:]) for f in found], 0)
                if noise.shape[0] != shape[0]:
                    raise UserError(f"noise beside the targets: {noise.shape[0]} image(s) for "
                                    f"{shape[0]} target image(s)")
                print(f"noise: {', '.join(str(f) for f in found)}")
    except MaskError as e:
        raise UserError(str(e)) from None
    w = np.ones(shape, np.float32) if weights is None else np.asarray(weights, np.float32)
    if mask is not None:
        w = w * mask
        print(f"mask: {args.mask}, {int(np.count_nonzero(mask))} of {mask.size} pixels")
    if noise is not None:
        w = w * inverse_variance(noise)
    if not np.any(w > 0):
        raise UserError("every pixel has weight 0 (mask x target alpha)")
    return (None if weights is None and mask is None and noise is None else w), noise, mask


def noise_floor(prepared, targets, res, noise, mask) -> dict:
    """RMSE of the fit over the compared pixels and over the smoke's, beside the targets'
    noise RMS there (the floor a right model reaches: its ratio to the floor is ~1), or {}
    without a noise estimate."""
    if noise is None:
        return {}
    from .._render import render_params
    from .._weights import noise_rms, rmse, smoke_mask
    fit_img = render_params(prepared, _finite_or(res.params_fit, res.params_init))
    out = {"noise_rms": noise_rms(noise, mask), "rmse": rmse(fit_img, targets, mask)}
    out["ratio"] = out["rmse"] / out["noise_rms"] if out["noise_rms"] > 0 else float("inf")
    line = (f"noise floor: RMSE {out['rmse']:.4f} over the compared pixels, noise RMS "
            f"{out['noise_rms']:.4f} (ratio {out['ratio']:.2f})")
    if prepared.cfg.has_smoke:
        sm = smoke_mask(prepared.frames.smoke.coverage_sum)
        if sm.any():
            out["smoke_rmse"] = rmse(fit_img, targets, sm)
            out["smoke_noise_rms"] = noise_rms(noise, sm)
            out["smoke_ratio"] = out["smoke_rmse"] / max(out["smoke_noise_rms"], 1e-30)
            line += (f"; smoke pixels: RMSE {out['smoke_rmse']:.4f}, noise RMS "
                     f"{out['smoke_noise_rms']:.4f} (ratio {out['smoke_ratio']:.2f})")
    out["line"] = line
    return out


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


def cmd_ladder(args, report_path, out_dir) -> int:
    """`jsmoke fit --ladder`: one fit per rung to the same targets, a table, a chart."""
    from .._fit import MAX_STEPS, FitError, fit
    from .._ladder import RUNGS, RungResult, chart, choose, table
    from .._prepare import prepare
    from .._render import render_params
    from .._scene import SceneError, load_scene
    from .._weights import noise_rms, rmse, smoke_mask

    if not args.targets:
        raise UserError("--ladder needs --target (a reference to choose a rung for)")
    if args.params is not None:
        raise UserError("--ladder fits each rung's own parameters; drop --params")
    init = parse_init(args.init)
    base = load_scene(args.scene, args.overrides)
    r = base.render
    views = len(base.cameras)
    count = None if args.frames is None else args.frames * views
    targets, weights0, clip, notes = load_targets(args.targets, count, views, r.width,
                                                  r.height, args.target_encoding)
    for line in notes:
        print(f"target: {line}")
    frames = targets.shape[0] // views
    results, skipped = [], []
    for rung in RUNGS:
        try:
            scene = load_scene(args.scene, list(args.overrides) + list(rung.overrides))
        except SceneError as e:
            skipped.append((rung.name, str(e)))
            continue
        prepared = prepare(scene, frames=frames)
        names = default_names(prepared.cfg)
        if args.plate:
            prepared, names = plated(args.plate, prepared, names)
        weights, noise, mask = pixel_weights(args, prepared, weights0)
        start = start_values(scene, names, init)
        print(f"rung {rung.name}: fit {', '.join(names)}", flush=True)
        try:
            # twice a single fit's budget: the opacity rungs' fits to a path-traced target
            # take 50-80 LM steps, and a rung cut at the cap would lose the choice unfairly
            steps = 2 * MAX_STEPS[args.solver] if args.max_steps is None else args.max_steps
            res = fit(prepared, targets, names, start, None, solver=args.solver,
                      max_steps=steps, rtol=args.rtol, atol=args.atol,
                      auto_freeze=args.auto_freeze, weights=weights, clip_model=clip)
        except FitError as e:
            raise UserError(str(e)) from None
        img = render_params(prepared, _finite_or(res.params_fit, res.params_init))
        sm = smoke_mask(prepared.frames.smoke.coverage_sum) if prepared.cfg.has_smoke else None
        has_sm = sm is not None and bool(sm.any())
        results.append(RungResult(
            rung=rung.name, names=tuple(res.fitted), params=dict(res.params_fit),
            converged=bool(res.converged), steps=int(res.num_steps),
            seconds_compile=float(res.seconds_compile),
            seconds_per_step=float(res.seconds_solve) / max(int(res.num_steps), 1),
            rmse=rmse(img, targets, mask), smoke_rmse=rmse(img, targets, sm) if has_sm else None,
            noise_rms=None if noise is None else noise_rms(noise, mask),
            smoke_noise_rms=None if noise is None or not has_sm else noise_rms(noise, sm),
            unidentifiable=list(res.identifiability.get("unidentifiable", [])),
            failure=res.failure, result=res.result))
        if out_dir is not None:
            start_img = render_params(prepared, res.params_init)
            slug = rung.name.replace(" + ", "_").replace(" ", "_")
            write_png(out_dir / f"panel_{slug}.png",
                      panel(targets, start_img, img, scene.color()))
    for name, why in skipped:
        print(f"rung {name}: not available ({why})")
    if not results:
        raise UserError("no rung of the ladder applies to this scene")
    chosen, why = choose(results)
    print(table(results, chosen))
    if chosen >= 0:
        print(f"chosen: {results[chosen].rung}: {why}")
    else:
        print(f"chosen: none: {why}")
    if out_dir is not None:
        chart(out_dir / "ladder.png", results, chosen,
              f"model ladder: {Path(args.targets[0]).name}")
        print(f"wrote {out_dir / 'ladder.png'} and one panel per rung")
    if report_path is not None:
        write_report(report_path, {
            "targets": [str(t) for t in args.targets], "mask": args.mask, "plate": args.plate,
            "rungs": [x.as_dict() for x in results],
            "skipped": [{"rung": n, "why": w} for n, w in skipped],
            "chosen": results[chosen].rung if chosen >= 0 else None, "why": why})
        print(f"wrote {report_path}")
    return 0 if chosen >= 0 else EXIT_FAILED
