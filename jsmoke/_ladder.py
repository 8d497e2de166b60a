"""The model ladder: fit each rung a scene can use to one target, and choose the smallest
that explains it.

Rungs (docs/MODEL.md section 8), smallest first: the thesis's additive smoke; the same with
inverse-square light falloff; sorted "over" compositing (smoke that absorbs); over with
falloff; over with opacity shadow maps (the smoke shadows itself and the meshes), without
and with falloff; and the last with the surfaces' light scattered by the smoke (bounce,
MODEL.md 8.7). The scene's other settings (the soft weight, the shadow mode) are kept.
A rung is a set of scene overrides; its fitted parameters are the passes' defaults
(over adds the lit gain, bounce the bounce gain). The choice: the first rung whose
smoke-pixel RMSE is within `CHOICE_FACTOR` x the target's noise RMS there, else the rung of
least smoke-pixel RMSE.
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: A rung explains the target when its smoke-pixel RMSE is at most this x the noise RMS.
CHOICE_FACTOR = 1.25


@dataclass(frozen=True)
class Rung:
    name: str
    overrides: tuple          # --set KEY=VALUE lines on top of the scene's
    needs: tuple = ()         # scene keys the rung needs ("light.falloff")


#: The bounce rung's blur (`[smoke] bounce`, MODEL.md 8.7): a sixteenth of the image's height
#: (8 px at 128²), in the middle of the widths (4-16 px) whose profiles on the committed
#: references put the density within 2.5 points of each other, nearest the built one.
BOUNCE = 0.0625


def _rung(name, blend, falloff, shadows, bounce=0.0):
    return Rung(name, (f'smoke.blend="{blend}"', f'light.falloff="{falloff}"',
                       f'smoke.shadows="{shadows}"', f"smoke.bounce={bounce}"))


RUNGS = (
    _rung("additive", "additive", "none", "none"),
    _rung("additive + falloff", "additive", "inverse_square", "none"),
    _rung("over", "over", "none", "none"),
    _rung("over + falloff", "over", "inverse_square", "none"),
    _rung("over + opacity", "over", "none", "opacity"),
    _rung("over + opacity + falloff", "over", "inverse_square", "opacity"),
    # the surfaces' light scattered by the smoke: light of paths the rungs above lack
    _rung("over + opacity + falloff + bounce", "over", "inverse_square", "opacity", BOUNCE),
)

#: Rungs beside the ladder: weighted blended OIT, the real-time approximation of "over"
#: (MODEL.md 8.6). `--ladder` fits the exact models; the basin chart and the benchmark's
#: rung sweep show these too.
OIT_RUNGS = (
    _rung("wboit", "wboit", "none", "none"),
    _rung("wboit + opacity", "wboit", "none", "opacity"),
)


def rung_named(name: str) -> Rung:
    """The rung of RUNGS or OIT_RUNGS called `name`; ValueError naming the known ones."""
    for r in RUNGS + OIT_RUNGS:
        if r.name == name:
            return r
    raise ValueError(f"unknown rung {name!r} (known: "
                     f"{', '.join(r.name for r in RUNGS + OIT_RUNGS)})")


@dataclass
class RungResult:
    rung: str
    names: tuple
    params: dict
    converged: bool
    steps: int
    seconds_compile: float
    seconds_per_step: float
    rmse: float
    smoke_rmse: float | None
    noise_rms: float | None
    smoke_noise_rms: float | None
    unidentifiable: list = field(default_factory=list)
    failure: str | None = None
    result: str = ""

    @property
    def usable(self) -> bool:
        """The solver reached a minimum: converged, or converged with a parameter the images
        do not pin (its value is arbitrary, the image is not)."""
        return self.converged or self.result == "unidentifiable"

    @property
    def smoke_ratio(self) -> float | None:
        if self.smoke_rmse is None or not self.smoke_noise_rms:
            return None
        return self.smoke_rmse / self.smoke_noise_rms

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["names"] = list(self.names)
        d["smoke_ratio"] = self.smoke_ratio
        d["usable"] = self.usable
        return d


def choose(results: list[RungResult]) -> tuple[int, str]:
    """(index of the chosen rung, why), by the rule in the module's docstring."""
    ok = [i for i, r in enumerate(results) if r.usable]
    if not ok:
        return -1, "no rung's fit reached a minimum"
    for i in ok:
        ratio = results[i].smoke_ratio
        if ratio is not None and ratio <= CHOICE_FACTOR:
            return i, (f"the smallest rung whose smoke-pixel RMSE is within {CHOICE_FACTOR:g}x "
                       f"the noise RMS ({ratio:.2f}x)")
    key = [(results[i].smoke_rmse if results[i].smoke_rmse is not None else results[i].rmse, i)
           for i in ok]
    best = min(key)[1]
    ratio = results[best].smoke_ratio
    why = "no rung is within " f"{CHOICE_FACTOR:g}x the noise RMS; this one has the least " \
        "smoke-pixel RMSE" + (f" ({ratio:.2f}x the noise RMS)" if ratio is not None else "")
    return best, why


def table(results: list[RungResult], chosen: int) -> str:
    """One line per rung: parameters, steps, time per step, RMSEs and their noise ratio."""
    wide = max([26] + [len(r.rung) for r in results])
    head = (f"  {'rung':{wide}s} {'params':>6s} {'steps':>5s} {'ms/step':>8s} {'RMSE':>8s} "
            f"{'smoke RMSE':>10s} {'/ noise':>7s}  density")
    lines = [head]
    for i, r in enumerate(results):
        ratio = r.smoke_ratio
        lines.append(
            f"{'*' if i == chosen else ' '} {r.rung:{wide}s} {len(r.names):6d} {r.steps:5d} "
            f"{1e3 * r.seconds_per_step:8.1f} {r.rmse:8.4f} "
            f"{'' if r.smoke_rmse is None else f'{r.smoke_rmse:10.4f}':>10s} "
            f"{'' if ratio is None else f'{ratio:7.2f}':>7s}  "
            f"{r.params.get('density', float('nan')):.4g}"
            + ("" if r.usable else f"  (failed: {r.failure})")
            + (f"  unidentifiable: {', '.join(r.unidentifiable)}" if r.unidentifiable else ""))
    return "\n".join(lines)


def chart(path, results: list[RungResult], chosen: int, title: str = ""):
    """Smoke-pixel (filled) and full-frame (open) RMSE against time per solver step, one
    point per rung, with the target's noise RMS drawn as the floor."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._io import atomic_write
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    for i, r in enumerate(results):
        t = 1e3 * r.seconds_per_step
        c = f"C{i}"
        if r.smoke_rmse is not None:
            ax.plot(t, r.smoke_rmse, "o", color=c, ms=9 if i == chosen else 6,
                    label=f"{r.rung}{' (chosen)' if i == chosen else ''}")
        ax.plot(t, r.rmse, "o", mfc="none", color=c, ms=6)
    floors = [r.smoke_noise_rms for r in results if r.smoke_noise_rms]
    if floors:
        ax.axhline(floors[0], color="k", ls="--", lw=1, label="noise RMS (smoke pixels)")
        ax.axhline(CHOICE_FACTOR * floors[0], color="k", ls=":", lw=1,
                   label=f"{CHOICE_FACTOR:g} x noise RMS")
    ax.set_xlabel("time per solver step (ms)")
    ax.set_ylabel("RMSE (filled: smoke pixels, open: frame)")
    ax.set_title(title or "model ladder")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    try:
        atomic_write(path, lambda t: fig.savefig(t, format="png"))
    finally:
        plt.close(fig)
