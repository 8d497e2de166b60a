"""The `jsmoke` command line: render, compare, fit, bench, reference. Every user error is one
line on stderr and exit code 2; a fit that fails exits 1."""

from __future__ import annotations

import argparse
import atexit
import os
import signal
import sys

from ._common import EXIT_INTERRUPTED, EXIT_USAGE, user_errors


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
    # imported here, inside main's interrupt handling (they import numpy)
    from . import _bench, _compare, _fit, _reference, _render
    for command in (_render, _compare, _bench, _fit, _reference):
        command.add_parser(sub)
    return ap


def main(argv=None) -> int:
    try:
        ap = build_parser()
        args = ap.parse_args(argv)
    except SystemExit as e:     # a usage error (printed) or --help: the exit code, in-process
        return e.code if isinstance(e.code, int) else EXIT_USAGE
    try:
        from .._cache import enable
        enable(args.cache_dir)
        return args.func(args)
    except KeyboardInterrupt:
        print("jsmoke: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except MemoryError as e:
        print(f"jsmoke: error: {out_of_memory(e)}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as e:
        if isinstance(e, user_errors()):
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            print(f"jsmoke: error: {msg}", file=sys.stderr)
            return EXIT_USAGE
        if "RESOURCE_EXHAUSTED" in str(e) or "Out of memory" in str(e):
            print(f"jsmoke: error: {out_of_memory(e)}", file=sys.stderr)
            return EXIT_USAGE
        raise


def out_of_memory(e: BaseException) -> str:
    """One line for an allocation that failed, with the size when the message has one."""
    import re
    m = re.search(r"(\d+) bytes", str(e))
    size = f" allocating {int(m.group(1)) / 2**30:.2f} GiB" if m else ""
    return (f"out of memory{size}: lower render.width/height, smoke.per_slot or "
            "render.splat_bound, or set render.fragment_cache_mb lower")


def _interrupted(signum, frame):
    # Ctrl-C ends the command here, not by a KeyboardInterrupt: raised inside an
    # extension's import it can crash the process on exit, and raised inside a garbage
    # collector callback it is swallowed and the command runs on. Exit at once, without
    # the interpreter's teardown, leaving no partial output.
    io = sys.modules.get("jsmoke._io")
    if io is not None:
        io.remove_pending()
    print("jsmoke: interrupted", file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(EXIT_INTERRUPTED)


def run():
    """The `jsmoke` console command: `main` with Ctrl-C answered by one line and exit 130."""
    signal.signal(signal.SIGINT, _interrupted)
    code = main()
    # Python's teardown of JAX's runtime (its modules, buffers and threads) takes ~0.3 s, an
    # eighth of a warm `jsmoke render` on a 2-core CPU, and none of it is the command's:
    # every file is written whole before main returns. So once the output is flushed and
    # the exit handlers have run, the process ends at once where that is safe.
    if not _quick_exit_safe():
        sys.exit(code)
    _flush()
    atexit._run_exitfuncs()
    _flush()
    os._exit(code if isinstance(code, int) else EXIT_USAGE)


def _quick_exit_safe() -> bool:
    """Whether nothing is left for Python's own exit to do: CPython (whose exit handlers can
    be run first), no profiler, tracer or coverage (`python -m cProfile -o ...`: they write
    their results after the command returns; from Python 3.12 they may watch through
    sys.monitoring), and no thread but this one that Python would wait for."""
    import threading
    if not hasattr(atexit, "_run_exitfuncs"):
        return False
    if sys.getprofile() is not None or sys.gettrace() is not None:
        return False
    if any(m in sys.modules for m in ("cProfile", "profile", "coverage")):
        return False
    monitoring = getattr(sys, "monitoring", None)
    if monitoring is not None and any(monitoring.get_tool(i) for i in range(6)):
        return False
    main_thread = threading.main_thread()
    return not any(t is not main_thread and t.is_alive() and not t.daemon
                   for t in threading.enumerate())


def _flush():
    # a stream closed or gone (stdout of a closed pipe) is no reason to fail a finished command
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):
            pass


if __name__ == "__main__":
    run()
