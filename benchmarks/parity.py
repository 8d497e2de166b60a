"""The parity the two back ends reach, buffer by buffer, at several bars: what the named
bars in jsmoke/_compare.py are set against (each a margin below what this prints).

    python benchmarks/parity.py          # test_gl.py's scenes and `jsmoke compare`'s
    python benchmarks/parity.py --scenes default_256 box_sphere

Scenes: `default` is the default scene at tests/test_gl.py's SMALL settings (64 px),
`default_256` the default scene as `jsmoke compare` renders it (256 px, 1152 particles),
and the three parity scenes under tests/scenes/. For each buffer it prints the worst value
over the scene's frames and views: particles max |GL - JAX|; shadow map and mesh depth the
share of texels / pixels within 1e-3 .. 1e-6 relative (and how many are not within 1e-4);
images PSNR (peak 1), the share of pixels within 2/255, 1/255, 1e-3 and 1e-4 (largest
channel) and the max abs difference. Needs an OpenGL 3.3 context (EGL).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from jsmoke import load_scene
from jsmoke._compare import jax_buffers, psnr, within, within_rel
from jsmoke._params import Params
from jsmoke._prepare import prepare
from jsmoke.gl import GLRenderer

ROOT = Path(__file__).resolve().parent.parent
SMALL = ["render.width=64", "render.height=64", "smoke.per_slot=16", "light.shadow_map_size=64"]
SCENES = {
    "default": (None, SMALL),
    "default_256": (None, []),
    "smoke_only": (ROOT / "tests/scenes/gl_smoke_only.toml", []),
    "box_sphere": (ROOT / "tests/scenes/gl_box_sphere.toml", []),
    "orbit_torus": (ROOT / "tests/scenes/gl_orbit_torus.toml", []),
}
DEPTH_RTOLS = (1e-3, 1e-4, 1e-5, 1e-6)
IMAGE_ATOLS = (2 / 255, 1 / 255, 1e-3, 1e-4)


def measure(gl, name):
    path, overrides = SCENES[name]
    scene = load_scene(path, overrides)
    prep = prepare(scene)
    params = Params.from_scene(scene)
    res = gl.render_scene(scene, params, mesh=prep.mesh)
    jx = jax_buffers(scene, prep, params)
    rows = {}
    if res.particles is not None:
        d = np.abs(res.particles.astype(np.float64) - jx["particles"])
        rows["particles"] = dict(max_abs=float(d.max()))
    for buf, a, b in (("shadow map", res.shadow_maps, jx.get("shadow")),
                      ("mesh depth", res.depth if "depth" in jx else None, jx.get("depth"))):
        if a is None or b is None:
            continue
        shares = {r: min(within_rel(x, y, r) for x, y in zip(a, b)) for r in DEPTH_RTOLS}
        off = max(int(np.sum(np.abs(x.astype(np.float64) - y) > 1e-4 * np.abs(y)))
                  for x, y in zip(a, b))
        rows[buf] = dict(shares=shares, off_1e4=off, size=a[0].size)
    for buf, a, b in (("mesh shading", res.mesh, jx.get("mesh")),
                      ("smoke layer", res.smoke, jx.get("smoke")),
                      ("final frame", res.frames, jx.get("frames"))):
        if a is None or b is None:
            continue
        rows[buf] = dict(
            psnr=min(psnr(x, y) for x, y in zip(a, b)),
            shares={t: min(within(x, y, t) for x, y in zip(a, b)) for t in IMAGE_ATOLS},
            max_abs=float(max(np.abs(x.astype(np.float64) - y).max() for x, y in zip(a, b))),
            size=a[0].shape[0] * a[0].shape[1])
    return scene, rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    args = ap.parse_args(argv)
    with GLRenderer() as gl:
        print(f"GL: {gl.info}")
        for name in args.scenes:
            scene, rows = measure(gl, name)
            r = scene.render
            print(f"\n== {name}: {r.width}x{r.height}, "
                  f"{scene.smoke.count if scene.smoke else 0} particles, "
                  f"{r.frames} frame(s) x {len(scene.cameras)} view(s)")
            for buf, m in rows.items():
                if buf == "particles":
                    print(f"  {buf:<13} max abs {m['max_abs']:.3g}")
                elif "psnr" in m:
                    sh = "  ".join(f"<={t:.3g}: {100 * s:.3f}%" for t, s in m["shares"].items())
                    print(f"  {buf:<13} PSNR {m['psnr']:.2f} dB  max abs {m['max_abs']:.3g}  "
                          f"{sh}  ({m['size']} px)")
                else:
                    sh = "  ".join(f"{r:g}: {100 * s:.4f}%" for r, s in m["shares"].items())
                    print(f"  {buf:<13} within rel {sh}  (off at 1e-4: {m['off_1e4']} of "
                          f"{m['size']})")


if __name__ == "__main__":
    main()
