"""Time one setting of the default scene: JAX forward frame and forward + Jacobian columns.

    python benchmarks/bench_forward.py --size 512 --particles 65536 [--repeats 20] [--set k=v]

A one-setting cut of `jsmoke bench` (jsmoke/_bench.py), without GL: prints the row as JSON
(compile time apart from steady-state medians after warm-up and block_until_ready).
"""

import argparse
import json
from dataclasses import asdict

from jsmoke._bench import bench_one, scene_for


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--particles", type=int, default=16384)
    ap.add_argument("--shadow-map", type=int, default=512)
    ap.add_argument("--shadow-mode", default="pixel")
    ap.add_argument("--scao-mode", default="flat")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--set", dest="extra", action="append", default=[])
    a = ap.parse_args()
    scene = scene_for(a.extra, particles=a.particles, size=a.size, shadow_map=a.shadow_map,
                      bound_scale=1.0, shadow_mode=a.shadow_mode, scao_mode=a.scao_mode)
    print(json.dumps(asdict(bench_one(scene, "base", "base", a.repeats))))


if __name__ == "__main__":
    main()
