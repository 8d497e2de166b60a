"""Which parameters the images constrain, and whether a solver that stopped found a minimum.

At the solution, the Jacobian of the residual with respect to u = log(p / p_init) (one
column per fitted parameter) tells which parameters the images constrain: a column that is
~0 relative to the largest, or a singular direction ~0 relative to the largest singular
value, names a parameter (or a combination) as unidentifiable; a standard error above
STANDARD_ERROR_MAX says the residual left moves it more than the fit pins it. A Gauss-Newton
step from the solution tells a stall from a minimum.
"""

from __future__ import annotations

import math

import numpy as np

# Identifiability thresholds, relative to the largest column norm / singular value of the
# scaled Jacobian (float32; its SVD resolves ratios down to ~1e-6). A column below
# COLUMN_RTOL: the images do not depend on the parameter. A singular value below
# SINGULAR_RTOL: a direction the solver cannot follow in float32 within its tolerances. In
# the default scene at 256 px softness sits at ~2e-5 (its soft weight is saturated at every
# fragment); LM stops there with softness wherever it started, the loss ~1e-11 of the start.
# The weakest parameter the test scenes do constrain (scao_gain) is at ~2e-2.
COLUMN_RTOL = 1e-6
SINGULAR_RTOL = 1e-4
# A parameter whose standard error in u = log(p / p_init) (~ its relative error, 1 sigma)
# exceeds this, given the residual left at the solution, is not pinned by the images.
STANDARD_ERROR_MAX = 0.1
# A small singular direction is blamed on one parameter when that parameter carries at least
# this share of the direction's squared weight; otherwise it is a degenerate combination.
DOMINANT_SHARE = 0.9

# A fit that "converged" where one Gauss-Newton step would still remove this share of the
# loss stopped short of a minimum (Nelder-Mead's simplex collapses so). At the float32 floor
# (loss ~1e-13 of the start) rounding makes the share anything up to ~0.3, so the removable
# loss must also exceed STALL_FLOOR of the starting loss, about a 1e-4 relative error in u.
STALL_SHARE = 0.1
STALL_FLOOR = 1e-8
# ... and one that "converged" where a Gauss-Newton step (over the directions the images
# constrain, singular values >= SINGULAR_RTOL of the largest) would still move some
# parameter by more than this in u = log(p / p_init), about its relative error, stopped
# short too. The share test alone misses it when the start was far off: BFGS on the default
# scene from 4x starts stops at loss ~1e-8 of the start with softness 22% off. At a
# minimum the step is rounding noise (~1e-6 at the float32 floor, at most the solvers'
# atol of 1e-4 after LM's last step).
STALL_STEP = 1e-3
# With a residual left (noise, quantisation, a model that does not match), a step smaller
# than this share of the parameter's standard error moves it by less than the images can
# resolve: that is the noise floor's minimum, not a stall (an 8-bit target of the default
# scene leaves LM with a Gauss-Newton step of 0.13 standard errors in softness).
STALL_SIGMA = 0.5

