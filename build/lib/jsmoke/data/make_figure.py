"""Make data/meshes/figure.ply: the occluder of the default scene.

A standing figure between the light and the smoke (after the thesis's figures 5.2.b-d): an
icosphere stretched to a body, with a head, shoulders and folds carved by radial waves, so
that SCAO has valleys (concave) and ridges (convex) to show. Deterministic; run it again to
regenerate the committed file:

    python data/make_figure.py
"""

from pathlib import Path

import numpy as np
import trimesh


def figure(subdivisions: int = 4) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = np.asarray(m.vertices, np.float64)
    y = v[:, 1]
    # a body profile along y: narrow neck at y=0.55, head above, widening to shoulders
    neck = 1.0 - 0.55 * np.exp(-((y - 0.55) / 0.12) ** 2)
    head = np.where(y > 0.55, 0.75, 1.0)
    shoulders = 1.0 + 0.25 * np.exp(-((y - 0.35) / 0.15) ** 2)
    radial = neck * head * shoulders
    # folds: grooves around the body and down its length (concave), ridges between them
    ang = np.arctan2(v[:, 2], v[:, 0])
    folds = 1.0 + 0.07 * np.sin(7.0 * ang) * np.clip(0.55 - y, 0.0, 1.0) \
        + 0.05 * np.cos(9.0 * np.pi * y) * (y < 0.5)
    r = radial * folds
    out = np.stack([v[:, 0] * r * 0.32, (y + 1.0) * 0.9, v[:, 2] * r * 0.22], 1)
    return trimesh.Trimesh(out, m.faces, process=True)


if __name__ == "__main__":
    path = Path(__file__).resolve().parent / "meshes" / "figure.ply"
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = figure()
    mesh.export(path, encoding="ascii")
    print(f"wrote {path}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, "
          f"bounds {mesh.bounds.round(3).tolist()}")
