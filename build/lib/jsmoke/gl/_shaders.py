"""GLSL sources of the reference back end, one file per stage under `shaders/`.

GLSL 3.30 has no #include; `#include "name.glsl"` lines are replaced here by that file, so
that the shadow-map lookup and SCAO's curvature exist once and every stage that needs them
runs the same code.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

SHADER_DIR = Path(__file__).resolve().parent / "shaders"
_INCLUDE = re.compile(r'^\s*#include\s+"([^"]+)"\s*$', re.MULTILINE)


@cache
def source(name: str) -> str:
    text = (SHADER_DIR / name).read_text()
    return _INCLUDE.sub(lambda m: source(m.group(1)), text)


def program(ctx, vertex: str, fragment: str | None = None, geometry: str | None = None,
            varyings: tuple = ()):
    return ctx.program(
        vertex_shader=source(vertex),
        fragment_shader=source(fragment) if fragment else None,
        geometry_shader=source(geometry) if geometry else None,
        varyings=varyings)
