"""The OpenGL 3.3 core reference back end (moderngl, headless EGL): the same model as the
JAX path (docs MODEL.md), pass by pass on the GPU, for parity tests and as a fast renderer.
"""

from ._context import GLUnavailable as GLUnavailable
from ._context import gl_available as gl_available
from ._renderer import GLRenderer as GLRenderer
from ._renderer import GLResult as GLResult