def identifiability(col_norms, singular, vt, names: tuple, loss: float = 0.0,
                    num_residuals: int = 0, meat=None) -> dict:
    """Which of `names` (the Jacobian's columns, in order) the images constrain.

    Structural: a column ~0 relative to the largest (COLUMN_RTOL), or a singular direction
    ~0 relative to the largest singular value (SINGULAR_RTOL) and carried by one parameter.
    Practical: the standard error of u = log(p / p_init) (about the relative error of p),
    sqrt(s^2 (J^T J)^+) with s^2 = 2 loss / (M - n), above STANDARD_ERROR_MAX: the
    residual left at the solution moves that parameter more than the fit can pin it."""
    col = np.asarray(col_norms, np.float64)
    s = np.asarray(singular, np.float64)
    vt = np.asarray(vt, np.float64)
    n = len(names)
    cmax = float(col.max()) if col.size else 0.0
    smax = float(s.max()) if s.size else 0.0
    rel_col = col / cmax if cmax > 0 else np.zeros_like(col)
    unident: dict[str, str] = {}
    for i, name in enumerate(names):
        if not rel_col[i] >= COLUMN_RTOL:
            unident[name] = (f"the images do not depend on it (Jacobian column {rel_col[i]:.1e}"
                             " of the largest)")
    degenerate = []
    for j, sv in enumerate(s):
        ratio = sv / smax if smax > 0 else 0.0
        if ratio >= SINGULAR_RTOL:
            continue
        w = vt[j] ** 2
        top = int(np.argmax(w))
        if w[top] >= DOMINANT_SHARE:
            others = ", ".join(f"{names[i]} {vt[j, i] / vt[j, top]:+.2g}"
                               for i in np.argsort(-w) if i != top and w[i] > 1e-3)
            unident.setdefault(names[top], f"a singular value {ratio:.1e} of the largest lies "
                               "along it" + (f" (with {others})" if others else ""))
        else:
            involved = {names[i]: float(vt[j, i]) for i in np.argsort(-w) if w[i] > 0.01}
            degenerate.append({"singular_value_ratio": float(ratio), "direction": involved,
                               "freeze": names[top]})
    dof = num_residuals - n
    s2 = 2.0 * loss / dof if dof > 0 else 0.0
    # (J^T J)^-1 over the directions the images constrain: a structurally flat direction
    # (reported above) would otherwise spread its 1/sigma^2 over every parameter it touches
    keep = s >= SINGULAR_RTOL * smax if smax > 0 else np.zeros(s.shape, bool)
    var = np.sum((vt[keep] / s[keep, None]) ** 2, 0) if keep.any() else np.full(n, np.inf)
    se = np.sqrt(s2 * var) if s2 > 0 else np.zeros(n)
    # Robust (sandwich, HC0) standard errors: (J^T J)^+ J^T diag(r^2) J (J^T J)^+. The
    # classical ones assume the residual is the same small noise at every pixel; where a few
    # pixels carry most of it (silhouettes where the back ends differ) they are too small.
    robust = None
    if meat is not None and keep.any():
        bread = (vt[keep].T / s[keep] ** 2) @ vt[keep]
        cov = bread @ np.asarray(meat, np.float64) @ bread
        robust = np.sqrt(np.maximum(np.diag(cov), 0.0))
    for i, name in enumerate(names):
        if se[i] > STANDARD_ERROR_MAX:
            unident.setdefault(name, f"standard error {se[i]:.2g} in log(p) given the residual "
                               f"(> {STANDARD_ERROR_MAX})")
    return {
        "names": list(names),
        "singular_values": [float(x) for x in s],
        "singular_value_ratios": [float(x / smax) if smax > 0 else 0.0 for x in s],
        "condition_number": float(smax / s.min()) if s.size and s.min() > 0 else math.inf,
        "column_norms": {k: float(c) for k, c in zip(names, col)},
        "column_norms_relative": {k: float(c) for k, c in zip(names, rel_col)},
        "standard_errors": {k: float(e) for k, e in zip(names, se)},
        "standard_errors_robust": None if robust is None else
        {k: float(e) for k, e in zip(names, robust)},
        "unidentifiable": list(unident),
        "reasons": unident,
        "degenerate": degenerate,
        "column_rtol": COLUMN_RTOL,
        "singular_rtol": SINGULAR_RTOL,
        "standard_error_max": STANDARD_ERROR_MAX,
    }


def stall(decrease: float, gn_step, loss_init: float, loss_final: float, names: tuple,
          standard_errors=None) -> str | None:
    """One line saying how a fit that its solver called successful stopped short of a
    minimum, or None. decrease: the share of the loss one Gauss-Newton step would remove;
    gn_step [n]: |that step| in u per parameter; standard_errors [n] (in u, from
    `identifiability`): a step within STALL_SIGMA of them is below the noise floor."""
    removable = decrease * loss_final / loss_init if loss_init > 0 else 0.0
    gn_step = np.abs(np.asarray(gn_step, np.float64))
    if decrease > STALL_SHARE and removable > STALL_FLOOR:
        # a solver that stopped where a linear model still promises most of the loss away
        # (Nelder-Mead's simplex collapsing, say) has not found a minimum
        return (f"stalled: stopped at loss {loss_final:.4g}, of which one Gauss-Newton "
                f"step would remove {100 * decrease:.0f}%")
    if gn_step.size:
        se = np.zeros_like(gn_step) if standard_errors is None else \
            np.nan_to_num(np.asarray(standard_errors, np.float64), nan=0.0, posinf=0.0)
        excess = gn_step / np.maximum(STALL_STEP, STALL_SIGMA * se)
        worst = int(np.argmax(excess))
        if excess[worst] > 1.0:
            return (f"stalled: stopped at loss {loss_final:.4g}, where one Gauss-Newton "
                    f"step would still move {names[worst]} by {100 * gn_step[worst]:.2g}%")
    return None
