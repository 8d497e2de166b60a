"""Compiled programs kept on disk whole, so that a second run neither traces nor lowers them.

JAX's persistent compilation cache (`_cache`) saves XLA's compile, but a warm `jsmoke
render` still traced each of its programs to a jaxpr and lowered it to StableHLO only to
find the compiled code in that cache: two thirds of a warm `prepare` (about 2 s of 3 on a
2-core CPU). `stored_jit` is `jax.jit` with one more level: the first call for a set of
input shapes and static values reads the serialized executable back from
`<compilation cache>/jsmoke-executables/<environment>/`, or compiles as `jax.jit` would and
writes it there; later calls in the process reuse it. It is on where the compilation cache
is (`JSMOKE_CACHE_DIR`, `jsmoke --cache-dir`; a first stored call turns that cache on, as
`prepare` does), the folder is writable and the backend is the CPU;
`JSMOKE_STORED_EXECUTABLES=off` turns this level alone off. (On a GPU the Pallas kernel's
custom call has not been tried read back, so there only the compilation cache serves.)

What a stored program depends on is in its folder's name, its file's (SHA-256) and the
function's own name:
- the folder: the source of every jsmoke module (any change to the code makes new keys;
  a function patched at run time is not seen, so a test that patches one turns this level
  off), the versions of jax and of the libraries the programs trace through (`_LIBRARIES`),
  the backend and its devices, `XLA_FLAGS`; the newest `_cache.KEEP_VERSIONS` folders are kept,
  older ones deleted (files inside the current one are not pruned);
- the function: module, qualified name and a digest of its own code (lambdas of one scope
  share a name); a closure is not stored (what it captured is in no key), nor is a
  function whose callees outside jsmoke change: only jsmoke's source is in the folder;
- the file: the static arguments' `repr` and the tree of the dynamic ones (either printing
  an address, `<... at 0x...>`, is not stable across runs: such a call is compiled as
  `jax.jit` would, not stored), their shapes, dtypes and weak types, and the JAX settings
  that change how a program traces (`_settings`: x64, promotion, matmul precision, and
  every entry of JAX's own trace context). The executables held in memory are keyed by the
  same settings.
Calls with tracers among their arguments (under an outer jit, grad or vmap) and calls with
arrays on another device than the default one, or over several, are `jax.jit`'s. A file
that cannot be read back is deleted and the program compiled again; so is one that reads
back but fails at its first run (`FirstRunChecked`). A program that cannot be serialized
leaves a marker, and later runs compile it through JAX's cache.

A stage whose outputs depend on its inputs alone and are computed once a prepare (`keep=True`:
the G-buffer's and the shadow map's rasters, their tile counts, the mesh layer, ...) keeps its
outputs too, under `results/` there: keyed by the program's file key and the bytes, dtypes and
shapes of its dynamic inputs, so that a later call with the same inputs reads the outputs back
and neither reads the executable nor runs it (the rasters were ~0.4 s of a ~2 s warm `jsmoke
render`). Outputs over `CALL_MAX_BYTES`, weakly typed ones (their type is not kept) and
non-array ones are not kept; the folder is held to `FOLDER_MAX_BYTES`, the files read least
lately deleted first (never one this process read or wrote, and a process stops writing
past half of it); a file that cannot be read back is deleted and the stage run again.

Reading an executable back is XLA's linking of its code, ~0.25 ms a kB on a 2-core CPU:
0.8 s of a warm `jsmoke render`'s ~1 s prepare. XLA does it without Python's lock, so a
command wrapped in `read_ahead` (render, fit) has the files its last run with the same scene
used read back by two worker threads from its start, while it imports, prepares and draws.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import inspect
import io
import marshal
import os
import pickle
import re
import sys
import threading
import weakref
from pathlib import Path

import jax
from jax.experimental import serialize_executable

from . import _cache
from ._cache import source_digest, versioned_folder

ENV = "JSMOKE_STORED_EXECUTABLES"
SUBDIR = "jsmoke-executables"
# the JAX settings that change what a function traces to
_CONFIG = ("jax_enable_x64", "jax_numpy_rank_promotion", "jax_numpy_dtype_promotion",
           "jax_default_matmul_precision", "jax_default_prng_impl")

MEMORY_MAX = 32   # executables a function keeps in the process (each may hold a scene)
# one-shot stages on a CPU (stored_jit's one_shot)
ONE_SHOT_OPTIONS = {"xla_backend_optimization_level": 0}
stats = {"loaded": 0, "stored": 0, "compiled": 0, "failed": 0}
# kept outputs of `keep` stages: read back, written
result_stats = {"read": 0, "written": 0}
RESULTS_SUBDIR = "results"
KEEP_ENV = "JSMOKE_KEEP_OUTPUTS"   # off: no stage's outputs kept or read (the rest stays)
CALL_MAX_BYTES = 64 * 2**20        # one call's outputs, kept whole or not at all
FOLDER_MAX_BYTES = 512 * 2**20     # a folder's kept outputs, pruned past it
_kept = {"off": 0, "touched": set(), "written_bytes": 0}


def folder() -> Path | None:
    """Where this environment's executables are kept, or None when this level is off."""
    if os.environ.get(ENV, "").strip().lower() in ("0", "off", "none", "false"):
        return None
    if jax.default_backend() != "cpu":
        return None
    base = _cache.enable()
    return None if base is None else _environment_folder(base / SUBDIR)


