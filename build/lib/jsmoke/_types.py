"""Array aliases used in signatures: shapes, units and channel meanings.

Conventions (see docs/MODEL.md, section 1):
- world is right-handed, y up, lengths in scene units;
- images are (H, W, 3) linear RGB, row 0 the top row, pixel (i, j) sampled at its centre;
- a shadow map is (S, S) linear light depth in scene units, row 0 at t = 0 (GL texture
  order: bottom row first), `far` where nothing was hit;
- a view depth is the distance along the camera's viewing axis (positive in front).
"""

from jaxtyping import Array, Bool, Float, Int

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]
RGB = Float[Array, "3"]
Image = Float[Array, "H W 3"]
Frames = Float[Array, "F H W 3"]
DepthImage = Float[Array, "H W"]
ShadowMap = Float[Array, "S S"]
Mask = Bool[Array, "H W"]
Positions = Float[Array, "N 3"]
Velocities = Float[Array, "N 3"]
PerParticle = Float[Array, "N"]
Noise = Float[Array, "N 3"]
Triangles = Float[Array, "F 3 3"]
CornerNormals = Float[Array, "F 3 3"]
FaceIndex = Int[Array, "H W"]
Barycentric = Float[Array, "H W 3"]

__all__ = [
    "Scalar", "Vec3", "RGB", "Image", "Frames", "DepthImage", "ShadowMap", "Mask",
    "Positions", "Velocities", "PerParticle", "Noise", "Triangles", "CornerNormals",
    "FaceIndex", "Barycentric",
]
