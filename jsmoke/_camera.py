"""Pinhole views: the camera and the light's shadow-map view share one description.

A `View` is a pytree of arrays (so that an orbiting light or a second camera is data, not a
recompile); its pixel size is static and passed beside it. The matrices follow OpenGL
(gluLookAt, gluPerspective) so that the GL back end can use them as they are.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import lax

from ._types import Scalar, Vec3


class View(NamedTuple):
    """A perspective view. All fields are arrays; shapes in brackets.

    eye [3]: centre of projection (world). right, up, forward [3]: orthonormal camera axes
    (world), forward pointing into the scene. tan_half_fov [] : tan of half the vertical
    field of view. aspect []: width / height. near, far []: clip distances along `forward`.
    """

    eye: Vec3
    right: Vec3
    up: Vec3
    forward: Vec3
    tan_half_fov: Scalar
    aspect: Scalar
    near: Scalar
    far: Scalar


def lead(v, ndim: int):
    """`v` with leading axes of size 1 added up to rank `ndim` (unchanged if already that
    rank): NumPy's rank promotion written out (the same `lax.broadcast_to_rank` that JAX's
    implicit promotion applies, so results are identical), for code that must run under
    jax_numpy_rank_promotion="raise". E.g. lead(view.eye, points.ndim) for [..., 3] points."""
    return lax.broadcast_to_rank(v, ndim)


def look_at_basis(eye, target, up) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, forward) of a look-at camera, float64 numpy. Raises ValueError when
    `up` is parallel to the viewing direction or eye == target."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    f = target - eye
    nf = np.linalg.norm(f)
    if not nf > 0:
        raise ValueError("eye and target coincide")
    f = f / nf
    r = np.cross(f, up)
    nr = np.linalg.norm(r)
    if not nr > 1e-9:
        raise ValueError("up is parallel to the viewing direction")
    r = r / nr
    u = np.cross(r, f)
    return r, u, f


def make_view(eye, target, up, fov_deg, aspect, near, far, dtype=jnp.float32) -> View:
    r, u, f = look_at_basis(eye, target, up)
    a = lambda x: jnp.asarray(x, dtype)
    return View(a(eye), a(r), a(u), a(f), a(np.tan(np.radians(fov_deg) / 2.0)), a(aspect),
                a(near), a(far))


def view_matrix(view: View) -> np.ndarray:
    """4x4 world-to-eye matrix (gluLookAt), float64 numpy, column vectors."""
    r, u, f, e = (np.asarray(x, np.float64) for x in (view.right, view.up, view.forward, view.eye))
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = r, u, -f
    m[:3, 3] = -m[:3, :3] @ e
    return m


def projection_matrix(view: View) -> np.ndarray:
    """4x4 eye-to-clip matrix (gluPerspective), float64 numpy."""
    t = float(view.tan_half_fov)
    a = float(view.aspect)
    n, fa = float(view.near), float(view.far)
    m = np.zeros((4, 4))
    m[0, 0] = 1.0 / (a * t)
    m[1, 1] = 1.0 / t
    m[2, 2] = -(fa + n) / (fa - n)
    m[2, 3] = -2.0 * fa * n / (fa - n)
    m[3, 2] = -1.0
    return m


def pixel_slopes(col, row, width: int, height: int, tan_x, tan_y):
    """The slopes (sx, sy) of the ray through the centre of pixel (col, row) (floats, any
    shape; row 0 the top row), for the view's tan_x = tan_half_fov * aspect and tan_y =
    tan_half_fov: the point at view depth z on it is eye + z (forward + sx right + sy up).
    Pure arithmetic, so that the splats, the tile sums and the GPU kernel form it alike."""
    sx = ((col + 0.5) / width * 2.0 - 1.0) * tan_x
    sy = (1.0 - (row + 0.5) / height * 2.0) * tan_y
    return sx, sy


def pixel_rays(view: View, width: int, height: int):
    """Unnormalised ray directions through pixel centres, (H, W, 3), scaled so that
    dot(d, forward) == 1: a point at view depth z on the ray is eye + z * d.

    Row 0 is the top row of the image (y up in the view means row index down)."""
    j = (jnp.arange(width, dtype=view.eye.dtype) + 0.5) / width * 2.0 - 1.0
    i = 1.0 - (jnp.arange(height, dtype=view.eye.dtype) + 0.5) / height * 2.0
    sx = j[None, :, None] * (view.tan_half_fov * view.aspect)
    sy = i[:, None, None] * view.tan_half_fov
    return lead(view.forward, 3) + sx * lead(view.right, 3) + sy * lead(view.up, 3)


def texel_rays(view: View, size: int):
    """Ray directions through shadow-map texel centres, (S, S, 3), dot(d, forward) == 1.

    Row 0 is t = 0, the bottom of the light's image (GL texture order)."""
    c = (jnp.arange(size, dtype=view.eye.dtype) + 0.5) / size * 2.0 - 1.0
    sx = c[None, :, None] * (view.tan_half_fov * view.aspect)
    sy = c[:, None, None] * view.tan_half_fov
    return lead(view.forward, 3) + sx * lead(view.right, 3) + sy * lead(view.up, 3)


def to_view_space(view: View, points):
    """World points (..., 3) -> (x, y, z): z the view depth, x and y in units of z."""
    d = points - lead(view.eye, np.ndim(points))
    return dot3(d, view.right), dot3(d, view.up), dot3(d, view.forward)


def dot3(d, v):
    """d (..., 3) . v (3,). On a GPU as products and sums: there `d @ v` over many points
    compiles to a matrix product of inner size 3 (a Triton gemm) that fuses with nothing,
    so that its (N, 3) operand is written to memory and read back; the frame loop's
    per-fragment shadow lookup at 512^2 spent 12 of its 20 ms there. Written out, it fuses
    into the arithmetic around it. On a CPU the product is kept: there it ran faster (the
    default scene's frame 15-17 ms against 17-25 ms written out)."""
    return lax.platform_dependent(d, v, cpu=lambda d, v: d @ v, default=_dot3_written)


def _dot3_written(d, v):
    """`dot3` as products and sums (the GPU's form)."""
    return d[..., 0] * v[0] + d[..., 1] * v[1] + d[..., 2] * v[2]


def project(view: View, points):
    """World points (..., 3) -> normalised device coords (ndc_x, ndc_y) in [-1, 1] and
    view depth z. Points with z <= 0 give meaningless ndc; callers mask on z."""
    x, y, z = to_view_space(view, points)
    zs = jnp.where(jnp.abs(z) > 1e-12, z, 1e-12)
    return x / (zs * view.tan_half_fov * view.aspect), y / (zs * view.tan_half_fov), z


def focal_px(view: View, height: int):
    """Pixels per unit of (lateral / depth): a length l at view depth z spans l*f/z px."""
    return height / (2.0 * view.tan_half_fov)