@functools.lru_cache(maxsize=8)
def _environment_folder(root: Path) -> Path | None:
    # one folder per environment (code, versions, flags): a new version of the code makes new
    # keys, and the executables of old ones are never read again
    return versioned_folder(root, hashlib.sha256(repr(_environment()).encode()).hexdigest()[:16])


_lapack_lock = threading.Lock()   # read_ahead's threads and the main one: bound once


def _lapack_ready() -> bool:
    with _lapack_lock:
        return _bind_lapack()


@functools.lru_cache(maxsize=1)
def _bind_lapack() -> bool:
    # An XLA:CPU program that solves a linear system calls LAPACK through handlers that JAX
    # binds to SciPy's LAPACK when it first lowers such a program. A program read back
    # unlowered finds them unbound and crashes (a segfault in the fit's solve), so they are
    # bound here first, as jax.export does when it reads a program back; without that hook
    # such a program is not stored. Binding them imports SciPy's LAPACK (0.3-0.4 s), so it
    # is done only for a program that calls LAPACK (`calls_lapack`, kept beside it).
    try:
        from jax._src.lax import linalg
        linalg.initialize_lapack()
    except Exception:
        return False
    return True


# libraries whose code the stored programs trace through (the fit's solver: optimistix,
# lineax, equinox), besides jax and jsmoke
_LIBRARIES = ("jaxlib", "equinox", "optimistix", "lineax", "numpy", "scipy", "ml_dtypes")


def _environment() -> tuple:
    # what stays fixed in a process: the folder's name
    import importlib.metadata
    versions = []
    for name in _LIBRARIES:
        try:
            versions.append((name, importlib.metadata.version(name)))
        except importlib.metadata.PackageNotFoundError:
            versions.append((name, None))
    devices = tuple(d.device_kind for d in jax.devices())
    return (jax.__version__, tuple(versions), jax.default_backend(), devices,
            os.environ.get("XLA_FLAGS", ""), source_digest())


def _settings() -> tuple:
    # what a process may change between calls (the gradient tests turn x64 on and off):
    # the settings named, and every setting JAX itself keys its traces by (an entry whose
    # repr is an address, the axis environment, by its type)
    named = tuple(str(getattr(jax.config, k, None)) for k in _CONFIG)
    try:
        from jax._src import config as _config
        context = tuple(type(v).__name__ if " at 0x" in repr(v) else repr(v)
                        for v in _config.trace_context())
    except Exception:
        context = ()
    return named + context


def code_digest(fun) -> str | None:
    """A digest of a function's own code (its bytecode, constants, names, file and line), or
    None for a function a stored program cannot be keyed by: one without code of its own,
    or a closure (the values it captured are in no key)."""
    code = getattr(fun, "__code__", None)
    if code is None or getattr(fun, "__closure__", None):
        return None
    try:
        return hashlib.sha256(marshal.dumps(code)).hexdigest()[:16]
    except ValueError:
        return None


def _aval(x) -> tuple:
    a = jax.typeof(x) if hasattr(jax, "typeof") else jax.core.get_aval(x)
    return (tuple(a.shape), str(a.dtype), bool(getattr(a, "weak_type", False)))


