"""Where the cached forward frame's time goes: fragment values, run sums, scatter.

    python fitting/profile_forward.py --size 512 --particles 65536

Times (medians after warm-up, block_until_ready) each piece of `_fragcache.lit_sum` on its
own, against a plain read of the cache (the memory floor of this design).
"""

import argparse
import json

import jax
import jax.numpy as jnp

from jsmoke import _fragcache as FC
from jsmoke._bench import median_seconds, scene_for
from jsmoke._render import Params, prepare


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--particles", type=int, default=65536)
    ap.add_argument("--repeats", type=int, default=20)
    a = ap.parse_args()
    scene = scene_for((), particles=a.particles, size=a.size, shadow_map=512, bound_scale=1.0,
                      shadow_mode="pixel", scao_mode="flat")
    prep = prepare(scene)
    fr, cfg = prep.frame(0), prep.cfg
    assert cfg.cached, "the fragment cache did not fit its budget"
    c, lo = fr.smoke.cache, fr.smoke.lit_outside
    s = Params.from_scene(scene).softness
    w, h = cfg.width, cfg.height
    hw = w * h
    val = jax.jit(lambda c, s: FC._fragment_values(c, s)[0])(c, s)
    runs = jax.jit(FC._run_sums, static_argnums=2)
    pieces = {
        "read cache (sum of weight and margin)": (jax.jit(
            lambda c: jnp.sum(c.weight) + jnp.sum(c.margin)), (c,)),
        "fragment values (4 sigmoids)": (jax.jit(
            lambda c, s: jnp.sum(FC._fragment_values(c, s)[0])), (c, s)),
        "run sums": (lambda v, i: runs(v, i, hw), (val, c.index)),
        "plain scatter (sorted)": (jax.jit(lambda v, i: jnp.zeros(hw).at[i].add(
            v, mode="drop", indices_are_sorted=True)), (val, c.index)),
        "scatter with run sums": (jax.jit(lambda v, i: FC._scatter(v, i, w, h)),
                                  (val, c.index)),
        "lit_sum (whole)": (jax.jit(lambda s, c, lo: FC.lit_sum(c, lo, s, w, h)), (s, c, lo)),
    }
    out = {"device": jax.devices()[0].device_kind, "live_fragments": int(c.index.shape[0]),
           "cache_gb": sum(x.nbytes for x in jax.tree.leaves(c)) / 1e9}
    for name, (fn, args) in pieces.items():
        out[name + " ms"] = 1e3 * median_seconds(lambda: fn(*args), a.repeats)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
