"""`jsmoke reference`: a physically based target of a scene, path traced by Mitsuba 3.

Writes TARGET.npy (the mean of independent batches, float linear RGB, (H, W, 3) for one
frame, (F, H, W, 3) for several), TARGET.noise.npy (its per-pixel standard error, same shape)
and TARGET.json (spp, seed, seconds, noise RMS, what the export could not match).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from .._reference import MAX_DEPTH
from ._common import UserError, add_scene_args, load


def add_parser(sub):
    p = sub.add_parser("reference", help="path trace a physically based target with Mitsuba 3",
                       description="Render the scene as a physically based reference (Mitsuba "
                       "3, volpath; the smoke a heterogeneous medium voxelised from jsmoke's "
                       "own particles). Needs pip install -e '.[mitsuba]' and the system's "
                       "libLLVM (e.g. apt-get install libllvm19).")
    add_scene_args(p)
    p.add_argument("-o", "--output", required=True, metavar="TARGET.npy",
                   help="the target; TARGET.noise.npy and TARGET.json are written beside it")
    p.add_argument("--spp", type=int, default=1024, help="samples per pixel (default 1024)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batches", type=int, default=8,
                   help="independent renders of spp/batches samples whose spread is the noise "
                   "estimate (default 8, at least 2)")
    p.add_argument("--max-depth", type=int, default=MAX_DEPTH,
                   help=f"longest path (default {MAX_DEPTH})")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress")
    p.set_defaults(func=cmd_reference)
    return p


def sidecars(target: str | Path) -> tuple[Path, Path]:
    """(noise, metadata) paths beside a target: TARGET.noise.npy and TARGET.json."""
    t = Path(target)
    stem = t.with_suffix("")
    return Path(f"{stem}.noise.npy"), Path(f"{stem}.json")


def cmd_reference(args) -> int:
    from .._io import OutputError, atomic_write, check_writable
    from .._reference import ReferenceError, mitsuba, render

    out = Path(args.output)
    if out.suffix.lower() != ".npy":
        raise UserError(f"{out}: the reference is written as a .npy file")
    check_writable(out, 1, kinds=(".npy",))
    for name, v, lo in (("--spp", args.spp, 1), ("--batches", args.batches, 2),
                        ("--max-depth", args.max_depth, 1)):
        if v < lo:
            raise UserError(f"{name} must be >= {lo}, got {v}")
    if args.spp < args.batches:
        raise UserError(f"--spp ({args.spp}) must be >= --batches ({args.batches})")
    scene, frames = load(args)
    try:
        mitsuba()
    except ReferenceError as e:
        raise UserError(str(e)) from None

    def progress(f, b):
        if not args.quiet:
            print(f"\rframe {f + 1}/{frames}: batch {b + 1}/{args.batches}", end="",
                  file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    ref = render(scene, frames, spp=args.spp, seed=args.seed, batches=args.batches,
                 max_depth=args.max_depth, progress=progress)
    if not args.quiet:
        print(file=sys.stderr)
    ref.meta["overrides"] = list(args.overrides)
    ref.meta["wall_seconds"] = round(time.perf_counter() - t0, 3)
    noise_path, meta_path = sidecars(out)
    squeeze = (lambda a: a[0]) if frames == 1 else (lambda a: a)
    try:
        atomic_write(noise_path, lambda t: np.save(t, squeeze(ref.noise)))
        atomic_write(meta_path, lambda t: Path(t).write_text(json.dumps(ref.meta, indent=2)))
        atomic_write(out, lambda t: np.save(t, squeeze(ref.target)))
    except OSError as e:
        raise OutputError(f"{out}: cannot write: {e.strerror or e}") from None
    print(f"mitsuba: {frames} frame(s) at {scene.render.width}x{scene.render.height}, "
          f"{ref.meta['spp']} spp in {sum(ref.meta['seconds']):.1f} s; noise RMS "
          f"{ref.meta['noise_rms']:.4f}; wrote {out}, {noise_path.name}, {meta_path.name}")
    for n in ref.meta["notes"]:
        print(f"  not matched: {n}")
    return 0
