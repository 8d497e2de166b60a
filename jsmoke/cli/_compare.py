"""`jsmoke compare`: both back ends on one scene, buffer by buffer."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ._common import add_scene_args, load


def add_parser(sub):
    c = sub.add_parser("compare", help="render both back ends and compare buffer by buffer")
    add_scene_args(c)
    c.add_argument("--diff", default="jsmoke-diff.png",
                   help="diff image GL | JAX | 10 x |difference| (default jsmoke-diff.png)")
    c.set_defaults(func=cmd_compare)
    return c


def cmd_compare(args) -> int:
    from .._compare import compare, format_table, jax_buffers
    from .._io import check_writable, write_frames
    from .._params import Params
    from .._prepare import prepare
    from ..gl import GLRenderer

    scene, frames = load(args)
    diff = Path(args.diff)
    check_writable(diff, 1)
    params = Params.from_scene(scene)
    t0 = time.perf_counter()
    prep = prepare(scene, frames=frames)
    tp = time.perf_counter()
    jx = jax_buffers(scene, prep, params)
    t1 = time.perf_counter()
    with GLRenderer() as gl:
        res = gl.render_scene(scene, params, frames=frames, mesh=prep.mesh)
    t2 = time.perf_counter()
    rows = compare(res, jx)
    r = scene.render
    print(f"{scene.path}: {frames} frame(s) x {len(scene.cameras)} camera(s) at "
          f"{r.width}x{r.height}, {scene.smoke.count if scene.smoke else 0} particles; "
          f"JAX prepare {tp - t0:.1f} s, buffers {t1 - tp:.1f} s (compiles included), "
          f"GL {t2 - t1:.1f} s")
    print(format_table(rows))
    # the diff image: GL | JAX | 10 x |GL - JAX| of the first frame
    a, b = res.frames[0], jx["frames"][0]
    write_frames(diff, np.concatenate([a, b, 10.0 * np.abs(a - b)], axis=1),
                 color=scene.color())
    print(f"wrote {diff} (GL | JAX | 10 x |difference|, frame 0)")
    return 0 if all(row.ok for row in rows) else 1
