"""Compiled programs kept on disk whole (`jsmoke._stored_jit`): what a second run reads back
is the program the first compiled, each thing that changes a program changes its key, and
a file that cannot be read back costs a compile, never a wrong result or a crash."""

import os
import re
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsmoke import _cache, _stored_jit
from jsmoke._stored_jit import StoredJit, stored_jit


@pytest.fixture
def store(tmp_path, monkeypatch):
    """The stored level pointed at a folder of the test's own, its counts from zero."""
    monkeypatch.delenv(_stored_jit.ENV, raising=False)
    monkeypatch.setattr(_stored_jit, "folder", lambda: tmp_path)
    monkeypatch.setattr(_stored_jit, "stats", {"loaded": 0, "stored": 0, "compiled": 0,
                                               "failed": 0})
    monkeypatch.setattr(_stored_jit, "result_stats", {"read": 0, "written": 0})
    monkeypatch.delenv(_stored_jit.KEEP_ENV, raising=False)
    _new_process(monkeypatch)
    return tmp_path


def _new_process(monkeypatch):
    # what a process remembers of the kept outputs it used (a new run starts with none)
    monkeypatch.setattr(_stored_jit, "_kept", {"off": 0, "touched": set(), "written_bytes": 0})


def _affine(x, y, n, k=2):
    return x * n + sum(jax.tree.leaves(y)) * k, jnp.sum(x)


def _fresh():
    # a new process's view of the same function: nothing held in memory
    return StoredJit(_affine, static_argnames=("n", "k"))


def test_a_second_process_reads_back_what_the_first_compiled(store):
    x = np.arange(4, dtype=np.float32)
    first = _fresh()(x, 1.5, n=3)
    assert _stored_jit.stats == {"loaded": 0, "stored": 1, "compiled": 1, "failed": 0}
    assert len(list(store.glob("*.bin"))) == 1
    again = _fresh()(x, 1.5, n=3)
    assert _stored_jit.stats["loaded"] == 1 and _stored_jit.stats["compiled"] == 1
    for a, b in zip(first, again):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(first[0]), x * 3 + 3.0)


@pytest.mark.parametrize("call", [
    lambda f, x: f(x, 1.5, n=4),                       # another static value
    lambda f, x: f(x, 1.5, n=3, k=1),                  # a static left at its default before
    lambda f, x: f(x[:3], 1.5, n=3),                   # another shape
    lambda f, x: f(x.astype(np.int32), 1.5, n=3),      # another dtype
    lambda f, x: f(x, np.float32(1.5), n=3),           # the same value, not weakly typed
    lambda f, x: f(x, (1.5, 2.5), n=3),                # another tree
])
def test_each_change_of_the_program_is_a_new_file(store, call):
    x = np.arange(4, dtype=np.float32)
    _fresh()(x, 1.5, n=3)
    out = call(_fresh(), x)
    assert _stored_jit.stats["compiled"] == 2 and _stored_jit.stats["loaded"] == 0
    assert len(list(store.glob("*.bin"))) == 2
    assert np.all(np.isfinite(np.asarray(jax.tree.leaves(out)[0])))


def _stage(x, y, n):
    return {"a": x * n + y, "b": jnp.cumsum(x).astype(jnp.int32)}


def _kept():
    return StoredJit(_stage, static_argnames=("n",), keep=True)


def test_a_kept_stage_reads_its_outputs_back_by_its_inputs(store):
    x, y = np.arange(5, dtype=np.float32), np.float32(0.25)
    first = _kept()(x, y, n=3)
    assert _stored_jit.result_stats == {"read": 0, "written": 1}
    assert _stored_jit.stats["compiled"] == 1
    again = _kept()(x, y, n=3)
    # read back: the program neither compiled nor read back, the outputs bit for bit
    assert _stored_jit.result_stats["read"] == 1
    assert _stored_jit.stats["compiled"] == 1 and _stored_jit.stats["loaded"] == 0
    assert jax.tree.structure(again) == jax.tree.structure(first)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again)):
        assert isinstance(b, jax.Array) and b.dtype == a.dtype and b.shape == a.shape
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(again["a"]), x * 3 + y)
    # other bytes of one input, or another static: computed, not read
    other = _kept()(x.copy() + np.float32(1e-6), y, n=3)
    np.testing.assert_array_equal(np.asarray(other["a"]), (x + np.float32(1e-6)) * 3 + y)
    _kept()(x, y, n=4)
    assert _stored_jit.result_stats == {"read": 1, "written": 3}
    assert len(list((store / _stored_jit.RESULTS_SUBDIR).glob("*.pkl"))) == 3
    # an empty input (no particles in front of the camera, say) and a scalar one
    empty = np.zeros((0, 3), np.float32)
    for _ in range(2):
        out = _kept()(empty, y, n=3)
    assert out["a"].shape == (0, 3) and _stored_jit.result_stats == {"read": 2, "written": 4}
    # the same bytes as another dtype, and a bfloat16 input (no buffer format of its own)
    _kept()(x.view(np.int32), y, n=3)
    half = x.astype(jnp.bfloat16)
    for _ in range(2):
        out = _kept()(half, y, n=3)
    np.testing.assert_array_equal(np.asarray(out["a"]), half.astype(np.float32) * 3 + y)
    assert _stored_jit.result_stats == {"read": 3, "written": 6}