def program_name(fun, suffix: str = "") -> str | None:
    """The name a stored program of `fun` is keyed by: module, qualified name and its code's
    digest (lambdas of one scope share a qualname), or None for a function not to be stored
    (`code_digest`)."""
    code = code_digest(fun)
    return None if code is None else f"{fun.__module__}.{fun.__qualname__}@{code}{suffix}"


def file_key(name: str, statics: str, treedef, avals: tuple) -> str | None:
    """The file name of one program, or None when its statics or its tree are not stable
    across runs (a repr that prints an address)."""
    if " at 0x" in statics or " at 0x" in str(treedef):
        return None
    text = repr((_settings(), name, statics, str(treedef), avals))   # the folder: the rest
    return hashlib.sha256(text.encode()).hexdigest()


def _missing(load: bool = True):
    # equinox marks an absent field with one sentinel object, which its unflatten compares by
    # identity: a tree definition pickled by value would bring back a copy that is not it
    # (the fit's solver state is an equinox module), so the sentinel travels by name. A
    # tree being written can hold it only where equinox is imported already (load=False:
    # a render, which uses no equinox, does not import it to write its programs: 0.13 s)
    if not load and "equinox._module._flatten" not in sys.modules:
        return None
    try:
        from equinox._module._flatten import MISSING
    except ImportError:
        return None
    return MISSING


class _Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        missing = _missing(load=False)
        return "equinox.MISSING" if missing is not None and obj is missing else None


class _Unpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        if pid == "equinox.MISSING" and _missing() is not None:
            return _missing()
        raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")


def calls_lapack(compiled) -> bool:
    """Whether an XLA:CPU executable calls one of the targets jaxlib's LAPACK module
    registers (the linear solves of the fit: `lapack_sgetrf_ffi`, ...,
    `tridiagonal_solve_perturbed_ffi`): reading it back needs `_lapack_ready` first. The
    custom calls' targets are compared, not words of the text (the HLO carries its callers'
    names too). Where either cannot be read, it counts as calling them."""
    try:
        from jaxlib import lapack
        registered = set(lapack._lapack.registrations())
        targets = set(re.findall(r'custom_call_target="([^"]+)"', compiled.as_text()))
    except Exception:
        return True
    return bool(targets & registered) or not registered


def _read(path: Path, remove: bool = True):
    """The executable stored at path, or None (a missing or unreadable file; the latter is
    removed where `remove`). read_ahead's workers leave the file: a failure there may be the
    thread's own (memory), and the main thread reads it again."""
    try:
        blob = path.read_bytes()
    except OSError:
        return None
    try:
        payload, in_tree, out_tree, lapack = _Unpickler(io.BytesIO(blob)).load()
        if lapack and not _lapack_ready():
            raise RuntimeError("LAPACK handlers cannot be bound")
        exe = serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
    except Exception:   # a half-written or foreign file: compile again
        if remove:
            path.unlink(missing_ok=True)
        return None
    return exe


def load(path: Path):
    """A stored executable, or None (a missing or unreadable file; the latter is removed):
    the one `read_ahead` is reading back, when it is."""
    ahead = _ahead.pending.pop(path, None)
    # one still queued behind others is read here at once, not waited for
    exe = ahead.result() if ahead is not None and not ahead.cancel() else None
    if exe is None:
        exe = _read(path)
    if exe is not None:
        stats["loaded"] += 1
    return exe


class _Ahead:
    """The state of `read_ahead`: files being read back, and the files used meanwhile."""

    def __init__(self):
        self.pending: dict = {}     # path -> Future of _read(path)
        self.used: list | None = None


_ahead = _Ahead()
READ_AHEAD_SUBDIR = "read-ahead"
READ_AHEAD_THREADS = 2


