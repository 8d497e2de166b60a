"""`FitResult`: what a fit found and how, and its JSON report."""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class FitResult:
    """What a fit found and how. Parameters are dicts over all of PARAM_NAMES; `fitted` are
    the ones solved for, `frozen` the ones held at their initial value."""
    solver: str
    fitted: tuple
    frozen: tuple
    params_init: dict
    params_fit: dict
    params_true: dict | None
    converged: bool
    result: str                # optimistix RESULTS name, or "diverged"
    failure: str | None        # one line: how the fit failed; None when converged
    num_steps: int
    loss_init: float
    loss_final: float
    seconds_compile: float
    seconds_solve: float
    history: list              # loss after each step; history[0] is the start
    step_sizes: list           # |delta u| of each step (0 for a rejected step)
    trajectory: list           # the fitted parameters after each step; [0] is the start
    identifiability: dict
    auto_frozen: tuple = ()
    max_steps: int = 0
    num_residuals: int = 0
    first_pass: dict | None = None
    extra: dict = field(default_factory=dict)

    @property
    def relative_error(self) -> dict | None:
        """|fit - true| / |true| per fitted parameter whose truth is known (absolute error
        where true = 0)."""
        if self.params_true is None:
            return None
        out = {}
        for k in self.fitted:
            if k not in self.params_true:
                continue
            t, f = self.params_true[k], self.params_fit[k]
            out[k] = abs(f - t) / abs(t) if t != 0 else abs(f - t)
        return out

    @property
    def max_relative_error(self) -> float | None:
        e = self.relative_error
        return max(e.values()) if e else None

    @property
    def rmse_final(self) -> float:
        return math.sqrt(2.0 * self.loss_final / max(self.num_residuals, 1))

    @property
    def frozen_error(self) -> dict | None:
        """|value - true| / |true| of the frozen parameters whose truth is known: a frozen
        parameter keeps its start, and the summary says how far off that is."""
        if self.params_true is None:
            return None
        out = {}
        for k in self.frozen:
            if k in self.params_true:
                t, f = self.params_true[k], self.params_fit[k]
                out[k] = abs(f - t) / abs(t) if t != 0 else abs(f - t)
        return out

    def summary(self) -> str:
        status = "converged" if self.converged else f"FAILED: {self.failure}"
        err = self.max_relative_error
        e = f", max relative error {err:.2e}" if err is not None else ""
        frozen = {k: v for k, v in (self.frozen_error or {}).items() if v > 0}
        if frozen:
            k = max(frozen, key=frozen.get)
            e += f" (fitted; frozen: {k} {frozen[k]:.2e} off)"
        return (f"{self.solver}: {status} in {self.num_steps} steps; loss {self.loss_init:.4g}"
                f" -> {self.loss_final:.4g}{e}; compile {self.seconds_compile:.2f} s, "
                f"solve {self.seconds_solve:.2f} s")

    def to_report(self) -> dict:
        """JSON-ready dict. Parameters are {name: value} over all of PARAM_NAMES:
        params_true (None unless known), params_init (the start), params_fit; params_fitted /
        params_frozen name which were solved for; relative_error |fit - true| / true per
        fitted parameter (None without truth); converged, result (optimistix RESULTS name,
        or nonfinite / diverged / stalled), failure (one line, None when converged);
        num_steps, max_steps; loss_init, loss_final (0.5 sum r^2 over num_residuals
        values), rmse_final; seconds_compile (0 when the executable was cached),
        seconds_solve; history (loss after each step, [0] the start), step_sizes (|du| per
        step), params_history (fitted parameters after each step); identifiability (at the
        solution: singular_values and their ratios, condition_number, column_norms and
        relative, standard_errors in log(p), unidentifiable names with reasons, degenerate
        combinations, gauss_newton_decrease, frozen, auto_frozen, thresholds);
        auto_frozen, first_pass (the fit before auto-freezing, or None)."""
        return {
            "solver": self.solver,
            "params_fitted": list(self.fitted),
            "params_frozen": list(self.frozen),
            "params_true": self.params_true,
            "params_init": self.params_init,
            "params_fit": self.params_fit,
            "relative_error": self.relative_error,
            "max_relative_error": self.max_relative_error,
            "frozen_error": self.frozen_error,
            "converged": self.converged,
            "result": self.result,
            "failure": self.failure,
            "num_steps": self.num_steps,
            "max_steps": self.max_steps,
            "loss": "0.5 * sum of squared residuals (linear RGB) over all pixels, frames, views",
            "num_residuals": self.num_residuals,
            "loss_init": self.loss_init,
            "loss_final": self.loss_final,
            "rmse_final": self.rmse_final,
            "seconds_compile": self.seconds_compile,
            "seconds_solve": self.seconds_solve,
            "history": self.history,
            "step_sizes": self.step_sizes,
            "params_history": self.trajectory,
            "identifiability": self.identifiability,
            "auto_frozen": list(self.auto_frozen),
            "first_pass": self.first_pass,
            **self.extra,
        }