def test_outputs_not_kept_on_request(store, monkeypatch):
    x, y = np.arange(4, dtype=np.float32), np.float32(2.0)
    with _stored_jit.outputs_not_kept():
        _kept()(x, y, n=2)
    monkeypatch.setenv(_stored_jit.KEEP_ENV, "off")
    _kept()(x, y, n=2)
    assert _stored_jit.result_stats == {"read": 0, "written": 0}
    assert _stored_jit.stats["loaded"] == 1       # the program itself is still kept
    monkeypatch.delenv(_stored_jit.KEEP_ENV)
    _kept()(x, y, n=2)
    assert _stored_jit.result_stats == {"read": 0, "written": 1}


def _weak(x):
    return x + 1.0, 3.0


def test_outputs_not_kept_whole_are_not_kept(store, monkeypatch):
    # a weakly typed output (its type is not in the file) ...
    x = np.arange(3, dtype=np.float32)
    StoredJit(_weak, keep=True)(x)
    out = StoredJit(_weak, keep=True)(x)
    assert _stored_jit.result_stats == {"read": 0, "written": 0}
    assert _stored_jit.stats["loaded"] == 1 and out[1].weak_type
    # ... and outputs over the size limit
    monkeypatch.setattr(_stored_jit, "CALL_MAX_BYTES", 16)
    _kept()(x, np.float32(1.0), n=2)
    assert _stored_jit.result_stats["written"] == 0
    assert not list(store.glob(f"{_stored_jit.RESULTS_SUBDIR}/*.pkl"))


def test_an_unreadable_kept_output_is_computed_again(store):
    x, y = np.arange(4, dtype=np.float32), np.float32(2.0)
    _kept()(x, y, n=2)
    [path] = (store / _stored_jit.RESULTS_SUBDIR).glob("*.pkl")
    path.write_bytes(path.read_bytes()[:40])        # truncated
    out = _kept()(x, y, n=2)
    np.testing.assert_array_equal(np.asarray(out["a"]), x * 2 + y)
    assert _stored_jit.result_stats == {"read": 0, "written": 2} and path.stat().st_size > 40


def test_kept_outputs_are_pruned_least_lately_used_first(store, monkeypatch):
    x, y = np.arange(4, dtype=np.float32), np.float32(2.0)
    folder = store / _stored_jit.RESULTS_SUBDIR
    _kept()(x, y, n=2)
    [a] = folder.glob("*.pkl")
    _new_process(monkeypatch)
    _kept()(x, y, n=3)
    [b] = set(folder.glob("*.pkl")) - {a}
    os.utime(a, (1e9, 1e9))                     # written long ago, b less long ago
    os.utime(b, (1e9 + 10, 1e9 + 10))
    monkeypatch.setattr(_stored_jit, "FOLDER_MAX_BYTES", int(2.5 * a.stat().st_size))
    _new_process(monkeypatch)
    _kept()(x, y, n=2)                          # a read back: used lately
    _new_process(monkeypatch)
    _kept()(x, y, n=4)
    left = set(folder.glob("*.pkl"))
    assert len(left) == 2 and a in left and b not in left
    assert _stored_jit.result_stats == {"read": 1, "written": 3}


