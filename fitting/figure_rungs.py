"""docs/rungs.png: the default scene on three rungs of the model ladder, side by side.

    python fitting/figure_rungs.py [--size 256] [--out docs/rungs.png]

The thesis's additive smoke; smoke that absorbs and shadows itself (blend = "over",
shadows = "opacity", inverse-square falloff, the one-sided soft weight) at the scene's
density; the same at 4x density, where the smoke's shadow darkens the wall and the floor.
Each frame goes through the scene's colour pipeline (exposure, tone map, sRGB).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
ABSORB = ['smoke.blend="over"', 'smoke.shadows="opacity"', 'light.falloff="inverse_square"',
          'render.soft_weight="one_sided"', "params.lit_gain=0.45"]
PANELS = (
    ("additive (the thesis)", []),
    ("over + opacity shadows", ABSORB),
    ("over + opacity shadows, 4x density", ABSORB + ["params.density=0.14"]),
)


def main(argv=None) -> int:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jsmoke._color import display
    from jsmoke._params import Params
    from jsmoke._prepare import prepare
    from jsmoke._render import render_params
    from jsmoke._scene import load_scene

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--out", default=str(ROOT / "docs" / "rungs.png"))
    args = ap.parse_args(argv)
    size = [f"render.width={args.size}", f"render.height={args.size}"]
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4 * len(PANELS), 4.2), dpi=100)
    for ax, (title, sets) in zip(axes, PANELS):
        scene = load_scene(ROOT / "data/scenes/default.toml", size + sets)
        img = render_params(prepare(scene), Params.from_scene(scene).as_dict())[0]
        ax.imshow(np.clip(display(img, scene.color()), 0, 1))
        ax.set_title(title, fontsize=10)
        ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
