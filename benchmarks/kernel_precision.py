"""How far the tile-splat kernel's lit sum lies from float64, beside XLA's float32 sums: the
synthetic scene of `tests/test_tile_splat.py::test_kernel_lit_side_at_the_lights_edges` (a
light inside the smoke, a far camera, a 16^2 map of random depths), one-sided pixel mode,
with the map alone and with the falloff too.

    python benchmarks/kernel_precision.py [--exact]

Prints, for `tile_sums` in float32 and the kernel (compiled on a GPU, Pallas's interpreter
elsewhere), the largest error against `tile_sums` in float64 over the frame's largest lit
sum, and the largest relative error (relative to a pixel's value, or to a tenth of the
largest where less); and for the kernel the test's own measure against `tile_sums` in
float32, max |kernel - tile_sums| / (1e-5 max + rtol |tile_sums|) at rtol 1e-5 and 2e-4
(over every pixel: the test sets apart those on the light frustum's walls; <= 1 passes).
--exact compiles the kernel with plain divisions and floors in place of its
single-instruction reciprocal and floor.
"""

from __future__ import annotations

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jsmoke import _tile_splat as TS  # noqa: E402
from jsmoke import _tile_splat_gpu as K  # noqa: E402
from jsmoke._camera import make_view  # noqa: E402
from jsmoke._falloff import LightFactor, lit_and_falloff  # noqa: E402


def sums(dt, falloff: bool, kernel: bool):
    """The lit sum [H, W] of the test's scene in dtype dt, by the kernel or by tile_sums."""
    rng = np.random.default_rng(3)
    w, h, n, m = 44, 36, 16, 300
    c = lambda a: jnp.asarray(a, dt)
    floats = lambda v: jax.tree.map(lambda a: c(a) if jnp.issubdtype(a.dtype, jnp.floating)
                                    else a, v)
    view = floats(make_view((0.0, 0.5, 20.0), (0.0, 0.3, 0.0), (0.0, 1.0, 0.0), 6.0, w / h,
                            0.1, 100.0))
    light = floats(make_view((0.3, 0.9, 0.2), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 40.0, 1.0,
                             0.1, 1.6))
    pos, radius = c(rng.normal(size=(m, 3)) * 0.6), c(rng.uniform(0.1, 0.4, size=m))
    fade, smap = c(rng.uniform(0.2, 1.0, size=m)), c(rng.uniform(0.2, 1.5, size=(n, n)))
    target = LightFactor(c(np.zeros(3))) if falloff else None
    rest = (pos, radius, fade, c(np.full((h, w), 100.0)), 0.3)
    if kernel:
        budget = TS.measure([(view, pos, radius, fade)], w, h, chunk=64, batch=64)
        out = K.kernel_sums(view, w, h, budget, *rest, light=light, shadow_map=smap, bias=0.02,
                            softness=0.05, one_sided=True, target=target, mode="pixel",
                            with_lit=True, interpret=jax.default_backend() != "gpu")
    else:
        budget = TS.measure([(view, pos, radius, fade)], w, h, batch=64)
        out = TS.tile_sums(view, w, h, budget, *rest, mode="pixel", at_points=lit_and_falloff(
            light, smap, 0.02, 0.05, True, target))
    return np.asarray(out[1], np.float64)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exact", action="store_true")
    args = ap.parse_args(argv)
    if args.exact:
        K._rcp = lambda x, approx: 1.0 / x
        K._floor_int = lambda x, approx: jnp.floor(x).astype(jnp.int32)
    print(f"{jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    for falloff in (False, True):
        truth = sums(jnp.float64, falloff, False)
        scale = np.abs(truth).max()
        x32, kern = sums(jnp.float32, falloff, False), sums(jnp.float32, falloff, True)
        for name, got in (("tile_sums float32", x32),
                          ("kernel" + (" (exact)" if args.exact else ""), kern)):
            e = np.abs(got - truth)
            print(f"{'map + falloff' if falloff else 'map':14s} {name:18s} "
                  f"max error / max lit {e.max() / scale:.2e}, max relative "
                  f"{(e / np.maximum(np.abs(truth), 0.1 * scale)).max():.2e}")
        d, top = np.abs(kern - x32), np.abs(x32).max()
        ratio = lambda rtol: (d / (1e-5 * top + rtol * np.abs(x32))).max()
        print(f"{'':14s} the test's measure, kernel against tile_sums float32: "
              f"{ratio(1e-5):.2f} at rtol 1e-5, {ratio(2e-4):.2f} at rtol 2e-4")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