def test_a_process_prunes_nothing_it_used_and_stops_writing_past_half(store, monkeypatch):
    x, y = np.arange(4, dtype=np.float32), np.float32(2.0)
    _kept()(x, y, n=2)
    [a] = (store / _stored_jit.RESULTS_SUBDIR).glob("*.pkl")
    # a folder budget of 1.5 of these files, their outputs 32 bytes each
    monkeypatch.setattr(_stored_jit, "FOLDER_MAX_BYTES", int(1.5 * a.stat().st_size))
    _new_process(monkeypatch)
    _kept()(x, y, n=2)                          # read back: this process uses it
    monkeypatch.setattr(_stored_jit, "FOLDER_MAX_BYTES", 96)
    _kept()(x, y, n=3)                          # 32 bytes, within half of 96: written
    _kept()(x, y, n=4)                          # past half: not written
    assert _stored_jit.result_stats == {"read": 1, "written": 2}
    assert a.exists() and len(list(a.parent.glob("*.pkl"))) == 2


def test_a_default_static_given_or_left_out_is_one_program(store):
    x = np.arange(4, dtype=np.float32)
    _fresh()(x, 1.5, n=3)
    _fresh()(x, 1.5, n=3, k=2)       # k's default, given
    assert _stored_jit.stats["compiled"] == 1 and _stored_jit.stats["loaded"] == 1


def test_x64_is_in_the_key(store, x64):
    # the same int32 input traces to another program with x64 on: the half is float64
    half = lambda: StoredJit(lambda x: x * 0.5)
    x = np.arange(4, dtype=np.int32)
    wide = half()(x)
    jax.config.update("jax_enable_x64", False)
    narrow = half()(x)
    assert wide.dtype == jnp.float64 and narrow.dtype == jnp.float32
    assert _stored_jit.stats["compiled"] == 2 and _stored_jit.stats["loaded"] == 0


def test_x64_is_in_the_key_of_the_executables_in_memory(store, x64):
    # one function in one process, x64 turned off between two calls
    half = StoredJit(lambda x: x * 0.5)
    x = np.arange(4, dtype=np.int32)
    assert half(x).dtype == jnp.float64
    jax.config.update("jax_enable_x64", False)
    assert half(x).dtype == jnp.float32


