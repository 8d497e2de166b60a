"""A clean plate: the scene without smoke, as an image, in place of the model's mesh layer.

Calibrating smoke against an image of something real (a photograph, an offline render)
mixes the smoke's error with the meshes' (true ambient occlusion against SCAO, interreflected
light, specular models). With a plate, an image of the same view without the smoke (for a
reference, `jsmoke reference --set params.density=0`), the frame is the model's smoke over the
plate: additive, plate + smoke; over, smoke + T * plate. The meshes still cast their shadow
and bound the soft particles (their depth stays); only their colour is the plate's, so the
mesh parameters have no effect and are not fitted. With opacity shadow maps the smoke's
shadow on the meshes is the model's: the plate less the model's direct light times 1 - S.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._frame import Prepared


class PlateError(ValueError):
    """A plate that cannot be used; one line."""


#: The parameters a plate makes inert (they shade the mesh, whose colour it replaces).
MESH_PARAMS = ("scao_ambient", "scao_gain", "scao_ridge")


def with_plate(prepared: Prepared, plate) -> Prepared:
    """`prepared` with each item's mesh colour replaced by plate [K, H, W, 3] (linear RGB):
    the mesh layer's base := plate, its albedo := 0 (so the ambient term adds nothing)."""
    from dataclasses import replace
    p = np.asarray(plate, np.float32)
    cfg = prepared.cfg
    want = (prepared.count, cfg.height, cfg.width, 3)
    if p.shape == want[1:]:
        p = np.broadcast_to(p, want)
    if p.shape != want:
        raise PlateError(f"plate: expected shape {want[1:]} or {want}, got {tuple(p.shape)}")
    if not np.all(np.isfinite(p)) or p.min() < -1e-3:
        raise PlateError("plate: values must be finite linear RGB >= 0")
    if not cfg.has_mesh:
        raise PlateError("plate: the scene has no mesh; the background is the plate's only "
                         "content, set render.background instead")
    mesh = prepared.frames.mesh
    base = jnp.asarray(p)
    if getattr(mesh, "direct", None) is not None:
        # opacity shadow maps: the smoke's shadow darkens the mesh's direct light, which the
        # plate holds unshadowed: the frame's mesh is plate - direct (1 - S), with the
        # model's direct term (mesh_color adds direct S to the base)
        base = base - mesh.direct
    layer = mesh._replace(base=base, albedo=jnp.zeros_like(mesh.albedo))
    return replace(prepared, frames=prepared.frames._replace(mesh=layer))
