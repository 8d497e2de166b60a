"""Uniform against deep opacity shadow maps (MODEL.md 8.4): the error each leaves against a
high-quality reference of the same rung, by layer count, on the bundled scenes.

    python benchmarks/deep_opacity.py [--size 128] [--layers 2 4 8] [--out docs/deep_opacity.json]

Each scene is rendered (JAX path, frame 0) with `blend = "over"`, `shadows = "opacity"` at
K layers of `opacity_map_size` texels, uniform and deep, and compared with the same scene at
32 layers of 512 texels (uniform and deep: the two references agree to the figure given, so
either is the converged opacity). Columns: the RMSE of the frame and of the smoke layer
against the reference, the layer spacing Delta, and the opacity stage's time (the maps for
one frame, after a first call that compiles them; median of 5).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

SCENES = {
    # the default scene at 4x its density (0.035): its smoke's own shadow shows
    "default, 4x": ("data/scenes/default.toml", ["params.density=0.14"]),
    "shadow_wall": ("data/scenes/shadow_wall.toml", []),
}
BASE = ["smoke.blend=over", "smoke.shadows=opacity"]


def render_case(path: str, overrides: list[str], size: int):
    import jsmoke
    from jsmoke import _opacity
    from jsmoke._params import Params
    from jsmoke._render import render_jit, smoke_layer
    scene = jsmoke.load_scene(ROOT / path, overrides + [f"render.width={size}",
                                                        f"render.height={size}"])
    prep = jsmoke.prepare(scene)
    p = Params.from_scene(scene)
    fr = prep.frame(0)
    frame = np.asarray(render_jit(p, fr, prep.cfg))
    smoke = np.asarray(smoke_layer(p, fr, prep.cfg))
    return scene, prep, frame, smoke, float(fr.opacity.step), _opacity


def stage_ms(scene, prep, _opacity) -> float:
    """The opacity maps of frame 0, warm: median of 5 (blocked until ready)."""
    from jsmoke._prepare import light_view, simulate_smoke
    smoke = simulate_smoke(scene, 1)
    lv = [light_view(scene, prep.light_positions[0])]

    def once():
        _opacity.opacity_maps(scene, smoke, lv, prep.cfg)[0][0].layers.block_until_ready()
    once()
    times = []
    for _ in range(5):
        t = time.perf_counter()
        once()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def rmse(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - b) ** 2)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--layers", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--map-size", type=int, default=128)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    rows = []
    print("| scene | K | maps | frame RMSE | smoke RMSE | Delta | opacity maps (ms) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, (path, ov) in SCENES.items():
        hq = {}
        for kind in ("uniform", "deep"):
            _, _, frame, smoke, _, _ = render_case(path, ov + BASE + [
                f"smoke.opacity_maps={kind}", "smoke.opacity_layers=32",
                "smoke.opacity_map_size=512"], args.size)
            hq[kind] = (frame, smoke)
        ref_frame, ref_smoke = hq["uniform"]
        agree = rmse(hq["deep"][0], ref_frame)
        print(f"| {name} | 32 (512 texels) | deep vs uniform | {agree:.2e} | "
              f"{rmse(hq['deep'][1], ref_smoke):.2e} | | |")
        rows.append(dict(scene=name, layers=32, maps="reference agreement", frame_rmse=agree))
        for k in args.layers:
            for kind in ("uniform", "deep"):
                scene, prep, frame, smoke, step, op = render_case(path, ov + BASE + [
                    f"smoke.opacity_maps={kind}", f"smoke.opacity_layers={k}",
                    f"smoke.opacity_map_size={args.map_size}"], args.size)
                ms = stage_ms(scene, prep, op)
                row = dict(scene=name, layers=k, maps=kind, frame_rmse=rmse(frame, ref_frame),
                           smoke_rmse=rmse(smoke, ref_smoke), step=step, stage_ms=ms)
                rows.append(row)
                print(f"| {name} | {k} | {kind} | {row['frame_rmse']:.2e} | "
                      f"{row['smoke_rmse']:.2e} | {step:.3f} | {ms:.1f} |", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(dict(size=args.size, map_size=args.map_size,
                                                  rows=rows), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
