"""The `jsmoke` command line: render, compare, fit, bench. Every user error is one line on
stderr and exit code 2; a fit that fails exits 1."""

from __future__ import annotations

import argparse
import sys

from . import _bench, _compare, _fit, _render
from ._common import EXIT_USAGE, user_errors


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line naming the cause (like every other user error)
    instead of the usage block and a second line. Subparsers inherit the class."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"jsmoke: error: {self.prog}: {message} (see {self.prog} -h)\n")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="jsmoke", description="Real-time smoke with external "
                                 "shadows and SCAO, in JAX, with a moderngl reference path.")
    ap.add_argument("--cache-dir", default=None, metavar="DIR|off",
                    help="JAX's persistent compilation cache (default: $JSMOKE_CACHE_DIR, else "
                         "~/.cache/jsmoke/jax; 'off' to disable)")
    sub = ap.add_subparsers(dest="command", required=True)
    for command in (_render, _compare, _bench, _fit):
        command.add_parser(sub)
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:     # a usage error (printed) or --help: the exit code, in-process
        return e.code if isinstance(e.code, int) else EXIT_USAGE
    from .._cache import enable
    enable(args.cache_dir)
    try:
        return args.func(args)
    except user_errors() as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"jsmoke: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("jsmoke: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
