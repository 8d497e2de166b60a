"""How much of the tile splat's work meets a particle's disc: for one frame of the frame
loop's scene at a size (`benchmarks/loop.py`'s rows), the (tile, particle) pairs of the
particles' boxes (each particle's box of pixel centres cut into 8 x 8 tiles), the share of
their fragments whose kernel is > 0, the shares of pairs whose disc misses the whole tile,
or an 8 x 4 or 8 x 2 part of it (what a skip at that grain could leave out), and the pairs
the binning keeps (it leaves out the first of those, `_tile_splat._disc_meets_tile`).

    python benchmarks/tile_fill.py [--size 512:64]

NumPy over the pairs of prepare's frame 0, on whatever device JAX has (a CPU does it in
under a minute).
"""

from __future__ import annotations

import argparse

import numpy as np

from jsmoke import _bench_frames as BF
from jsmoke._raster import sorted_box_pairs


def fill(size: str) -> dict:
    from jsmoke import _tile_splat as TS
    from jsmoke._prepare import prepare
    from jsmoke._scene import load_scene
    w, k = BF.parse_size(size)
    scene = load_scene(BF.ORBIT, BF.loop_settings(w, k))
    fr = prepare(scene, frames=1).frame(0)
    sm, v = fr.smoke, fr.view
    budget = TS.measure([(v, sm.pos, sm.radius, sm.fade)], w, w)
    b = TS.binned(v, w, w, budget, sm.pos, sm.radius, sm.fade)
    x, y, z, r = (np.asarray(a, np.float64) for a in (b.x, b.y, b.z, b.radius))
    t = budget.tile
    ntx = -(-w // t)
    kept = int(np.sum((np.asarray(b.item_tile) < ntx * ntx)[:, None]
                      & (np.asarray(b.cand) < sm.pos.shape[0])))
    # the pairs of the particles' whole boxes, before the binning's corner-tile cut
    # (`_tile_splat._disc_meets_tile`), which leaves out the pairs whose disc misses the tile
    _, boxes = TS._boxes(v, w, w, sm.pos, sm.radius, sm.fade, t)
    key, part = (np.asarray(a) for a in sorted_box_pairs(*boxes, ntx, ntx, budget.pairs))
    on = key < ntx * ntx
    tiles, c = key[on], part[on]
    lane = np.arange(t * t)
    px = (tiles % ntx)[:, None] * t + lane % t
    py = (tiles // ntx)[:, None] * t + lane // t
    # the kernel's q, as `_tile_splat.tile_sums` forms it: (z s - x) / r on the pixel's ray
    sx = ((px + 0.5) / w * 2 - 1) * float(v.tan_half_fov * v.aspect)
    sy = (1 - (py + 0.5) / w * 2) * float(v.tan_half_fov)
    qx = (z[c][:, None] * sx - x[c][:, None]) / r[c][:, None]
    qy = (z[c][:, None] * sy - y[c][:, None]) / r[c][:, None]
    inside = qx * qx + qy * qy < 1.0
    return {"size": w, "particles": int(scene.smoke.count), "pairs": int(len(c)),
            "pairs_kept": kept,
            "fragments_in_disc": float(inside.mean()),
            "pairs_missing_tile": float(1.0 - inside.any(1).mean()),
            "halves_missing": float(1.0 - inside.reshape(-1, 2, t * t // 2).any(2).mean()),
            "quarters_missing": float(1.0 - inside.reshape(-1, 4, t * t // 4).any(2).mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="512:64")
    f = fill(ap.parse_args(argv).size)
    print(f"{f['size']}², {f['particles']:,} particles: {f['pairs']:,} (tile, particle) pairs "
          f"in the boxes; fragments in the disc {100 * f['fragments_in_disc']:.1f}%; pairs "
          f"whose disc misses the tile {100 * f['pairs_missing_tile']:.1f}%, an 8 x 4 half "
          f"{100 * f['halves_missing']:.1f}%, an 8 x 2 quarter {100 * f['quarters_missing']:.1f}%;"
          f" pairs the binning keeps {f['pairs_kept']:,}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
