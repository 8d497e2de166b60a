"""Time the JAX forward frame and forward + Jacobian columns on the default scene.

    python fitting/bench_forward.py --size 512 --particles 65536 [--repeats 20]

Prints compile time apart from steady-state time (median over repeats, after warm-up and
block_until_ready). The particle count is reached by raising [smoke] per_slot.
"""

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import jsmoke
from jsmoke._bench import median_seconds
from jsmoke._render import Params, render


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--particles", type=int, default=16384)
    ap.add_argument("--shadow-map", type=int, default=512)
    ap.add_argument("--shadow-mode", default="pixel")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--set", dest="extra", action="append", default=[])
    a = ap.parse_args()
    base = jsmoke.load_scene()
    slots = base.smoke.grid[0] * base.smoke.grid[1]
    per_slot = max(1, a.particles // slots)
    bound = int(np.ceil(base.render.splat_bound * a.size / base.render.height))
    scene = jsmoke.load_scene(None, [f"render.width={a.size}", f"render.height={a.size}",
                                     f"smoke.per_slot={per_slot}", f"render.splat_bound={bound}",
                                     f"light.shadow_map_size={a.shadow_map}",
                                     f"render.shadow_mode={a.shadow_mode}"] + a.extra)
    t0 = time.perf_counter()
    prep = jsmoke.prepare(scene)
    jax.block_until_ready(prep.frames)
    t_prep = time.perf_counter() - t0
    fr, cfg = prep.frame(0), prep.cfg
    p = Params.from_scene(scene)
    fwd = jax.jit(render, static_argnames=("cfg",))
    t0 = time.perf_counter()
    fwd_c = fwd.lower(p, fr, cfg).compile()
    t_cfwd = time.perf_counter() - t0
    t_fwd = median_seconds(lambda: fwd_c(p, fr), a.repeats + 2)

    names = jsmoke.PARAM_NAMES[:5]

    def jac(vec, fr):
        def f(v):
            return render(p._replace(**dict(zip(names, v))), fr, cfg)

        return jax.jacfwd(f)(vec)

    vec = jnp.stack([getattr(p, k) for k in names])
    jj = jax.jit(jac)
    t0 = time.perf_counter()
    jj_c = jj.lower(vec, fr).compile()
    t_cjac = time.perf_counter() - t0
    t_jac = median_seconds(lambda: jj_c(vec, fr), a.repeats + 2)
    out = dict(device=str(jax.devices()[0].device_kind), size=a.size,
               particles=scene.smoke.count, buckets=cfg.buckets, prepare_s=t_prep,
               compile_forward_s=t_cfwd, forward_ms=1e3 * t_fwd, compile_jac_s=t_cjac,
               forward_jac5_ms=1e3 * t_jac)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