def test_two_lambdas_of_one_scope_are_two_programs(store):
    make = [lambda: StoredJit(lambda x: x + 1.0), lambda: StoredJit(lambda x: x * 10.0)]
    x = jnp.arange(3.0)
    outs = [np.asarray(m()(x)) for m in make] + [np.asarray(m()(x)) for m in make]
    np.testing.assert_array_equal(outs[0], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(outs[1], [0.0, 10.0, 20.0])
    np.testing.assert_array_equal(outs[2], outs[0])
    np.testing.assert_array_equal(outs[3], outs[1])
    assert _stored_jit.stats["stored"] == 2 and _stored_jit.stats["loaded"] == 2


def test_closures_and_other_devices_are_plain_jit(store):
    scale = 3.0
    f = StoredJit(lambda x: x * scale)        # captures scale: in no key
    np.testing.assert_array_equal(np.asarray(f(jnp.ones(2))), 3.0)
    assert _stored_jit.stats["stored"] == 0 and _stored_jit.stats["compiled"] == 0
    g = _fresh()
    assert not _stored_jit.placed_elsewhere([jnp.ones(2), np.ones(2), 1.0])
    if len(jax.devices()) > 1:
        y = jax.device_put(jnp.ones(4), jax.devices()[1])
        assert _stored_jit.placed_elsewhere([y])
        np.testing.assert_array_equal(np.asarray(g(y, 1.0, n=2)[0]), 4.0)
        assert _stored_jit.stats["stored"] == 0


def test_a_program_that_fails_at_its_first_run_is_compiled_again(store, monkeypatch):
    """XLA:CPU can write an executable that reads back but lacks a kernel: its first run
    fails ('Function ... not found'); the file goes and the call is answered all the same."""
    x = np.arange(4, dtype=np.float32)
    want = np.asarray(_fresh()(x, 1.5, n=3)[0])
    (path,) = store.glob("*.bin")

    def broken(*args, **kwargs):
        raise jax.errors.JaxRuntimeError("NOT_FOUND: Function broadcast_fusion not found")
    monkeypatch.setattr(_stored_jit, "load", lambda p: broken)
    got = np.asarray(_fresh()(x, 1.5, n=3)[0])
    np.testing.assert_array_equal(got, want)
    assert _stored_jit.stats["failed"] == 1 and not path.exists()


def test_a_program_that_cannot_be_serialized_is_marked(store, monkeypatch):
    monkeypatch.setattr(_stored_jit.serialize_executable, "serialize",
                        lambda c: (_ for _ in ()).throw(ValueError("not serializable")))
    x = np.arange(4, dtype=np.float32)
    np.testing.assert_array_equal(np.asarray(_fresh()(x, 1.5, n=3)[0]), x * 3 + 3.0)
    assert _stored_jit.stats["stored"] == 0 and len(list(store.glob("*.unstorable"))) == 1
    calls = []
    monkeypatch.setattr(_stored_jit, "_compile_fresh", lambda lower: calls.append(1))
    np.testing.assert_array_equal(np.asarray(_fresh()(x, 1.5, n=3)[0]), x * 3 + 3.0)
    assert not calls      # through JAX's compilation cache, not compiled afresh again


def test_unstable_statics_and_tracers_are_plain_jit(store):
    class Opaque:          # hashable, but its repr is an address: not stable across runs
        pass

    f = StoredJit(lambda x, tag: x + 1.0, static_argnames=("tag",))
    np.testing.assert_array_equal(np.asarray(f(np.ones(2, np.float32), tag=Opaque())), 2.0)
    assert _stored_jit.stats["stored"] == 0 and not list(store.glob("*.bin"))
    # under grad and an outer jit the arguments are tracers: jax.jit's own path
    g = _fresh()
    d = jax.grad(lambda x: g(x, 1.0, n=2)[1] * 3.0)(jnp.ones(3))
    np.testing.assert_array_equal(np.asarray(d), 3.0)
    assert float(jax.jit(lambda x: g(x, 1.0, n=2)[1])(jnp.ones(3))) == 3.0
    assert _stored_jit.stats["stored"] == 0


@pytest.mark.parametrize("level", ["on", "off"])
def test_a_one_shot_stage_inside_an_outer_jit(store, monkeypatch, level):
    """A one-shot stage compiles with its own options at the top level; called inside an
    outer trace (the frame loop's step) it is traced into that program, which takes no
    options of its own (jax.jit refuses compiler options on a nested jit)."""
    if level == "off":      # as JSMOKE_STORED_EXECUTABLES=off, or no compilation cache
        monkeypatch.setattr(_stored_jit, "folder", lambda: None)
    f = StoredJit(lambda x: x * 2.0, one_shot=True)
    np.testing.assert_array_equal(np.asarray(f(jnp.arange(3.0))), [0.0, 2.0, 4.0])
    out = jax.jit(lambda x: f(x) + 1.0)(jnp.arange(3.0))
    np.testing.assert_array_equal(np.asarray(out), [1.0, 3.0, 5.0])


def test_an_unreadable_file_is_compiled_again(store):
    x = np.arange(4, dtype=np.float32)
    want = np.asarray(_fresh()(x, 1.5, n=3)[0])
    (path,) = store.glob("*.bin")
    path.write_bytes(b"not an executable")
    got = np.asarray(_fresh()(x, 1.5, n=3)[0])
    np.testing.assert_array_equal(got, want)
    assert _stored_jit.stats["compiled"] == 2 and _stored_jit.stats["loaded"] == 0
    assert path.read_bytes() != b"not an executable"     # written again, whole


class _State(eqx.Module):
    value: jax.Array
    note: jax.Array | None = None


def test_equinox_modules_travel_in_the_trees(store):
    """equinox compares an absent field's sentinel by identity: a tree definition read back
    by value would break its unflatten (the fit's solver state is such a module)."""
    f = lambda: StoredJit(lambda s: _State(s.value * 2.0, s.note))
    s = _State(jnp.arange(3.0))
    a = f()(s)
    b = f()(s)
    assert _stored_jit.stats["loaded"] == 1
    assert isinstance(b, _State) and b.note is None
    np.testing.assert_array_equal(np.asarray(b.value), np.asarray(a.value))


def test_decorator_with_static_argnums(store):
    @stored_jit(static_argnums=1)
    def power(x, n):
        return x ** n
    assert float(power(jnp.float32(2.0), 3)) == 8.0
    assert _stored_jit.stats["stored"] == 1


def test_varargs_with_positional_and_named_statics(store):
    """As the over rung's fragment build: *args with statics by position, and keyword-only
    statics by name (which have no position)."""
    def build(*args, scale=1.0, shift):
        x, width, y = args
        return (x * width + y) * scale + shift
    f = lambda: StoredJit(build, static_argnums=(1,), static_argnames=("scale", "shift"))
    x = jnp.arange(3.0)
    a = f()(x, 4, 2.0, scale=0.5, shift=1.0)
    b = f()(x, 4, 2.0, scale=0.5, shift=1.0)
    c = f()(x, 5, 2.0, scale=0.5, shift=1.0)
    np.testing.assert_array_equal(np.asarray(a), (np.arange(3.0) * 4 + 2.0) * 0.5 + 1.0)
    np.testing.assert_array_equal(np.asarray(b), np.asarray(a))
    np.testing.assert_array_equal(np.asarray(c), (np.arange(3.0) * 5 + 2.0) * 0.5 + 1.0)
    assert _stored_jit.stats == {"loaded": 1, "stored": 2, "compiled": 2, "failed": 0}


def test_old_environments_are_pruned(tmp_path, monkeypatch):
    root = tmp_path / _stored_jit.SUBDIR
    for i in range(_cache.KEEP_VERSIONS + 1):
        (root / f"old{i}").mkdir(parents=True)
        os.utime(root / f"old{i}", (1e9 + i, 1e9 + i))
    _stored_jit._environment_folder.cache_clear()
    try:
        here = _stored_jit._environment_folder(root)
    finally:
        _stored_jit._environment_folder.cache_clear()
    kept = sorted(p.name for p in root.iterdir())
    newest = [f"old{i}" for i in range(_cache.KEEP_VERSIONS + 1)][-(_cache.KEEP_VERSIONS
                                                                          - 1):]
    assert kept == sorted([here.name, *newest])


def test_read_ahead_reads_back_in_threads_what_the_last_run_used(store, monkeypatch):
    """A run under `read_ahead` lists the files it used, in order; the next run under the
    same key has each read back by a worker thread from the start, and calls the same
    program; the list is then what that run used. Another key reads nothing ahead."""
    import concurrent.futures
    import threading

    x = np.arange(4, dtype=np.float32)
    with _stored_jit.read_ahead("render", 1):
        first = _fresh()(x, 1.5, n=3)
        _fresh()(x, 1.5, n=4)
    (listing,) = (store / _stored_jit.READ_AHEAD_SUBDIR).glob("*.txt")
    names = listing.read_text().split()
    assert len(names) == 2 and set(names) == {p.name for p in store.glob("*.bin")}
    readers = []
    real = _stored_jit._read

    def spy(path, remove=True):
        readers.append((threading.current_thread().name, path.name))
        return real(path, remove)

    monkeypatch.setattr(_stored_jit, "_read", spy)
    with _stored_jit.read_ahead("render", 2):
        assert not _stored_jit._ahead.pending          # another key: nothing listed
    with _stored_jit.read_ahead("render", 1):
        assert set(_stored_jit._ahead.pending) == {store / n for n in names}
        concurrent.futures.wait(list(_stored_jit._ahead.pending.values()))
        again = _fresh()(x, 1.5, n=3)
    assert _stored_jit.stats["loaded"] == 1 and _stored_jit.stats["compiled"] == 2
    assert (names[0]) in [n for _, n in readers]
    assert readers and all(t.startswith("jsmoke-read-ahead") for t, _ in readers)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert listing.read_text().split() == names[:1]
    assert not _stored_jit._ahead.pending and _stored_jit._ahead.used is None


def test_a_wrong_read_ahead_list_costs_nothing_but_its_reading(store):
    """A list naming a missing file, a file that is not an executable, a path outside the
    folder: the run compiles or reads back what it calls, as without the list."""
    x = np.arange(4, dtype=np.float32)
    with _stored_jit.read_ahead("render"):
        want = _fresh()(x, 1.5, n=3)
    (listing,) = (store / _stored_jit.READ_AHEAD_SUBDIR).glob("*.txt")
    stored = listing.read_text().split()
    junk = store / ("0" * 64 + ".bin")
    junk.write_bytes(b"not an executable")
    outside = store.parent / f"{store.name}-outside.bin"      # not the folder's: left alone
    outside.write_bytes(b"not an executable")
    listing.write_text("\n".join(["f" * 64 + ".bin", junk.name, f"../{outside.name}",
                                  *stored]))
    with _stored_jit.read_ahead("render"):
        got = _fresh()(x, 1.5, n=3)
        with _stored_jit.read_ahead("render"):      # inside another: a plain block
            _fresh()(x, 1.5, n=3)
    # read ahead and found unreadable, but left: only a caller's own read removes a file
    assert junk.exists() and outside.exists()
    assert _stored_jit.stats["loaded"] == 2 and _stored_jit.stats["compiled"] == 1
    np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(want[0]))
    assert listing.read_text().split() == stored