@contextlib.contextmanager
def read_ahead(*what):
    """Within: the stored executables that the last run under the same `what` (any values
    with a stable repr: a command and its scene, say) used are read back in background
    threads from the start, in the order that run used them, while the caller does its other
    work; the files this run uses are recorded for the next (after an error, before the
    listed ones it did not reach). Reading an executable back is XLA's work (linking its
    code: ~0.25 ms a kB on a 2-core CPU, most of a warm `jsmoke render`'s prepare), and XLA
    does it without Python's lock. A wrong list changes no result (only the exact file a
    call's key names is used): a file read ahead that this run does not ask for costs its
    reading, CPU time beside the run's; one asked for but still queued is read by the caller
    at once. Off (a plain block) where the stored level is off, and inside another
    read_ahead."""
    base = folder()
    if base is None or _ahead.used is not None:
        yield
        return
    import concurrent.futures
    key = hashlib.sha256(repr(what).encode()).hexdigest()[:24]
    listing = base / READ_AHEAD_SUBDIR / f"{key}.txt"
    try:
        names = listing.read_text().split()
    except OSError:
        names = []
    pool = concurrent.futures.ThreadPoolExecutor(READ_AHEAD_THREADS,
                                                 thread_name_prefix="jsmoke-read-ahead")
    for name in names:
        path = base / name
        if re.fullmatch(r"[0-9a-f]{64}\.bin", name) and path not in _ahead.pending:
            _ahead.pending[path] = pool.submit(_read, path, False)
    _ahead.used = []
    done = False
    try:
        yield
        done = True
    finally:
        used, _ahead.used = _ahead.used, None
        _ahead.pending.clear()
        pool.shutdown(wait=True, cancel_futures=True)
        # a run that ended early (an error) lists what it used before those it did not reach
        if not done:
            used = used + [n for n in names if n not in used]
        if used and used != names:
            _write_atomic(listing, "\n".join(used).encode())


def programs_key(scene) -> str:
    """A `read_ahead` key of a scene: the scene without its `[params]` (and its starts, `init`),
    which are its programs' inputs, not part of any program (a render at fitted parameters
    reads ahead what the one at the scene's did)."""
    import dataclasses
    return repr(dataclasses.replace(scene, params=type(scene.params)(), init=()))


def _used(path: Path) -> None:
    if _ahead.used is not None and path.name not in _ahead.used:
        _ahead.used.append(path.name)


def _write_atomic(path: Path, blob: bytes) -> bool:
    """Write a file whole (`_io.atomic_write`: a temporary file renamed into place, removed
    on a failure or Ctrl-C); False where it cannot."""
    from ._io import atomic_write
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda tmp: Path(tmp).write_bytes(blob))
    except OSError:
        return False
    return True


def store(path: Path, compiled) -> bool:
    """Write one executable atomically; a program that cannot be serialized is not kept.
    Returns whether it was written."""
    try:
        lapack = calls_lapack(compiled)
        if lapack and not _lapack_ready():
            return False
        payload, in_tree, out_tree = serialize_executable.serialize(compiled)
        buf = io.BytesIO()
        _Pickler(buf).dump((payload, in_tree, out_tree, lapack))
        if not _write_atomic(path, buf.getvalue()):
            return False
    except Exception:
        return False
    stats["stored"] += 1
    return True


def placed_elsewhere(leaves) -> bool:
    """Whether some argument is an array on another device than the default one, or laid
    over several: its placement is part of the program and in no key, so such a call is
    `jax.jit`'s."""
    home = {jax.devices()[0]}
    return any(isinstance(x, jax.Array) and set(x.sharding.device_set) != home
               for x in leaves)


def load_or_compile(name: str, lower, statics: str, leaves, treedef, fresh=None):
    """The executable of one call with these dynamic argument leaves: read back if stored
    (checked at its first run: `FirstRunChecked`), else compiled and stored. lower() gives
    the jit's Lowered; fresh() a Lowered of a new jax.jit of the function (no executable of
    JAX's caches), which is what is compiled to be stored. Returns (executable, compiled
    now: bool)."""
    base = folder()
    key = None
    if base is not None and not placed_elsewhere(leaves):
        key = file_key(name, statics, treedef, tuple(_aval(x) for x in leaves))
    path = None if key is None else base / f"{key}.bin"
    marker = None if path is None else path.with_suffix(".unstorable")
    if path is not None and not marker.exists():
        exe = load(path)
        if exe is not None:
            _used(path)
            return FirstRunChecked(exe, path, lambda: lower().compile()), False
    stats["compiled"] += 1
    if path is None or marker.exists():
        return lower().compile(), True
    exe = _compile_fresh(fresh or lower)
    if store(path, exe):
        _used(path)
    else:
        # not serializable: the next runs compile through JAX's cache, not afresh
        try:
            marker.touch()
        except OSError:
            pass
    return exe, True


