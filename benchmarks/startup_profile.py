"""Where a first run's time goes: each stored program's tracing and lowering, its XLA
compile (wall and CPU seconds) and its runs, for one `jsmoke` command run in this process.

    JSMOKE_CACHE_DIR=$(mktemp -d) python benchmarks/startup_profile.py render -o frame.png
    JSMOKE_CACHE_DIR=$(mktemp -d) python benchmarks/startup_profile.py fit --report r.json

With an empty cache every program is traced, lowered and compiled (a first run); with a
warm one, only what is not read back. Printed at the exit, after the command's own output.
"""

from __future__ import annotations

import atexit
import collections
import sys
import time

import jax

from jsmoke import _stored_jit

_T0 = time.perf_counter()
_ROWS = []                                    # (program, lower s, compile s, compile CPU s)
_CALLS: dict = collections.defaultdict(float)  # program -> seconds in its calls, blocked on
_load_or_compile = _stored_jit.load_or_compile
_call = _stored_jit.StoredJit.__call__


def _timed_lowering(name, lower):
    def lowered():
        t0 = time.perf_counter()
        low = lower()
        t_lower = time.perf_counter() - t0

        class Timed:
            def compile(self):
                t1, c1 = time.perf_counter(), time.process_time()
                exe = low.compile()
                _ROWS.append((name, t_lower, time.perf_counter() - t1, time.process_time() - c1))
                return exe
        return Timed()
    return lowered


def load_or_compile(name, lower, statics, leaves, treedef, fresh=None):
    return _load_or_compile(name, _timed_lowering(name, lower), statics, leaves, treedef,
                            fresh=None if fresh is None else _timed_lowering(name, fresh))


def call(self, *args, **kwargs):
    t0 = time.perf_counter()
    out = _call(self, *args, **kwargs)
    jax.block_until_ready(out)
    _CALLS[self._name] += time.perf_counter() - t0
    return out


def report():
    lower = sum(r[1] for r in _ROWS)
    comp = sum(r[2] for r in _ROWS)
    print(f"--- {len(_ROWS)} programs compiled: tracing and lowering {lower:.2f} s, XLA "
          f"{comp:.2f} s; {time.perf_counter() - _T0:.2f} s since the start", file=sys.stderr)
    spent = collections.defaultdict(float)
    for name, a, b, _ in _ROWS:
        spent[name] += a + b
    for name, a, b, cpu in sorted(_ROWS, key=lambda r: -r[2]):
        print(f"  compile {b:5.2f} s ({cpu:5.2f} CPU s)  lower {a:5.2f} s  {name}", file=sys.stderr)
    print("--- the rest of each program's calls (runs, reads of kept outputs):", file=sys.stderr)
    for name, t in sorted(_CALLS.items(), key=lambda x: -x[1]):
        print(f"  {t - spent.get(name, 0.0):6.3f} s  {name}", file=sys.stderr)


if __name__ == "__main__":
    _stored_jit.load_or_compile = load_or_compile
    _stored_jit.StoredJit.__call__ = call
    atexit.register(report)
    from jsmoke.cli import run
    sys.argv = ["jsmoke"] + sys.argv[1:]
    run()