def test_a_file_still_queued_is_read_by_its_caller(store, monkeypatch):
    """With the one worker busy on the first file listed, a call for the second does not
    wait behind it: its queued read is cancelled and done by the caller; the first is
    still the worker's, and a run that raises lists what it used first and keeps the rest."""
    import threading

    x = np.arange(4, dtype=np.float32)
    with _stored_jit.read_ahead("render"):
        _fresh()(x, 1.5, n=3)
        _fresh()(x, 1.5, n=4)
    (listing,) = (store / _stored_jit.READ_AHEAD_SUBDIR).glob("*.txt")
    names = listing.read_text().split()
    go, readers = threading.Event(), []
    real = _stored_jit._read

    def held(path, remove=True):
        readers.append((threading.current_thread() is threading.main_thread(), path.name))
        if threading.current_thread() is not threading.main_thread():
            assert go.wait(60)
        return real(path, remove)

    monkeypatch.setattr(_stored_jit, "_read", held)
    monkeypatch.setattr(_stored_jit, "READ_AHEAD_THREADS", 1)
    with pytest.raises(RuntimeError, match="stopped"):
        with _stored_jit.read_ahead("render"):
            got = _fresh()(x, 1.5, n=4)             # the second file: queued, so read here
            go.set()
            raise RuntimeError("stopped")
    assert (True, names[1]) in readers and (False, names[0]) in readers
    assert (False, names[1]) not in readers
    np.testing.assert_array_equal(np.asarray(got[0]), x * 4 + 3.0)
    assert listing.read_text().split() == [names[1], names[0]]