def keeps_outputs() -> bool:
    """Whether `keep` stages keep and read their outputs: the stored level on (`folder`),
    $JSMOKE_KEEP_OUTPUTS not off, and not inside `outputs_not_kept`."""
    return not _kept["off"] and os.environ.get(KEEP_ENV, "").strip().lower() not in (
        "0", "off", "none", "false") and folder() is not None


@contextlib.contextmanager
def outputs_not_kept():
    """Within: `keep` stages run as plain stored programs, reading and writing no outputs
    (what the benchmarks time is the stage's work, not a read of an earlier run's)."""
    _kept["off"] += 1
    try:
        yield
    finally:
        _kept["off"] -= 1


def can_keep(nbytes: int, calls: int = 1) -> bool:
    """Whether `calls` calls' outputs of nbytes each, written now, would be kept
    (`write_result`'s limits): kept outputs on, each call's at most CALL_MAX_BYTES, and all
    within what this process may still write."""
    return (keeps_outputs() and nbytes <= CALL_MAX_BYTES
            and _kept["written_bytes"] + calls * nbytes <= FOLDER_MAX_BYTES // 2)


def result_path(key: str | None, leaves) -> Path | None:
    """Where the outputs of one call of a `keep` stage are kept: its program's file key
    (`file_key`) and the bytes, dtypes and shapes of its dynamic argument leaves (arrays,
    NumPy values or Python scalars), hashed; None where nothing is kept (`keeps_outputs`
    false, a key that is not stable, a leaf whose bytes cannot be read: a PRNG key, an
    object)."""
    import numpy as np
    if key is None or not keeps_outputs():
        return None
    h = hashlib.sha256(key.encode())
    try:
        for x in leaves:
            a = np.ascontiguousarray(jax.device_get(x))
            if a.dtype.hasobject:
                return None
            h.update(f"{a.dtype.str}{a.shape}".encode())
            # as bytes (a bfloat16 buffer has no format the hash reads); a 0-d array flat
            h.update(a.reshape(-1).view(np.uint8))
    except (TypeError, ValueError, BufferError):
        return None
    return folder() / RESULTS_SUBDIR / f"{h.hexdigest()}.pkl"


def read_result(path: Path):
    """The outputs kept at path (a tree of arrays on the default device), or None: missing,
    or unreadable (then deleted)."""
    import numpy as np
    try:
        blob = path.read_bytes()
    except OSError:
        return None
    try:
        treedef, leaves = _Unpickler(io.BytesIO(blob)).load()
        if not all(isinstance(a, np.ndarray) for a in leaves):
            raise ValueError("not arrays")
        out = jax.tree.unflatten(treedef, [jax.device_put(a) for a in leaves])
    except Exception:   # a half-written or foreign file: run the stage again
        path.unlink(missing_ok=True)
        return None
    try:
        os.utime(path)      # read lately: pruned last
    except OSError:
        pass
    _kept["touched"].add(path.name)
    result_stats["read"] += 1
    return out


def write_result(path: Path, out) -> bool:
    """Keep one call's outputs (arrays, none weakly typed, CALL_MAX_BYTES at most in all;
    none once this process wrote half of FOLDER_MAX_BYTES, which a run that kept more
    would prune under itself); returns whether they were written."""
    import numpy as np
    leaves, treedef = jax.tree.flatten(out)
    if not all(isinstance(x, jax.Array) and not getattr(x, "weak_type", False)
               for x in leaves):
        return False
    size = sum(x.nbytes for x in leaves)
    if size > CALL_MAX_BYTES or _kept["written_bytes"] + size > FOLDER_MAX_BYTES // 2:
        return False
    buf = io.BytesIO()
    try:
        arrays = [np.asarray(x) for x in jax.device_get(leaves)]
        _Pickler(buf, protocol=5).dump((treedef, arrays))
    except Exception:
        return False
    if not _write_atomic(path, buf.getvalue()):
        return False
    _kept["touched"].add(path.name)
    _kept["written_bytes"] += size
    result_stats["written"] += 1
    _prune_results(path.parent)
    return True


def _prune_results(where: Path) -> None:
    # the folder held to FOLDER_MAX_BYTES: the files read or written least lately go first,
    # never one this process used (its next run reads it); other processes' temporary files
    # (`_io.atomic_write`'s .tmp-*) are not kept outputs
    files = []
    try:
        entries = list(os.scandir(where))
    except OSError:
        return
    for e in entries:
        if not re.fullmatch(r"[0-9a-f]{64}\.pkl", e.name):
            continue
        try:
            st = e.stat()
        except OSError:         # removed meanwhile
            continue
        files.append((st.st_mtime, st.st_size, e.name))
    total = sum(size for _, size, _ in files)
    for _, size, name in sorted(files):
        if total <= FOLDER_MAX_BYTES:
            break
        if name in _kept["touched"]:
            continue
        try:
            os.unlink(os.path.join(where, name))
            total -= size
        except OSError:
            pass


class FirstRunChecked:
    """A read-back executable whose first run is waited for: one that fails there (XLA:CPU
    can write an executable that reads back but lacks a kernel, 'Function ... not found')
    has its file deleted and is compiled again, and the call answered by that one."""

    def __init__(self, exe, path: Path, recompile):
        self.exe, self._path, self._recompile, self._checked = exe, path, recompile, False

    def __call__(self, *args, **kwargs):
        if self._checked:
            return self.exe(*args, **kwargs)
        try:
            out = jax.block_until_ready(self.exe(*args, **kwargs))
        except jax.errors.JaxRuntimeError as e:
            if "not found" not in str(e):     # the run's own failure (memory, ...): as is
                raise
            self._path.unlink(missing_ok=True)
            stats["failed"] += 1
            stats["compiled"] += 1
            self.exe = self._recompile()
            out = self.exe(*args, **kwargs)
        self._checked = True
        return out

    def __getattr__(self, name):        # input_shardings and the rest, as the executable's
        return getattr(self.exe, name)


def _compile_fresh(lower):
    # An executable that JAX read back from its persistent compilation cache serializes
    # without some of its kernels: read back once more in a new process it fails ("Function
    # compare_select_fusion not found"). So a program that is to be stored is compiled with
    # that cache off (its stored file then serves in its place).
    from jax.experimental.compilation_cache import compilation_cache
    was = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    compilation_cache.reset_cache()
    try:
        return lower().compile()
    finally:
        jax.config.update("jax_enable_compilation_cache", was)
        compilation_cache.reset_cache()


_INSTANCES: weakref.WeakSet = weakref.WeakSet()


def clear() -> None:
    """Forget the executables held in this process (as `jax.clear_caches` does for jit's);
    the files stay."""
    for f in list(_INSTANCES):
        f._mem.clear()


class StoredJit:
    """`jax.jit(fun, static_argnames=..., static_argnums=...)` whose programs are kept on
    disk (module docstring). Calls take the same arguments as the jitted function."""

    def __init__(self, fun, static_argnames=(), static_argnums=(), one_shot=False,
                 keep=False):
        if isinstance(static_argnames, str):
            static_argnames = (static_argnames,)
        if isinstance(static_argnums, int):
            static_argnums = (static_argnums,)
        self._fun, self._one_shot, self._keep = fun, one_shot, keep
        self._statics_given = (static_argnames, static_argnums)
        # None, not (), where unset: jax.jit then infers each from the other by the signature
        self._jit_args = dict(static_argnames=static_argnames or None,
                              static_argnums=static_argnums or None)
        self._jitted = self._nested = None
        params = list(inspect.signature(fun).parameters.values())
        # the parameters a call may pass by position (up to any *args); as jax.jit, static
        # names are mapped to positions and back only where one of the two is not given
        positional = []
        for p in params:
            if p.kind not in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD):
                break
            positional.append(p.name)
        both = bool(static_argnums) and bool(static_argnames)
        self._static_pos = frozenset(static_argnums) | (frozenset() if both else {
            positional.index(n) for n in static_argnames if n in positional})
        self._static_names = frozenset(static_argnames) | (frozenset() if both else {
            positional[i] for i in static_argnums if i < len(positional)})
        self._defaults = {p.name: p.default for p in params if p.name in self._static_names
                          and p.default is not inspect.Parameter.empty}
        self._names = positional
        # None: a closure, compiled as jax.jit would be, not stored
        self._name = program_name(fun, "/one_shot" if one_shot else "")
        self._mem: dict = {}
        functools.update_wrapper(self, fun)
        _INSTANCES.add(self)

    def one_shot_twin(self) -> StoredJit:
        """The same stage (function, statics, `keep`) as a one-shot one: for the callers that
        run it once, beside this one for those that run it often."""
        names, nums = self._statics_given
        return StoredJit(self._fun, static_argnames=names, static_argnums=nums, one_shot=True,
                         keep=self._keep)

    @property
    def jitted(self):
        # made at the first call, when the backend is known (not at import, which would
        # start it): a one-shot stage compiles at XLA:CPU's optimisation level 0
        if self._jitted is None:
            self._jitted = self._fresh_jit()
        return self._jitted

    def _fresh_jit(self):
        # a new jax.jit of the function: its lowering and compile share no cached executable
        # (one JAX read from its compilation cache would serialize without some kernels)
        options = ONE_SHOT_OPTIONS if self._one_shot and jax.default_backend() == "cpu" \
            else None
        return jax.jit(self._fun, compiler_options=options, **self._jit_args)

    @property
    def nested(self):
        # under an outer trace: jax.jit takes compiler options at the top level only
        if self._nested is None:
            self._nested = jax.jit(self._fun, **self._jit_args) if self._one_shot else \
                self.jitted
        return self._nested

    def lower(self, *args, **kwargs):
        return self.jitted.lower(*args, **kwargs)

    def __call__(self, *args, **kwargs):
        if jax.config.jax_disable_jit or self._name is None or folder() is None:
            leaves = jax.tree.leaves((args, kwargs))
            if any(isinstance(x, jax.core.Tracer) for x in leaves):
                return self.nested(*args, **kwargs)
            return self.jitted(*args, **kwargs)
        dyn_args = tuple(a for i, a in enumerate(args) if i not in self._static_pos)
        dyn_kw = {k: v for k, v in kwargs.items() if k not in self._static_names}
        leaves, treedef = jax.tree.flatten((dyn_args, dyn_kw))
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return self.nested(*args, **kwargs)
        if placed_elsewhere(leaves):
            return self.jitted(*args, **kwargs)
        statics = dict(self._defaults)
        statics.update({self._names[i] if i < len(self._names) else str(i): a
                        for i, a in enumerate(args) if i in self._static_pos})
        statics.update({k: v for k, v in kwargs.items() if k in self._static_names})
        statics = tuple(sorted(statics.items()))
        avals = tuple(_aval(x) for x in leaves)
        program = file_key(self._name, repr(statics), treedef, avals) if self._keep else None
        kept = result_path(program, leaves)
        if kept is not None:
            out = read_result(kept)
            if out is not None:
                return out
        mem_key = (treedef, avals, statics, _settings())
        exe = self._mem.get(mem_key)
        if exe is None:
            exe, _ = load_or_compile(self._name, lambda: self.jitted.lower(*args, **kwargs),
                                     repr(statics), leaves, treedef,
                                     fresh=lambda: self._fresh_jit().lower(*args, **kwargs))
            while len(self._mem) >= MEMORY_MAX:
                self._mem.pop(next(iter(self._mem)))
            self._mem[mem_key] = exe
        out = exe(*dyn_args, **dyn_kw)
        if kept is not None and write_result(kept, out):
            # the next run reads the outputs, not the program: not on its read-ahead list
            if _ahead.used is not None and f"{program}.bin" in _ahead.used:
                _ahead.used.remove(f"{program}.bin")
        return out


def stored_jit(fun=None, *, static_argnames=(), static_argnums=(), one_shot=False,
               keep=False):
    """Decorator or call, as `jax.jit`: `stored_jit(f, static_argnames=("cfg",))`.
    one_shot: a stage that runs once per prepare, whose compile costs more than its run: on a
    CPU it compiles at XLA's backend optimisation level 0 (ONE_SHOT_OPTIONS). keep: a stage
    whose outputs are kept on disk by its inputs and read back by a later call with the same
    inputs (module docstring): for stages of a prepare, whose inputs are the scene's."""
    if fun is None:
        return functools.partial(stored_jit, static_argnames=static_argnames,
                                 static_argnums=static_argnums, one_shot=one_shot, keep=keep)
    return StoredJit(fun, static_argnames=static_argnames, static_argnums=static_argnums,
                     one_shot=one_shot, keep=keep)
