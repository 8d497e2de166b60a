"""Both back ends on one scene, buffer by buffer: the numbers `jsmoke compare` prints and the
parity tests assert.

Buffers: particle positions at each frame (scene units), shadow map (linear light depth),
opaque view depth, mesh shading (the opaque pass alone), smoke layer alone, final frame; for
blend = over the smoke's transmittance; for blend = wboit the accumulation (sum c a w, and A)
and the revealage; for shadows = opacity the opacity layers and their start depths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _over, _wboit
from ._params import Params
from ._prepare import prepare
from ._render import render_jit, smoke_layer_jit
from ._shading import mesh_color

# --- parity bars, one per buffer -------------------------------------------------------------
# Each is set a stated margin below the parity reached (benchmarks/parity.py measures it; the
# numbers below are from llvmpipe, LLVM 15, Mesa 22.3, against XLA:CPU, on the default scene
# as `jsmoke compare` renders it (256 px, 1152 particles, map 512) and the four scenes of
# tests/test_gl.py (64 px)). "Worst" is over every frame and view of those scenes.

#: Particles, max |GL - JAX| (scene units): the same float32 operations in the same order;
#: XLA:CPU contracts p + v dt (and others) into FMAs, llvmpipe does not, so coordinates
#: drift apart by a few ulp over a life. Worst at the compared frames 3.6e-7 (step 30 of
#: the default scene; <= 4.8e-7 to step 210 on the test scenes); the default scene run to
#: step 380 (8 frames of 50 steps, every particle reset 4 times) reaches 1.2e-6 and no more
#: (a particle's error resets with it). 3e-6 is 2.5x that and 8x what the tests see; a
#: wrong update moves a particle by >= 1e-4 in one step.
PARTICLE_ATOL = 3e-6


@dataclass(frozen=True)
class DepthBar:
    """At least `fraction` of the texels / pixels within `rtol` of the JAX depth, relative."""
    rtol: float
    fraction: float

    def share(self, a, b) -> float:
        return within_rel(a, b, self.rtol)

    def describe(self) -> str:
        return f">= {100 * self.fraction:g}% within {self.rtol:g} rel"


@dataclass(frozen=True)
class ImageBar:
    """PSNR (peak 1, linear RGB) >= psnr_db, at least `fraction` of the pixels within `atol`
    (largest channel) and, where `tight_atol` is set, at least `tight_fraction` within it."""
    psnr_db: float
    atol: float
    fraction: float
    tight_atol: float | None = None
    tight_fraction: float = 0.0

    def measure(self, a, b) -> tuple[float, float, float | None]:
        """(PSNR, share within atol, share within tight_atol or None)."""
        tight = None if self.tight_atol is None else within(a, b, self.tight_atol)
        return psnr(a, b), within(a, b, self.atol), tight

    def failures(self, a, b) -> list[str]:
        """What the pair misses of the bar, one phrase each; [] when it meets it."""
        p, w, t = self.measure(a, b)
        out = []
        if not p >= self.psnr_db:
            out.append(f"PSNR {p:.2f} dB < {self.psnr_db:g}")
        if not w >= self.fraction:
            out.append(f"{100 * w:.3f}% of pixels within {_atol(self.atol)} "
                       f"(< {100 * self.fraction:g}%)")
        if t is not None and not t >= self.tight_fraction:
            out.append(f"{100 * t:.3f}% of pixels within {_atol(self.tight_atol)} "
                       f"(< {100 * self.tight_fraction:g}%)")
        return out

    def describe(self) -> str:
        s = f">= {self.psnr_db:g} dB, >= {100 * self.fraction:g}% within {_atol(self.atol)}"
        if self.tight_atol is not None:
            s += f", >= {100 * self.tight_fraction:g}% within {_atol(self.tight_atol)}"
        return s


def _atol(x: float) -> str:
    k = x * 255.0
    return f"{k:.0f}/255" if abs(k - round(k)) < 1e-9 and k >= 1 else f"{x:g}"


#: Shadow map (linear light depth): the same perspective-correct depth, and the same
#: coverage: the JAX rasteriser follows llvmpipe's rules (vertices snapped to 1/256 px,
#: exact edge functions, the tie rule; docs/MODEL.md section 1), so every texel is covered
#: by the same triangle and its depth agrees to float32 rounding. Reached: 100% within
#: 1e-5 on every scene (99.98-100% within 1e-6). 99.97% within 1e-5 allows one texel of a
#: 64^2 map; a GPU driver that rounds or breaks ties its own way may need more.
SHADOW_MAP = DepthBar(rtol=1e-5, fraction=0.9997)
#: Opaque view depth: as the shadow map. Reached: 100% within 1e-5 on every scene
#: (99.93-100% within 1e-6).
MESH_DEPTH = DepthBar(rtol=1e-5, fraction=0.9997)
#: Mesh shading (the opaque pass alone): with coverage alike, only float32 formula
#: rounding is left. Reached: worst 102.5 dB (default scene at 64 px; max |GL - JAX|
#: 6.8e-4 at one pixel), 107.4 dB on the torus, 121.7 dB on the default scene at 256 px,
#: 135.9 dB on box_sphere; 100% of pixels within 2/255. 90 dB is 12 dB below the worst; a
#: single pixel that sees another surface (up to ~0.7 off) costs the PSNR 40-50 dB and
#: fails it, as does any formula error. Within 2/255: >= 99.97% (one pixel of 64^2). Within
#: 1e-4 (every float32 formula error is far below it, any formula error far above): worst
#: 99.95% (the torus: its SCAO x from the geometry shader's atan, see tests/test_gl.py's
#: SCAO_X_ATOL), so >= 99% of pixels.
MESH_SHADING = ImageBar(psnr_db=90.0, atol=2.0 / 255.0, fraction=0.9997,
                        tight_atol=1e-4, tight_fraction=0.99)
#: Smoke layer alone: no rasterised edges, the same per-fragment float32 formulas and a
#: sum in another order (GL blends in draw order, XLA scatters). Reached: 132.3 dB and max
#: |GL - JAX| 2.6e-5 on the default scene at 256 px (1152 particles summed, soft shadow
#: edges), >= 146.9 dB and <= 1.3e-6 at 64 px. 120 dB is 12 dB below the worst; every
#: pixel within 1e-4 is 4x the worst. A formula error moves it by orders of magnitude more.
SMOKE_LAYER = ImageBar(psnr_db=120.0, atol=1e-4, fraction=1.0)
#: Final frame = mesh (or background) + smoke: its differences are the mesh's (measured
#: equal to the mesh shading's to 3 digits), so the mesh's bar; where there is no mesh
#: (smoke_only: 146.8 dB) the smoke layer's bar is the tight one.
FINAL_FRAME = MESH_SHADING

#: Transmittance (blend = over): a product over the same fragments' coverage, no
#: rasterised edges: reached >= 139 dB, max 3.6e-6 (tests/test_over.py's scenes and the
#: default scene at 256 px), so the smoke layer's bar.
TRANSMITTANCE = SMOKE_LAYER



@dataclass(frozen=True)
class PeakBar:
    """max |GL - JAX| <= rtol * max |JAX| over a frame's whole buffer (for sums of kappa f
    that have no natural unit)."""
    rtol: float
    fraction: float = 1.0     # every entry

    def share(self, a, b) -> float:
        b = np.asarray(b, np.float64)
        tol = self.rtol * max(float(np.abs(b).max()), 1e-30)
        return float(np.mean(np.abs(np.asarray(a, np.float64) - b) <= tol))

    def describe(self) -> str:
        return f"max <= {self.rtol:g} x peak"


#: Opacity shadow maps (shadows = opacity, [F, K, S, S] sums of kappa f w): light-facing
#: billboards with the same per-fragment float32 formulas, summed in another order, and no
#: rasterised edge (kappa is 0 on the quad's border). Reached: max |GL - JAX| 8.1e-7 of
#: the peak (tests/test_opacity.py's scenes, 48^2 and 64^2 maps); 1e-5 is 12x that, while
#: a formula error (the nearest layer, a particle counted whole in front of its centre)
#: moves texels by orders of magnitude more (tests/test_opacity.py).
OPACITY_MAP = PeakBar(rtol=1e-5)
#: Each texel's d_0 of those layers ([F, S, S], scene units). Uniform maps: one value from
#: the shared host rule, equal in both back ends. Deep maps: the least z_p - r_p over the
#: billboards covering the texel, z_p a float32 dot product in each back end's own order.
#: Relative to the peak (the light's far plane, where no smoke covers a texel). Reached:
#: max |GL - JAX| 4.8e-7 (1.6e-8 of the peak; tests/test_opacity.py's deep scenes); 1e-6
#: of the peak is 60x that, while a texel counted covered in one back end and not the other
#: moves its d_0 by the smoke's depth or to the far plane.
OPACITY_START = PeakBar(rtol=1e-6)

#: Accumulation (blend = wboit, [H, W, 4]: sum c a w and A = sum a w): sums of weighted
#: colour with no natural unit (the weight g(z) runs to 3e3), so relative to the frame's
#: peak, as the opacity maps. The same per-fragment float32 formulas summed in another
#: order, no rasterised edge. Reached: max |GL - JAX| 1.5e-6 of the peak (tests/test_wboit.py's
#: scenes); 1e-5 is 6x that.
ACCUMULATION = PeakBar(rtol=1e-5)
#: Revealage (blend = wboit): prod (1 - a), the over rung's transmittance, blended the same
#: way in GL: its bar.
REVEALAGE = TRANSMITTANCE

BARS = {"shadow map": SHADOW_MAP, "mesh depth": MESH_DEPTH, "mesh shading": MESH_SHADING,
        "opacity maps": OPACITY_MAP, "opacity start": OPACITY_START,
        "accumulation": ACCUMULATION, "smoke layer": SMOKE_LAYER,
        "transmittance": TRANSMITTANCE, "revealage": REVEALAGE, "final frame": FINAL_FRAME}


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
    out = dict(frames=[], smoke=[], mesh=[], depth=[], shadow=[], transmittance=[], opacity=[],
               accumulation=[], revealage=[])
    for k in range(prep.count):
        fr = prep.frame(k)
        out["frames"].append(np.asarray(render_jit(params, fr, prep.cfg)))
        if prep.cfg.has_smoke:
            out["smoke"].append(np.asarray(smoke_layer_jit(params, fr, prep.cfg)))
        if prep.cfg.has_smoke and prep.cfg.blend == "over":
            out["transmittance"].append(np.asarray(_over.transmittance(params, fr)))
        if prep.cfg.has_smoke and prep.cfg.blend == "wboit":
            out["accumulation"].append(np.asarray(_wboit.accumulation_jit(params, fr, prep.cfg)))
            out["revealage"].append(np.asarray(_wboit.revealage(params, fr)))
        if prep.cfg.has_mesh:
            out["mesh"].append(np.asarray(mesh_color(fr.mesh, params.scao_ambient,
                                                     params.scao_gain, params.scao_ridge,
                                                     params.density)))
            out["depth"].append(np.asarray(fr.mesh.depth))
    if prep.cfg.has_shadow:
        # one map per frame (camera views share it)
        first = [prep.frame_index.index(f) for f in sorted(set(prep.frame_index))]
        out["shadow"] = [np.asarray(prep.frame(k).shadow_map) for k in first]
    if prep.cfg.has_opacity:   # [F, K, S, S], one stack of layers per frame
        first = [prep.frame_index.index(f) for f in sorted(set(prep.frame_index))]
        out["opacity"] = [np.asarray(prep.frame(k).opacity.layers) for k in first]
        out["opacity start"] = [np.asarray(prep.frame(k).opacity.d0) for k in first]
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
    within: float          # share within the bar's tolerance (worst frame / view)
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
                       ("mesh depth", gl_result.depth, jx.get("depth")),
                       ("opacity maps", gl_result.opacity_maps, jx.get("opacity")),
                       ("opacity start", gl_result.opacity_starts, jx.get("opacity start")),
                       ("accumulation", gl_result.accumulation, jx.get("accumulation"))):
        if a is None or b is None:
            continue
        bar = BARS[name]
        d = np.abs(a - b)
        w = min(bar.share(x, y) for x, y in zip(a, b))   # the worst frame / view
        rows.append(Row(name, float(d.max()), float(d.mean()), None, w, bar.describe(),
                        w >= bar.fraction))
    for name, a, b in (("mesh shading", gl_result.mesh, jx.get("mesh")),
                       ("smoke layer", gl_result.smoke, jx.get("smoke")),
                       ("transmittance", gl_result.transmittance, jx.get("transmittance")),
                       ("revealage", gl_result.revealage, jx.get("revealage")),
                       ("final frame", gl_result.frames, jx.get("frames"))):
        if a is None or b is None:
            continue
        bar = BARS[name]
        d = np.abs(a - b)
        p = min(psnr(x, y) for x, y in zip(a, b))
        w = min(within(x, y, bar.atol) for x, y in zip(a, b))
        ok = not any(bar.failures(x, y) for x, y in zip(a, b))
        rows.append(Row(name, float(d.max()), float(d.mean()), p, w, bar.describe(), ok))
    return rows


def format_table(rows: list[Row]) -> str:
    head = f"{'buffer':<14}{'max abs':>11}{'mean abs':>11}{'PSNR dB':>9}{'within':>10}  bar"
    lines = [head, "-" * len(head)]
    for r in rows:
        ps = "" if r.psnr is None else ("inf" if r.psnr == float("inf") else f"{r.psnr:.1f}")
        lines.append(f"{r.buffer:<14}{r.max_abs:>11.3g}{r.mean_abs:>11.3g}{ps:>9}"
                     f"{100 * r.within:>9.3f}%  {r.bar}{'' if r.ok else '  FAIL'}")
    return "\n".join(lines)
