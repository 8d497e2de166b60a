"""Small helpers shared by the passes: uniforms, matrices, object lifetimes."""

from __future__ import annotations

import numpy as np

from .._camera import View, projection_matrix, view_matrix


def f32(x) -> np.ndarray:
    return np.asarray(x, np.float32)


def clip_matrix(view: View) -> bytes:
    """projection @ view (gluPerspective @ gluLookAt, from _camera) in float64, then float32,
    as column-major bytes: GLSL's mat4 layout is the bytes of the transpose of numpy's
    row-major array."""
    m = projection_matrix(view) @ view_matrix(view)
    return np.ascontiguousarray(m.T, np.float32).tobytes()


def set_uniforms(prog, **values):
    """Set uniforms by name; names the compiler optimised out of this program are skipped
    (a stage that does not use the shadow map, say). Python floats become float32 in GL by
    round-to-nearest, as jnp.asarray(x, float32) does on the JAX side."""
    for name, v in values.items():
        u = prog.get(name, None)
        if u is None:
            continue
        if isinstance(v, bytes):
            u.write(v)
        elif isinstance(v, (tuple, list, np.ndarray)):
            u.value = tuple(float(x) for x in np.asarray(v).ravel())
        elif isinstance(v, (bool, np.bool_)):
            u.value = int(v)
        else:
            u.value = v


def view_uniforms(view: View, prefix: str = "u_") -> dict:
    """A View's axes and clip distances (float32, as the JAX path holds them)."""
    return {f"{prefix}eye": f32(view.eye), f"{prefix}right": f32(view.right),
            f"{prefix}up": f32(view.up), f"{prefix}forward": f32(view.forward),
            f"{prefix}near": float(view.near), f"{prefix}far": float(view.far)}


def light_uniforms(light: View, size: int, bias: float) -> dict:
    """What shadow_taps.glsl needs: the light's view, the map's size, the bias."""
    u = view_uniforms(light, "u_light_")
    u.update(u_light_tan_half_fov=float(light.tan_half_fov),
             u_light_aspect=float(light.aspect), u_shadow_size=int(size), u_bias=float(bias))
    return u


class Pool:
    """GL objects of one call, released together (in reverse order of creation)."""

    def __init__(self):
        self.items = []

    def __call__(self, obj):
        self.items.append(obj)
        return obj

    def release(self):
        for obj in reversed(self.items):
            obj.release()
        self.items.clear()
