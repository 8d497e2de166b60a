"""What every `jsmoke` command shares: user errors, exit codes, the scene arguments."""

from __future__ import annotations

import argparse

EXIT_USAGE = 2
EXIT_FAILED = 1
EXIT_INTERRUPTED = 130


class UserError(Exception):
    """Anything the user can fix: printed as one line, exit code 2."""


def user_errors() -> tuple:
    """The exception types that mean bad input rather than a bug."""
    from .._io import OutputError
    from .._loop import LoopBudgetError
    from .._params import ParamError
    from .._scene import SceneError
    from .._splat import FootprintError
    kinds = [SceneError, FootprintError, OutputError, ParamError, UserError, LoopBudgetError]
    try:
        from ..gl import GLUnavailable
        kinds.append(GLUnavailable)
    except ImportError:
        pass
    return tuple(kinds)


def add_scene_args(p: argparse.ArgumentParser):
    p.add_argument("scene", nargs="?", default=None,
                   help="scene TOML file (default: the bundled default scene)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene key, e.g. --set render.width=128 (TOML values)")
    p.add_argument("--frames", type=int, default=None, help="number of frames")


def load(args):
    """(scene, frames) from the scene arguments."""
    from .._scene import load_scene
    scene = load_scene(args.scene, args.overrides)
    frames = args.frames if args.frames is not None else scene.render.frames
    if frames < 1:
        raise UserError(f"--frames must be >= 1, got {frames}")
    return scene, frames
