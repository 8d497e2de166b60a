"""Where the test suite's time goes: a pytest plugin that sums JAX's compile-time events
(tracing, lowering, XLA compile) per test module and per program, in each worker.

    export JSMOKE_SUITE_PROFILE_DIR=$(mktemp -d)
    python -m pytest -q -n auto --dist loadfile -p benchmarks.suite_profile
    python benchmarks/suite_profile.py               # the tables, from the workers' files

Each process (each pytest-xdist worker) writes `suite_profile_<worker>.json` into
$JSMOKE_SUITE_PROFILE_DIR (default: `jsmoke-suite-profile` in the system's temporary
folder; give each run an empty one, since the script sums every file there) after each
module; the script prints the modules by wall time and the programs by compile time.
Subprocesses that tests start (the CLI tests) are not counted beyond their wall time.
"""

from __future__ import annotations

import collections
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import pytest

_EVENTS = {"jaxpr_trace_duration": "trace", "jaxpr_to_mlir_module_duration": "lower",
           "backend_compile_duration": "compile"}
_MODULES: dict = collections.defaultdict(lambda: collections.defaultdict(float))
_PROGRAMS: dict = collections.defaultdict(lambda: collections.defaultdict(float))
_CURRENT = ["(collection)"]


def _folder() -> Path:
    default = Path(tempfile.gettempdir()) / "jsmoke-suite-profile"
    folder = Path(os.environ.get("JSMOKE_SUITE_PROFILE_DIR", default))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _listen(event: str, seconds: float, **kw):
    kind = _EVENTS.get(event.rsplit("/", 1)[-1])
    if kind is None:
        return
    module = _MODULES[_CURRENT[0]]
    module[kind] += seconds
    module[kind + "_n"] += 1
    # tracing is reported under the function's name, lowering and compiling under jit(name)
    name = str(kw.get("fun_name", "?"))
    name = name[4:-1] if name.startswith("jit(") and name.endswith(")") else name
    program = _PROGRAMS[name]
    program[kind] += seconds
    program[kind + "_n"] += 1


def pytest_configure(config):
    from jax import monitoring
    monitoring.register_event_duration_secs_listener(_listen)


@pytest.fixture(scope="module", autouse=True)
def _suite_profile_module(request):
    _CURRENT[0] = request.module.__name__
    t0 = time.perf_counter()
    yield
    _MODULES[_CURRENT[0]]["wall"] += time.perf_counter() - t0
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    path = _folder() / f"suite_profile_{worker}.json"
    path.write_text(json.dumps({"modules": _MODULES, "programs": _PROGRAMS}))


def _table(folder: Path) -> str:
    modules: dict = collections.defaultdict(lambda: collections.defaultdict(float))
    programs: dict = collections.defaultdict(lambda: collections.defaultdict(float))
    files = sorted(folder.glob("suite_profile_*.json"))
    if not files:
        raise SystemExit(f"suite_profile: no suite_profile_*.json in {folder}")
    for f in files:
        d = json.loads(f.read_text())
        for into, key in ((modules, "modules"), (programs, "programs")):
            for name, row in d[key].items():
                for k, v in row.items():
                    into[name][k] += v
    total = collections.defaultdict(float)
    for row in modules.values():
        for k, v in row.items():
            total[k] += v
    out = [f"{len(files)} process(es): module time {total['wall']:.0f} s; XLA compile "
           f"{total['compile']:.0f} s ({total['compile_n']:.0f} compiles), tracing "
           f"{total['trace']:.0f} s, lowering {total['lower']:.0f} s", "",
           "| module | wall s | compile s | compiles | trace s | lower s |",
           "|---|---|---|---|---|---|"]
    for name, r in sorted(modules.items(), key=lambda kv: -kv[1]["wall"]):
        out.append(f"| {name} | {r['wall']:.1f} | {r['compile']:.1f} | {r['compile_n']:.0f} | "
                   f"{r['trace']:.1f} | {r['lower']:.1f} |")
    out += ["", "| program | compile s | compiles | trace s | lower s |", "|---|---|---|---|---|"]
    top = sorted(programs.items(), key=lambda kv: -(kv[1]["compile"] + kv[1]["lower"]))[:40]
    for name, r in top:
        out.append(f"| {name} | {r['compile']:.1f} | {r['compile_n']:.0f} | {r['trace']:.1f} | "
                   f"{r['lower']:.1f} |")
    return "\n".join(out)


if __name__ == "__main__":
    print(_table(Path(sys.argv[1]) if len(sys.argv) > 1 else _folder()))
