"""The surfaces' light scattered by the smoke (`[smoke] bounce`, MODEL.md 8.7).

Smoke in front of a lit wall and floor is lit by them too: the light the surfaces pass on
reaches the smoke from all around it, and a share of it is scattered toward the camera. The
model takes the surfaces' colour around the smoke from the frame's own mesh layer M (what
the pixel's neighbourhood shows behind the smoke), blurred by a Gaussian of σ = bounce × H
pixels, and adds it where the smoke is, at its opacity:

    C = smoke + T M + b ρ_s ⊙ (1 − T) G_σ * M

b the fitted `bounce_gain`, ρ_s the smoke's albedo, T the over rung's transmittance. The
blur is separable, taps |x| <= R = ceil(3σ), weights exp(−x²/2σ²) over their sum, the
image reflected at its edges (x = −1 reads 0, x = n reads n − 1): the GL path
(`shaders/bounce.frag`) reads the same taps in two passes, this one applies each axis as a
constant [n, n] matrix (built once per shape, outside the traced program).
"""

from __future__ import annotations

import math
from functools import lru_cache

import jax.numpy as jnp
import numpy as np

from ._camera import lead


def taps(sigma: float) -> np.ndarray:
    """The blur's weights [2R + 1] for offsets -R..R, R = ceil(3 sigma), summing to 1."""
    r = int(math.ceil(3.0 * sigma))
    x = np.arange(-r, r + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def reflect(i: np.ndarray, n: int) -> np.ndarray:
    """Pixel index i (any integer) folded into 0..n-1 by reflection at the edges (the edge
    pixel repeated: -1 -> 0, n -> n - 1), as often as the offset needs."""
    j = np.mod(i, 2 * n)
    return np.where(j >= n, 2 * n - 1 - j, j)


@lru_cache(maxsize=16)
def blur_matrix(n: int, sigma: float) -> np.ndarray:
    """float64 [n, n]: row i the weights of the pixels that the blur of pixel i reads."""
    w = taps(sigma)
    r = (len(w) - 1) // 2
    m = np.zeros((n, n), np.float64)
    rows = np.arange(n)
    for k, x in enumerate(range(-r, r + 1)):
        np.add.at(m, (rows, reflect(rows + x, n)), w[k])
    m.setflags(write=False)
    return m


def blur(image, sigma: float):
    """G_sigma * image for image [H, W, C]: the separable blur of the module's docstring, in
    the image's dtype. Dense: the matrices are constants of the program (H² + W² values) and
    the product costs H W (H + W) C multiply-adds, 0.8 G at 512², 6.4 G at 1024² (a banded
    or FFT blur would scale better; the bundled scenes' sizes do not need it)."""
    h, w = image.shape[0], image.shape[1]
    mh = jnp.asarray(blur_matrix(h, float(sigma)), image.dtype)
    mw = jnp.asarray(blur_matrix(w, float(sigma)), image.dtype)
    return jnp.einsum("ij,jkc,lk->ilc", mh, image, mw)


def bounce_light(bounce_gain, smoke_albedo, transmittance, behind, sigma: float):
    """b rho_s (1 - T) G_sigma * M [H, W, 3]: transmittance T [H, W], behind M [H, W, 3] (the
    mesh layer or the background), smoke_albedo rho_s (3,)."""
    albedo = lead(jnp.asarray(smoke_albedo, behind.dtype), 3)
    return (bounce_gain * (1.0 - transmittance))[..., None] * albedo * blur(behind, sigma)
