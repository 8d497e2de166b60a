"""Time the reference back end pass by pass: `python -m jsmoke.gl [scene.toml] [--set
section.key=value ...] [--repeat N]`. Prints the first call (which includes the driver's
shader compilation at first draw) apart from the median of the repeats after it."""

from __future__ import annotations

import argparse
import statistics

from .._mesh import load_meshes
from .._scene import load_scene
from ._renderer import GLRenderer


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m jsmoke.gl", description=__doc__)
    ap.add_argument("scene", nargs="?", help="scene file (default: the bundled scene)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scene key, e.g. render.width=128")
    ap.add_argument("--repeat", type=int, default=10)
    args = ap.parse_args(argv)
    scene = load_scene(args.scene, args.set)
    mesh = load_meshes(scene.meshes, scene.render.scao_mode, scene.path) if scene.meshes \
        else None
    with GLRenderer() as gl:
        first = gl.render_scene(scene, mesh=mesh).seconds
        runs = [gl.render_scene(scene, mesh=mesh).seconds for _ in range(max(args.repeat, 1))]
        r = scene.render
        n = scene.smoke.count if scene.smoke else 0
        print(f"{gl.info}\n{scene.path}: {r.width}x{r.height}, {n} particles, shadow map "
              f"{scene.light.shadow_map_size}^2, {r.frames} frame(s), "
              f"{mesh.num_faces if mesh else 0} faces")
        print(f"{'pass':10s} {'first ms':>9s} {'median ms':>10s}")
        for key in first:
            if key == "load":
                continue
            med = statistics.median(s[key] for s in runs)
            print(f"{key:10s} {1e3 * first[key]:9.2f} {1e3 * med:10.2f}")


if __name__ == "__main__":
    main()
