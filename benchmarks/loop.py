"""The device frame loop, end to end: setup, the first frame (compile included), then the
steady frame time, against the prepared path (prepare all frames, then render each).

    python benchmarks/loop.py [--sizes 256:16 512:64 1024:256] [--frames 24] [--out DIR]
                              [--set KEY=VALUE ...] [--layout KEY=VALUE ...]
                              [--no-prepared] [--no-gl]

The same rows as `jsmoke bench --loop SIZES` (`jsmoke/_bench_frames.py`, where they are
made). A size is WIDTH:K, K thousand particles (the orbit scene's emitter grid grown to hold
them); the light orbits, so every frame draws its shadow map. Medians over the frames after
the first, each timed to `block_until_ready`; the GL back end's frame on the same machine
beside them. `--layout uncached_splat=patches` (any field of `jsmoke._frame.Layout`) runs the
loop in another execution layout than this device's; `--no-prepared` and `--no-gl` leave
those columns out. Prints a markdown table and writes loop.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

from jsmoke import _bench_frames as BF


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["256:16", "512:64", "1024:256"])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--out", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a scene override for every size, e.g. smoke.shadows=opacity")
    ap.add_argument("--layout", action="append", default=[], metavar="KEY=VALUE",
                    help="an execution-layout field for the loop, e.g. uncached_splat=patches")
    ap.add_argument("--no-prepared", action="store_true", help="leave prepare + render out")
    ap.add_argument("--no-gl", action="store_true", help="leave the GL frame out")
    args = ap.parse_args(argv)
    from jsmoke._frame import resolve_layout
    layout = BF.layout_with(args.layout)
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    print((layout or resolve_layout()).describe())
    print(BF.LOOP_HEADER)
    rows = []
    for s in args.sizes:
        w, k = BF.parse_size(s)
        rows.append(BF.loop_row(w, k, args.frames, args.set, with_gl=not args.no_gl,
                                layout=layout, with_prepared=not args.no_prepared))
        print(BF.loop_line(rows[-1]), flush=True)
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "loop.json").write_text(json.dumps(
            {"device": str(dev.device_kind), "sets": args.set, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
