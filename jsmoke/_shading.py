"""Mesh shading (thesis 3.2, 3.4, 3.5): Blinn-Phong with 2x2 PCF shadows, the optional rim
(Fresnel) highlight, and the SCAO ambient term.

The shading is split at the fitted parameters: `mesh_layer` computes, once per frame and
view, everything that does not depend on them (direct light, specular, rim, the albedo and
SCAO curvature under each pixel); `mesh_color` adds the ambient term k_a * ao(x; k_c, k_r)
that the fit varies.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ._camera import View, lead, pixel_rays
from ._falloff import falloff
from ._scao import ambient_occlusion
from ._shadow import hard_lit, shadow_taps
from ._types import DepthImage, Image


class MeshLayer(NamedTuple):
    """base [H, W, 3] linear RGB: rho*I_L*s*max(N.L,0) + ks*I_L*s*max(N.H,0)^n + rim, the
    background colour where no mesh is hit; albedo [H, W, 3] rho (0 off the mesh);
    scao_x [H, W] interpolated curvature x = lambda*H (0 off the mesh); depth [H, W] view
    depth of the opaque scene (scene units, `far` where empty); shadow [H, W] the PCF
    factor s (1 off the mesh), kept for inspection and parity tests. With `[smoke] shadows
    = "opacity"` (MODEL.md 8.4) base holds the rim (or background) only, direct [H, W, 3]
    the diffuse + specular term (0 off the mesh) and opacity [H, W] the smoke's O at the
    pixel (`_opacity.mesh_opacity`): the direct term is multiplied by exp(-density O)."""
    base: Image
    albedo: Image
    scao_x: DepthImage
    depth: DepthImage
    shadow: DepthImage
    direct: Image | None = None
    opacity: DepthImage | None = None


def safe_normalize(v, eps=1e-12):
    """v / |v|, 0 (with zero gradient) where |v| = 0: the double-where trick."""
    n2 = jnp.sum(v * v, -1, keepdims=True)
    ok = n2 > eps * eps
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)


def mesh_layer(view: View, width: int, height: int, frags, mesh, light_pos, light_intensity,
               light_view: View | None, shadow_map, bias, background,
               falloff_target=None, split_direct: bool = False) -> MeshLayer:
    """Shade the camera G-buffer `frags` (face [H,W], bary [H,W,3], depth [H,W]).

    mesh: a dict of jnp arrays with the SceneMesh fields triangles, normals, albedo,
    specular, shininess, rim, scao_x (one row per face). shadow_map None means no occluder
    casts a shadow (s = 1). falloff_target: the light's target [3] when `[light] falloff`
    is on (I_L becomes I_L F(x) at the mesh point x, `_falloff`), None for constant I_L."""
    hit = frags.face >= 0
    f = jnp.where(hit, frags.face, 0)
    b = frags.bary[..., :, None]                                      # [H, W, 3, 1]
    x = jnp.sum(mesh["triangles"][f] * b, -2)                         # world point
    n = safe_normalize(jnp.sum(mesh["normals"][f] * b, -2))
    L = safe_normalize(lead(light_pos, x.ndim) - x)
    V = safe_normalize(-pixel_rays(view, width, height))
    Hh = safe_normalize(L + V)
    if shadow_map is None:
        s = jnp.ones(hit.shape, x.dtype)
    else:
        s = hard_lit(shadow_taps(light_view, shadow_map, x), bias)
    ndl = jnp.maximum(jnp.sum(n * L, -1), 0.0)
    ndh = jnp.maximum(jnp.sum(n * Hh, -1), 0.0)
    rho = mesh["albedo"][f]
    spec = mesh["specular"][f] * jnp.power(ndh, mesh["shininess"][f])
    rim = mesh["rim"][f] * jnp.power(jnp.clip(0.7 - jnp.sum(n * V, -1), 0.0, 1.0), 4)[..., None]
    li = lead(light_intensity, 3)                                     # [1, 1, 3]
    lit = s if falloff_target is None else s * falloff(x, light_pos, falloff_target)
    shaded = (rho * ndl[..., None] + spec[..., None]) * (li * lit[..., None])
    direct = shaded + rim
    m = hit[..., None]
    bg = jnp.broadcast_to(jnp.asarray(background, x.dtype), direct.shape)
    split = {}
    if split_direct:   # shadows = opacity: the smoke's shadow scales `shaded` (MODEL.md 8.4)
        direct = rim
        split = dict(direct=jnp.where(m, shaded, 0.0), opacity=jnp.zeros(hit.shape, x.dtype))
    return MeshLayer(
        base=jnp.where(m, direct, bg),
        albedo=jnp.where(m, rho, 0.0),
        scao_x=jnp.where(hit, jnp.sum(mesh["scao_x"][f] * frags.bary, -1), 0.0),
        depth=frags.depth,
        shadow=jnp.where(hit, s, 1.0),
        **split,
    )


def mesh_color(layer: MeshLayer, scao_ambient, scao_gain, scao_ridge, density=None) -> Image:
    """C_mesh = base + rho * k_a * ao(x; k_c, k_r): the part of the mesh that the fit moves;
    with the smoke's opacity (MODEL.md 8.4) base + direct exp(-density O) + the same."""
    ao = ambient_occlusion(layer.scao_x, scao_gain, scao_ridge)
    base = layer.base
    if layer.opacity is not None:
        base = base + layer.direct * jnp.exp(-density * layer.opacity)[..., None]
    return base + layer.albedo * (scao_ambient * ao)[..., None]
