"""Buffer textures (samplerBuffer), which moderngl 5 does not wrap: a few raw GL calls.

The mesh pass reads per-corner data (normal, SCAO x) by gl_PrimitiveIDIn * 3 + corner, an
index into a flat array: a buffer texture is what GL 3.3 offers for that. The entry points
come from eglGetProcAddress (the context is an EGL one); the texture is bound on a unit
of its own, which no moderngl texture uses.
"""

from __future__ import annotations

import ctypes
import ctypes.util

import numpy as np

GL_TEXTURE0 = 0x84C0
GL_TEXTURE_BUFFER = 0x8C2A
GL_RGBA32F = 0x8814

_uint = ctypes.c_uint
_gl = None


def _functions():
    global _gl
    if _gl is None:
        name = ctypes.util.find_library("EGL") or "libEGL.so.1"
        egl = ctypes.CDLL(name)
        egl.eglGetProcAddress.restype = ctypes.c_void_p
        egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]

        def load(fname, *argtypes):
            addr = egl.eglGetProcAddress(fname.encode())
            if not addr:
                raise RuntimeError(f"OpenGL function {fname} not available through EGL")
            return ctypes.CFUNCTYPE(None, *argtypes)(addr)

        _gl = dict(
            gen=load("glGenTextures", ctypes.c_int, ctypes.POINTER(_uint)),
            delete=load("glDeleteTextures", ctypes.c_int, ctypes.POINTER(_uint)),
            bind=load("glBindTexture", _uint, _uint),
            active=load("glActiveTexture", _uint),
            tex_buffer=load("glTexBuffer", _uint, _uint, _uint),
            use_program=load("glUseProgram", _uint),
            uniform1i=load("glUniform1i", ctypes.c_int, ctypes.c_int),
        )
    return _gl


def set_sampler_unit(prog, name: str, unit: int):
    """Point a samplerBuffer uniform at a texture unit. moderngl does not know the type
    (GL_SAMPLER_BUFFER) and silently drops writes to it, leaving it at unit 0, where a
    sampler2D of the same program may already be: GL then refuses every draw
    (GL_INVALID_OPERATION)."""
    gl = _functions()
    gl["use_program"](prog.glo)
    gl["uniform1i"](prog[name].location, unit)
    gl["use_program"](0)


class BufferTexture:
    """An RGBA32F buffer texture over a moderngl Buffer holding `data` [n, 4] float32."""

    def __init__(self, ctx, data: np.ndarray):
        data = np.ascontiguousarray(data, np.float32)
        if data.ndim != 2 or data.shape[1] != 4:
            raise ValueError(f"buffer texture data must be [n, 4], got {data.shape}")
        self._gl = _functions()
        self.buffer = ctx.buffer(data.tobytes())
        name = _uint(0)
        self._gl["gen"](1, ctypes.byref(name))
        self.glo = name.value
        self._gl["bind"](GL_TEXTURE_BUFFER, self.glo)
        self._gl["tex_buffer"](GL_TEXTURE_BUFFER, GL_RGBA32F, self.buffer.glo)
        self._gl["bind"](GL_TEXTURE_BUFFER, 0)

    def use(self, unit: int):
        self._gl["active"](GL_TEXTURE0 + unit)
        self._gl["bind"](GL_TEXTURE_BUFFER, self.glo)

    def release(self):
        if self.glo:
            name = _uint(self.glo)
            self._gl["delete"](1, ctypes.byref(name))
            self.glo = 0
            self.buffer.release()
