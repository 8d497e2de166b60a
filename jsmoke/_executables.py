"""Compiled executables of the fit, kept per shapes and statics.

`jax.jit` keeps its own cache, but does not say whether a call compiled or how long that
took; a fit reports its compile time apart from its solve time, so it compiles explicitly
(`lower(...).compile()`) and keeps the executables here, and on disk through `_stored_jit`
(the seconds reported are then those of reading it back).
"""

from __future__ import annotations

import functools
import time

import jax

from . import _stored_jit

COMPILED: dict = {}
COMPILED_MAX = 32   # executables kept (each holds a compiled scene); oldest dropped first


def _shape_key(tree):
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((tuple(x.shape), str(x.dtype)) for x in leaves)


def compiled(kind: str, fun, args, static: dict):
    """A compiled executable for `fun(*args, **static)`, built once per shapes and statics.
    Returns (compiled, seconds spent compiling now: 0.0 when it came from the cache)."""
    key = (kind, _shape_key(args), tuple(sorted(static.items())), _stored_jit._settings())
    hit = COMPILED.get(key)
    if hit is not None:
        return hit, 0.0
    t0 = time.perf_counter()
    run = functools.partial(fun, **static)
    run.__name__ = kind   # the program's name in JAX's logs and cache: jit_solve, ...
    leaves, treedef = jax.tree.flatten(args)
    name = _stored_jit.program_name(fun)
    if name is None:
        exe = jax.jit(run).lower(*args).compile()
    else:
        # kept on disk too (`_stored_jit`): a second run reads it back instead of tracing
        # and lowering it (a new jax.jit each time: nothing of JAX's caches is reused)
        exe, _ = _stored_jit.load_or_compile(
            name, lambda: jax.jit(run).lower(*args), repr(tuple(sorted(static.items()))),
            leaves, treedef)
    while len(COMPILED) >= COMPILED_MAX:
        COMPILED.pop(next(iter(COMPILED)))
    COMPILED[key] = exe
    return exe, time.perf_counter() - t0
