"""Render the committed physically based references in data/references/ (Mitsuba 3).

    pip install -e '.[mitsuba]'     # and the system's libLLVM, e.g. apt-get install libllvm19
    python fitting/make_references.py [--spp 1024] [--only NAME]

Each reference is `jsmoke reference` with the settings below; it writes NAME.npy (the
target), NAME.noise.npy (its per-pixel standard error) and NAME.json (spp, seed, seconds,
noise RMS, what the export could not match), and NAME_plate.* the same view without smoke
(density 0) at PLATE_FACTOR x the samples (no medium to track: cheap), the clean plate for
`jsmoke fit --plate`. Tests and the README read these files, so they need no Mitsuba.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "data" / "references"
SMALL = ["render.width=128", "render.height=128"]
PLATE_FACTOR = 4
#: dense smoke lit through a gap scatters many times: 1024 spp left a noise RMS of 0.050
#: (0.11 on smoke pixels), 4096 spp gives 0.015
SPP = {"shadow_wall": 4096}
#: the longest path (jsmoke reference --max-depth) where it is not the default 16: the
#: single-scattering reference, whose plate must be lit the same way
MAX_DEPTH = {"default_64_single": 2, "default_64_single_plate": 2}

#: name -> (scene, --set overrides, frames, plate: the clean plate's name); SPP below
#: overrides --spp for a reference that needs more samples
REFERENCES = {
    # the default scene at its density, and at 4x (dense smoke that shadows itself); one
    # plate serves both (without smoke they are the same image)
    "default_128": ("default.toml", SMALL, 1, "default_128_plate"),
    "default_128_x4": ("default.toml", SMALL + ["params.density=0.14"], 1, "default_128_plate"),
    # a box's shadow falls through dense smoke onto a wall (diffuse only, one ambient level)
    "shadow_wall": ("shadow_wall.toml", [], 1, "shadow_wall_plate"),
    # the thesis's orbiting light, two frames a second apart
    "orbit_128": ("orbit.toml", SMALL + ["render.steps_per_frame=30"], 2, "orbit_128_plate"),
    # the point light alone, scattered once (no environment, max depth 2): the light path
    # that jsmoke's over + opacity + falloff rung models exactly, so a fit must recover the
    # medium's density and a lit gain of 1/4 (isotropic phase)
    "default_64_single": ("default.toml", ["render.width=64", "render.height=64",
                                           "params.scao_ambient=0"], 1,
                          "default_64_single_plate"),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", type=int, default=1024)
    ap.add_argument("--only", action="append", default=None, choices=sorted(REFERENCES))
    ap.add_argument("--missing", action="store_true", help="render only files not there yet")
    args = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    for name in args.only or REFERENCES:
        scene, sets, frames, plate = REFERENCES[name]
        spp_ref = SPP.get(name, args.spp) if args.spp == 1024 else args.spp
        for out, spp, extra in ((name, spp_ref, []),
                                (plate, PLATE_FACTOR * args.spp, ["params.density=0"])):
            if (args.missing or out == plate) and (OUT / f"{out}.npy").exists():
                continue
            cmd = [sys.executable, "-m", "jsmoke", "reference",
                   str(ROOT / "data" / "scenes" / scene), "-o", str(OUT / f"{out}.npy"),
                   "--spp", str(spp), "--frames", str(frames), "-q"]
            if out in MAX_DEPTH:
                cmd += ["--max-depth", str(MAX_DEPTH[out])]
            for s in sets + extra:
                cmd += ["--set", s]
            print(" ".join(cmd[2:]), flush=True)
            subprocess.run(cmd, check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
