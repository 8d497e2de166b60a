"""The density's profile against a physically based reference: for each density on a grid,
the best fit of everything else that enters the frame linearly, and what is left.

    python fitting/density_profile.py [--target data/references/default_128.npy]
        [--density 0.035] [--softness 0.63] [--size 128] [--terms ...] [--out DIR]

The rung the committed references choose (over + opacity + falloff, one-sided soft weight,
the default scene at 128²), over the clean plate, compared on the smoke mask with the
reference's noise as `jsmoke fit --mask smoke --plate` weighs it. With the density and the
softness fixed, the over frame is linear in the smoke's ambient A_s and the lit gain g
(docs/MODEL.md 8.3): C = ρ_s ⊙ (A_s (1 − T) + g I_L L) + T P', L the lit sum, T P' the plate
seen through the smoke with the smoke's shadow on it. So each density's best (A_s, g) is one
weighted least-squares solve, exact, with no solver's start or stop in it, and so is the best
amplitude of any further term added beside them (a candidate for a light path the model
lacks). The density where the smoke pixels' RMSE is least is the one a fit of density,
A_s and g converges to (the LM fit of the chosen rung: 0.0259 at softness 0.63); a term that
explained what the model lacks would move that minimum to the density built into the medium.

The terms (`--terms A,B+C,...`: each set fitted beside the model alone, each term with a
free amplitude, multiplied by the smoke's albedo ρ_s, and by I_L where it is the lamp's):
  (1-T)^2   light scattered twice, growing as τ² where thin, saturating where thick
  tauT      τ T, the second order of a slab, with (1-T) - τT
  L(1-T)    the lit sum's light scattered again on the way out
  blurN     the lit sum's light spread over N pixels (a Gaussian of σ = N px) of what the
            pixel shows, at its opacity 1 - T
  spreadX   the same in 3D: each particle's direct light at its centre averaged over the
            particles within ~X scene units (`spread_light`): light carried by the lit smoke
            into the smoke in the external shadow
  plateN    the plate blurred over N pixels (per channel, reflected edges), at the smoke's
            opacity 1 - T, not times I_L: the surfaces' light around the smoke that it
            scatters toward the camera (`plate` unblurred; the model's `[smoke] bounce`,
            docs/MODEL.md 8.7, blurs the mesh layer with the smoke's shadow on it instead)
Prints one row per term set: the ratio at each density, the least (the vertex of a parabola
through the grid's least point and its neighbours), and A_s, g and the amplitude at that
grid point; writes profile.csv and profile.png (ratio against density, the built density
marked) to --out. On the 2-core CPU the default terms take ~9 s at 128².
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
REFS = ROOT / "data" / "references"
RUNG = ['render.soft_weight="one_sided"', 'smoke.blend="over"',
        'light.falloff="inverse_square"', 'smoke.shadows="opacity"']
TERMS = ("(1-T)^2", "tauT", "L(1-T)", "blur4", "blur16", "spread0.2", "spread0.5", "plate",
         "plate4", "plate8", "plate16")
#: the density grid, as fractions of the built density
GRID = (0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.2)


def frame_parts(frame, cfg, density: float, softness: float):
    """(T P' [H, W, 3], T [H, W], L [H, W]) of one prepared frame at this density: the plate
    through the smoke with the smoke's shadow on it, the transmittance, the lit sum."""
    import jax.numpy as jnp

    from jsmoke import _opacity, _render
    from jsmoke._params import Params
    p = Params.make(density=density, softness=softness, smoke_ambient=0.0, lit_gain=0.0,
                    scao_ambient=0.0, scao_gain=0.0, scao_ridge=0.0)
    behind = np.asarray(_render.render(p, frame, cfg), np.float64)   # A_s = g = 0: T P'
    cov = np.asarray(frame.smoke.coverage_sum, np.float64)
    lit = _opacity._lit_sum(jnp.float32(density), jnp.float32(softness),
                            _opacity._fragments_of(frame, cfg), cfg.width, cfg.height, "over")
    return behind, np.exp(-density * cov), np.asarray(lit, np.float64)


def spread_light(frame, cfg, density: float, softness: float, length: float):
    """The smoke's direct light spread through the smoke in 3D, as the pixel shows it [H, W]:
    per particle the lamp's light at its centre l_i = F lit S, averaged over the particles
    within ~`length` (scene units; Gaussian weights times each particle's optical mass f r²),
    then splatted as the pixel's coverage-weighted mean times its opacity 1 − T."""
    import jax.numpy as jnp

    from jsmoke import _opacity, _over
    from jsmoke._params import Params
    from jsmoke._splat import splat_sum
    sm = frame.smoke
    p = Params.make(density=density, softness=softness, smoke_ambient=0.0, lit_gain=1.0,
                    scao_ambient=0.0, scao_gain=0.0, scao_ridge=0.0)
    at = _opacity.direct_lit_at(p, frame.light_view, frame.shadow_map, frame.opacity, cfg)
    lit = at(sm.pos)                                                     # [M]
    mass = sm.fade * sm.radius ** 2
    d2 = jnp.sum((sm.pos[:, None, :] - sm.pos[None, :, :]) ** 2, -1)
    k = jnp.exp(-0.5 * d2 / length ** 2) * mass[None, :]
    spread = (k @ lit) / jnp.maximum(k.sum(1), 1e-30)
    args = (frame.view, cfg.width, cfg.height, cfg.buckets, sm.pos, sm.radius, sm.fade,
            _over.scene_depth(frame, cfg, jnp.float32), cfg.soft_fade_distance)
    num = splat_sum(*args, lambda pt, sel: spread[sel][:, None, None])
    cov = np.asarray(sm.coverage_sum, np.float64)
    return np.asarray(num, np.float64) / np.maximum(cov, 1e-12) * (1 - np.exp(-density * cov))


def known_term(name: str) -> bool:
    """Whether `name` is one of the module docstring's terms."""
    for prefix in ("blur", "spread", "plate"):
        if name.startswith(prefix) and name != prefix:
            try:
                return float(name[len(prefix):]) > 0
            except ValueError:
                return False
    return name in ("(1-T)^2", "tauT", "L(1-T)", "plate")


def term(name: str, t, tau, lit_sum, albedo, light, plate, spread=None):
    """A candidate term [H, W, 3], its factors ρ_s (and I_L where it is the lamp's light)
    included: t, tau, lit_sum [H, W]; albedo ρ_s, light I_L (3,); plate [H, W, 3]."""
    from scipy.ndimage import gaussian_filter
    lamp = albedo * light
    if name.startswith("plate"):
        s = float(name[5:] or 0)
        p = plate if s == 0 else np.stack(
            [gaussian_filter(plate[..., c], s, mode="reflect") for c in range(3)], -1)
        return albedo * p * (1 - t)[..., None]
    if name.startswith("spread"):
        return lamp * spread(float(name[6:]))[..., None]
    if name == "(1-T)^2":
        return lamp * ((1 - t) ** 2)[..., None]
    if name == "tauT":
        return lamp * (tau * t)[..., None]
    if name == "L(1-T)":
        return lamp * (lit_sum * (1 - t))[..., None]
    if name.startswith("blur"):
        s = float(name[4:])
        a = 1 - t   # the light of what the pixel shows, spread and shown at its opacity
        return lamp * (gaussian_filter(lit_sum, s) / np.maximum(gaussian_filter(a, s), 1e-6)
                       * a)[..., None]
    raise ValueError(name)


def least(rows, i: int) -> float:
    """The density of least ratio: the vertex of the parabola through the grid's least point
    and its two neighbours (the grid point itself at either end of the grid)."""
    if i == 0 or i == len(rows) - 1:
        return rows[i]["density"]
    x = np.array([rows[k]["density"] for k in (i - 1, i, i + 1)])
    y = np.array([rows[k]["ratio"] for k in (i - 1, i, i + 1)])
    a, b, _ = np.polyfit(x, y, 2)
    return float(-b / (2 * a)) if a > 0 else rows[i]["density"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--target", default=str(REFS / "default_128.npy"))
    ap.add_argument("--plate", default=str(REFS / "default_128_plate.npy"))
    ap.add_argument("--density", type=float, default=0.035, help="built into the medium")
    ap.add_argument("--softness", type=float, default=0.63)
    ap.add_argument("--size", type=int, default=128, help="the reference's width = height")
    ap.add_argument("--terms", default=",".join(TERMS),
                    help="comma-separated candidate terms, each fitted beside the model alone")
    ap.add_argument("--out", default="density-profile")
    args = ap.parse_args(argv)
    sets = [tuple(t.split("+")) for t in args.terms.split(",") if t]
    bad = [n for ts in sets for n in ts if not known_term(n)]
    if bad:
        ap.error(f"unknown term(s) {', '.join(bad)} (known: {', '.join(TERMS)}, blurN, "
                 "spreadX, plateN)")

    import jax

    from jsmoke import load_scene, prepare
    from jsmoke._plate import with_plate
    from jsmoke._weights import inverse_variance, noise_rms, smoke_mask

    scene = load_scene(None, RUNG + [f"render.width={args.size}", f"render.height={args.size}",
                                     f"params.density={args.density}"])
    plate = np.load(args.plate)
    prepared = with_plate(prepare(scene), plate)
    plate = plate.astype(np.float64)
    frame = jax.tree_util.tree_map(lambda x: x[0], prepared.frames)
    cfg = prepared.cfg
    target = np.load(args.target).astype(np.float64)
    noise = np.load(Path(args.target).with_suffix(".noise.npy")).astype(np.float64)
    cov = np.asarray(frame.smoke.coverage_sum, np.float64)
    mask = smoke_mask(cov[None])[0] > 0
    sw = np.sqrt(inverse_variance(noise[None])[0])[mask][:, None]   # the fit's weights
    floor = noise_rms(noise[None], mask[None])
    albedo = np.asarray(cfg.smoke_albedo, np.float64)
    light = np.asarray(frame.light_intensity, np.float64)

    # what depends on the density alone is formed once per density, not once per term set
    from functools import cache
    parts = cache(lambda d: frame_parts(frame, cfg, d, args.softness))
    spread_at = cache(lambda d, length: spread_light(frame, cfg, d, args.softness, length))
    rows = []
    for extra in [()] + sets:
        for share in GRID:
            d = share * args.density
            behind, t, lit_sum = parts(d)
            cols = [albedo * (1 - t)[..., None], albedo * light * lit_sum[..., None]]
            cols += [term(e, t, d * cov, lit_sum, albedo, light, plate,
                          lambda length, d=d: spread_at(d, length)) for e in extra]
            a = np.stack([c[mask] for c in cols], -1)               # [n, 3, k]
            y = (target - behind)[mask]                              # [n, 3]
            coef = np.linalg.lstsq((a * sw[..., None]).reshape(-1, a.shape[-1]),
                                   (y * sw).reshape(-1), rcond=None)[0]
            r = y - a @ coef
            ratio = float(np.sqrt(np.mean(np.mean(r ** 2, -1)))) / floor
            rows.append({"terms": "+".join(extra) or "model", "density": d, "ratio": ratio,
                         "smoke_ambient": coef[0], "lit_gain": coef[1],
                         "amplitude": " ".join(f"{c:.6g}" for c in coef[2:])})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "profile.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"smoke pixels {int(mask.sum())}, noise RMS {floor:.4f}; RMSE / noise at each "
          f"density (built {args.density}):")
    names = list(dict.fromkeys(r["terms"] for r in rows))
    print(f"{'terms':10s} " + " ".join(f"{s * args.density:7.4f}" for s in GRID) +
          "   least at        A_s     g  amplitude at the grid's least")
    for n in names:
        rs = [r for r in rows if r["terms"] == n]
        i = min(range(len(rs)), key=lambda k: rs[k]["ratio"])
        best = rs[i]
        amp = " ".join(f"{float(c):8.3f}" for c in best["amplitude"].split())
        d = least(rs, i)
        print(f"{n:10s} " + " ".join(f"{r['ratio']:7.3f}" for r in rs) +
              f"   {d:.4f} ({d / args.density - 1:+.1%})"
              f" {best['smoke_ambient']:6.3f} {best['lit_gain']:6.3f} {amp}")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for n in names:
        rs = [r for r in rows if r["terms"] == n]
        ax.plot([r["density"] for r in rs], [r["ratio"] for r in rs], "o-", ms=3, label=n)
    ax.axvline(args.density, color="k", ls=":", label="built")
    ax.set_xlabel("density")
    ax.set_ylabel("smoke-pixel RMSE / noise RMS")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "profile.png", dpi=100)
    print(f"wrote {out / 'profile.csv'}, {out / 'profile.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