def test_the_read_ahead_key_of_a_scene_leaves_out_its_parameters():
    """`programs_key`: a scene at other [params] or another fit start runs the same
    programs, one of another size does not."""
    from pathlib import Path

    from jsmoke._scene import load_scene, with_params
    path = Path(__file__).resolve().parent.parent / "data/scenes/default.toml"
    scene = load_scene(path)
    fitted = with_params(scene, {"density": 0.05, "softness": 0.4})
    assert repr(fitted) != repr(scene)
    assert _stored_jit.programs_key(fitted) == _stored_jit.programs_key(scene)
    started = load_scene(path, ["init.density=0.09"])
    assert started.init and _stored_jit.programs_key(started) == _stored_jit.programs_key(scene)
    wider = load_scene(path, ["render.width=64"])
    assert _stored_jit.programs_key(wider) != _stored_jit.programs_key(scene)


def _run(*args, cache, stored=True, code=None):
    """`python -m jsmoke ARGS` (or `python -c CODE ARGS`) in a process of its own with the
    cache folder given; its stdout."""
    env = dict(os.environ, JSMOKE_CACHE_DIR=str(cache))
    env.pop(_stored_jit.ENV, None)
    if not stored:
        env[_stored_jit.ENV] = "off"
    head = ["-m", "jsmoke"] if code is None else ["-c", code]
    r = subprocess.run([sys.executable, *head, *args], capture_output=True, text=True,
                       timeout=600, env=env)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_render_and_fit_read_back_in_a_new_process(tmp_path):
    """The commands as a user runs them twice: the second process compiles nothing the
    first compiled, and renders and fits the same numbers bit for bit (the fit's solve
    calls LAPACK, which a program read back unlowered must find bound). A run without the
    stored level fills JAX's compilation cache first: an executable read from that cache
    and stored as it is would fail once read back again."""
    cache = tmp_path / "cache"
    small = ["--set", "render.width=48", "--set", "render.height=48",
             "--set", "smoke.per_slot=32"]
    _run("render", *small, "-o", str(tmp_path / "plain.png"), "--raw",
         str(tmp_path / "plain.npy"), cache=cache, stored=False)
    outs = []
    # the first (which writes its programs) says at its exit whether it imported equinox
    said = ("import atexit, sys; atexit.register(lambda: print('equinox imported:', "
            "'equinox' in sys.modules)); sys.argv[0] = 'jsmoke'; "
            "from jsmoke.cli import run; run()")
    for i in range(2):
        out = _run("render", *small, "-v", "-o", str(tmp_path / f"r{i}.png"),
                   "--raw", str(tmp_path / f"r{i}.npy"), cache=cache,
                   code=said if i == 0 else None)
        outs.append(out)
    assert "0 read back" in outs[0] and ", 0 compiled" in outs[1], outs
    # a render uses no equinox, and writing its programs does not import it (0.13 s)
    assert "equinox imported: False" in outs[0], outs[0]
    # the second render reads prepare's outputs back (the first wrote them) and writes none
    assert re.search(r"kept stage outputs: 0 read back, [1-9]\d* written", outs[0]), outs
    assert re.search(r"kept stage outputs: [1-9]\d* read back, 0 written", outs[1]), outs
    np.testing.assert_array_equal(np.load(tmp_path / "r0.npy"), np.load(tmp_path / "r1.npy"))
    # and what jax.jit alone renders
    np.testing.assert_array_equal(np.load(tmp_path / "r0.npy"), np.load(tmp_path / "plain.npy"))
    import json
    reports = []
    for i in range(2):
        _run("fit", *small, "--params", "density,softness", "--report",
             str(tmp_path / f"fit{i}.json"), cache=cache)
        reports.append(json.loads((tmp_path / f"fit{i}.json").read_text()))
    assert reports[0]["params_fit"] == reports[1]["params_fit"]
    assert reports[0]["num_steps"] == reports[1]["num_steps"] > 0
    assert reports[0]["stored_executables"]["compiled"] > 0
    assert reports[1]["stored_executables"]["compiled"] == 0
    # the second reads back the solve and the Jacobian the first compiled, and the outputs
    # of prepare's stages, which the renders and the first fit kept
    kept = [r["kept_stage_outputs"] for r in reports]
    assert kept[0]["written"] > 0 and kept[1]["written"] == 0
    assert kept[1]["read"] >= kept[0]["written"]
    assert reports[1]["stored_executables"]["loaded"] + kept[1]["read"] > \
        reports[0]["stored_executables"]["compiled"]


