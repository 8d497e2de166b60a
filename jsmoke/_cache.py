"""JAX's persistent compilation cache for jsmoke's entry points.

Most of a first `jsmoke render` is XLA compiling the stages of `prepare` and the frame; the
same programs compile again on every run unless they are kept. `enable()` points JAX's
persistent cache at a folder under the user's cache directory, once per process, when
`prepare`, `fit` or a stored entry point (`_stored_jit`) first runs (or the CLI starts).
It is on by default:

- `JSMOKE_CACHE_DIR=/some/folder` moves it; `JSMOKE_CACHE_DIR=off` (or `0`, `none`, empty)
  turns it off; `jsmoke --cache-dir DIR|off ...` does the same for one command;
- a cache folder the user configured for JAX already (`jax_compilation_cache_dir`) is kept.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

ENV = "JSMOKE_CACHE_DIR"
_OFF = ("", "0", "off", "none", "false")
# programs that compile faster than this are not worth a file (the cache's own overhead)
MIN_COMPILE_SECONDS = 0.0

_state = {"done": False, "dir": None}


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "jsmoke" / "jax"


def enable(setting: str | os.PathLike | None = None) -> Path | None:
    """Turn the persistent compilation cache on (once per process); returns its folder, or
    None when it is off. setting: a folder, "off", or None for $JSMOKE_CACHE_DIR, else the
    default folder."""
    if _state["done"] and setting is None:
        return _state["dir"]
    _state["done"] = True
    if jax.config.jax_compilation_cache_dir:     # the user's own JAX setting wins
        _state["dir"] = Path(jax.config.jax_compilation_cache_dir)
        return _state["dir"]
    value = os.environ.get(ENV) if setting is None else str(setting)
    if value is not None and value.strip().lower() in _OFF:
        _state["dir"] = None
        return None
    folder = Path(value).expanduser() if value else default_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        _state["dir"] = None      # an unwritable cache only costs time: run without it
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    _state["dir"] = folder
    return folder
