"""Both back ends on one scene, buffer by buffer: the numbers `jsmoke compare` prints and the
parity tests assert.

Buffers: particle positions at each frame (scene units), shadow map (linear light depth),
opaque view depth, mesh shading (the opaque pass alone), smoke layer alone, final frame; and
for blend = over the smoke's transmittance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _over
from ._params import Params
from ._prepare import prepare
from ._render import render_jit, smoke_layer_jit
from ._shading import mesh_color

# parity bars: one per buffer kind
PARTICLE_ATOL = 1e-4          # scene units, max abs after the warm-up
DEPTH_RTOL = 1e-3             # relative, per texel / pixel ...
DEPTH_FRACTION = 0.99         # ... for at least this share (edges follow other raster rules)
IMAGE_PSNR_DB = 40.0
IMAGE_ATOL = 2.0 / 255.0      # per pixel, largest channel ...
IMAGE_FRACTION = 0.99         # ... for at least this share


def psnr(a, b) -> float:
    """PSNR in dB with peak 1 (linear RGB); inf when identical."""
    mse = float(np.mean((np.asarray(a, np.float64) - b) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


def within(a, b, atol) -> float:
    """Fraction of pixels whose largest channel error is <= atol."""
    d = np.abs(np.asarray(a, np.float64) - b)
    return float(np.mean((d.max(-1) if d.ndim >= 3 and d.shape[-1] == 3 else d) <= atol))


def within_rel(a, b, rtol) -> float:
    """Fraction of entries within rtol of b, relative."""
    d = np.abs(np.asarray(a, np.float64) - b)
    return float(np.mean(d <= rtol * np.abs(np.asarray(b, np.float64))))


def jax_buffers(scene, prep=None, params: Params | None = None) -> dict:
    """The JAX path's buffers, stacked over the K prepared frames (as the GL result)."""
    prep = prepare(scene) if prep is None else prep
    params = Params.from_scene(scene) if params is None else params
    out = dict(frames=[], smoke=[], mesh=[], depth=[], shadow=[], transmittance=[])
    for k in range(prep.count):
        fr = prep.frame(k)
        out["frames"].append(np.asarray(render_jit(params, fr, prep.cfg)))
        if prep.cfg.has_smoke:
            out["smoke"].append(np.asarray(smoke_layer_jit(params, fr, prep.cfg)))
        if prep.cfg.has_smoke and prep.cfg.blend == "over":
            out["transmittance"].append(np.asarray(_over.transmittance(params, fr)))
        if prep.cfg.has_mesh:
            out["mesh"].append(np.asarray(mesh_color(fr.mesh, params.scao_ambient,
                                                     params.scao_gain, params.scao_ridge)))
            out["depth"].append(np.asarray(fr.mesh.depth))
    if prep.cfg.has_shadow:
        # one map per frame (camera views share it)
        first = [prep.frame_index.index(f) for f in sorted(set(prep.frame_index))]
        out["shadow"] = [np.asarray(prep.frame(k).shadow_map) for k in first]
    out = {k: np.stack(v) for k, v in out.items() if len(v)}
    if prep.cfg.has_smoke:
        # the prepared particles, back in system order (prepare sorts them into footprint
        # classes and pads them), one set per frame
        parts = []
        for f in sorted(set(prep.frame_index)):
            sm = prep.frame(prep.frame_index.index(f)).smoke
            order = np.asarray(sm.order)
            real = order >= 0
            pos = np.empty((int(real.sum()), 3), np.float32)
            pos[order[real]] = np.asarray(sm.pos)[real]
            parts.append(pos)
        out["particles"] = np.stack(parts)
    return out


@dataclass
class Row:
    buffer: str
    max_abs: float
    mean_abs: float
    psnr: float | None
    within: float          # share within the buffer's bar
    bar: str
    ok: bool


def compare(gl_result, jx: dict) -> list[Row]:
    """One row per buffer present in both."""
    rows = []
    if gl_result.particles is not None and "particles" in jx:
        d = np.abs(gl_result.particles - jx["particles"])
        w = float(np.mean(d.max(-1) <= PARTICLE_ATOL))
        rows.append(Row("particles", float(d.max()), float(d.mean()), None, w,
                        f"max <= {PARTICLE_ATOL:g}", float(d.max()) <= PARTICLE_ATOL))
    for name, a, b in (("shadow map", gl_result.shadow_maps, jx.get("shadow")),
                       ("mesh depth", gl_result.depth, jx.get("depth"))):
        if a is None or b is None:
            continue
        d = np.abs(a - b)
        w = within_rel(a, b, DEPTH_RTOL)
        rows.append(Row(name, float(d.max()), float(d.mean()), None, w,
                        f">= {100 * DEPTH_FRACTION:g}% within {DEPTH_RTOL:g} rel",
                        w >= DEPTH_FRACTION))
    for name, a, b in (("mesh shading", gl_result.mesh, jx.get("mesh")),
                       ("smoke layer", gl_result.smoke, jx.get("smoke")),
                       ("transmittance", gl_result.transmittance, jx.get("transmittance")),
                       ("final frame", gl_result.frames, jx.get("frames"))):
        if a is None or b is None:
            continue
        d = np.abs(a - b)
        p, w = psnr(a, b), within(a, b, IMAGE_ATOL)
        rows.append(Row(name, float(d.max()), float(d.mean()), p, w,
                        f">= {IMAGE_PSNR_DB:g} dB, >= {100 * IMAGE_FRACTION:g}% within 2/255",
                        p >= IMAGE_PSNR_DB and w >= IMAGE_FRACTION))
    return rows


def format_table(rows: list[Row]) -> str:
    head = f"{'buffer':<14}{'max abs':>11}{'mean abs':>11}{'PSNR dB':>9}{'within':>10}  bar"
    lines = [head, "-" * len(head)]
    for r in rows:
        ps = "" if r.psnr is None else ("inf" if r.psnr == float("inf") else f"{r.psnr:.1f}")
        lines.append(f"{r.buffer:<14}{r.max_abs:>11.3g}{r.mean_abs:>11.3g}{ps:>9}"
                     f"{100 * r.within:>9.3f}%  {r.bar}{'' if r.ok else '  FAIL'}")
    return "\n".join(lines)