def test_only_a_program_that_calls_lapack_needs_it_bound():
    """Binding LAPACK's handlers imports SciPy's LAPACK (a third of a second of every warm
    run); a stored program carries whether it calls LAPACK, so a read-back render does not
    bind them and the fit's solve does (the read-back test above fails without them)."""
    # compiled as a program to be stored is (JAX's persistent cache off: an executable read
    # from it has no HLO text to look in, and counts as calling LAPACK)
    solve = _stored_jit._compile_fresh(
        lambda: jax.jit(lambda a, b: jnp.linalg.solve(a, b)).lower(jnp.eye(3), jnp.ones(3)))
    plain = _stored_jit._compile_fresh(
        lambda: jax.jit(lambda a: jnp.cumsum(a * 2.0)).lower(jnp.ones(3)))
    assert _stored_jit.calls_lapack(solve)
    assert not _stored_jit.calls_lapack(plain)


def test_a_render_read_back_binds_no_lapack(tmp_path):
    cache = tmp_path / "cache"
    small = ["--set", "render.width=32", "--set", "render.height=32",
             "--set", "smoke.per_slot=16"]
    code = ("import sys; from jsmoke.cli import main; main(sys.argv[1:]); "
            "from jsmoke import _stored_jit; "
            "print('lapack', _stored_jit._bind_lapack.cache_info().currsize)")
    outs = [_run("render", *small, "-v", "-o", str(tmp_path / f"r{i}.png"), cache=cache,
                 code=code) for i in range(2)]
    assert ", 0 compiled" in outs[1], outs[1]
    assert "lapack 0" in outs[1], outs[1]


def test_a_one_shot_twin_is_the_same_stage_compiled_apart(store):
    """`one_shot_twin`: the function, statics and `keep` of its stage, under a program name
    of its own (so the two never share an executable or kept outputs), the same results."""
    x, y = np.arange(5, dtype=np.float32), np.float32(0.25)
    stage = StoredJit(_affine, static_argnames=("n", "k"), keep=True)
    twin = stage.one_shot_twin()
    assert twin._name == stage._name + "/one_shot" and twin._one_shot and twin._keep
    a, b = stage(x, y, n=3, k=4), twin(x, y, n=3, k=4)
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=1e-6)
    assert _stored_jit.stats["compiled"] == 2 and _stored_jit.result_stats["written"] == 2
