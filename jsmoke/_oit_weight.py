"""The depth weight of weighted blended OIT (`blend = "wboit"`, MODEL.md 8.6), apart from
`_wboit` because the fragment caches that store it (`_over`, `_opacity`) are built before
`_wboit` sums them, and `_wboit` builds on `_over`."""

from __future__ import annotations

import jax.numpy as jnp

from ._camera import to_view_space


def depth_weight(z):
    """g(z) [...] of McGuire & Bavoil's eq. 8, z the view depth (scene units):
    clamp(10 / (1e-5 + (|z|/10)^3 + (|z|/200)^6), 1e-2, 3e3); the weight is a g(z). The
    scenes' smoke lies at z = 1.9..8.2, where neither clamp acts (3e3 binds below z = 1.49,
    1e-2 beyond z ~ 100) and g falls as 1e4 / z^3: of the paper's four weights it separates
    near from far most there (MODEL.md 8.6 gives the others' ratios). Products, not pow,
    so that GLSL forms the same float32 numbers."""
    u = jnp.abs(z) * 0.1
    v = jnp.abs(z) * 0.005
    v3 = v * v * v
    return jnp.clip(10.0 / (1e-5 + u * u * u + v3 * v3), 1e-2, 3e3)


def particle_depth_weight(view, pos):
    """g(z_p) [M] of particles pos [M, 3] (every fragment of a billboard has its particle's
    view depth)."""
    _, _, z = to_view_space(view, pos)
    return depth_weight(z)
