"""The reference back end's OpenGL 3.3 core context: headless, through EGL.

No window system is needed: Mesa's llvmpipe (CPU) or a GPU driver with EGL both serve.
Every failure to make a context is one `GLUnavailable` whose message is one line saying why
and what to install, so that a test can skip with it (or fail with it under CI).
"""

from __future__ import annotations

import functools

_INSTALL = ("install Mesa's EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) "
            "or run with a GPU driver")
REQUIRE = 330


class GLUnavailable(RuntimeError):
    """No OpenGL 3.3 core context could be made; the message is one line."""


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    text = f"{type(e).__name__}: {text}" if text else type(e).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def create_context():
    """A standalone moderngl context, OpenGL >= 3.3 core through EGL; GLUnavailable if not."""
    try:
        import moderngl
    except Exception as e:  # moderngl or glcontext missing, or a broken native module
        raise GLUnavailable(f"no OpenGL 3.3 context through EGL (cannot import moderngl: "
                            f"{_one_line(e)}); pip install moderngl, and {_INSTALL}") from None
    try:
        ctx = moderngl.create_standalone_context(backend="egl", require=REQUIRE)
    except Exception as e:  # glcontext raises plain Exceptions with EGL's reason
        raise GLUnavailable(
            f"no OpenGL 3.3 context through EGL ({_one_line(e)}); {_INSTALL}") from None
    if ctx.version_code < REQUIRE:
        version = ctx.info.get("GL_VERSION", "?")
        ctx.release()
        raise GLUnavailable(f"no OpenGL 3.3 context through EGL (got {version}); {_INSTALL}")
    return ctx


@functools.lru_cache(maxsize=1)
def gl_available() -> tuple[bool, str]:
    """(True, renderer and version) when a context can be made, else (False, the one-line
    reason). Makes (and releases) one context the first time; cached after that."""
    try:
        ctx = create_context()
    except GLUnavailable as e:
        return False, str(e)
    info = f"{ctx.info.get('GL_RENDERER', '?')} / {ctx.info.get('GL_VERSION', '?')}"
    ctx.release()
    return True, info
