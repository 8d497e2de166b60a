"""Fitting the model's parameters to target images with optimistix.

The unknowns are a few scalars (`Params`); everything else about a frame was computed once
by `prepare`. The residual is `render_stack(params) - targets` over all pixels of all K
prepared frames (frames x views), flattened. A fitted parameter p is solved for as
u = log(p / p_init): positive by construction and O(1) whatever p's units, so one set of
tolerances serves density (~0.02) and scao_gain (~3) alike. Frozen parameters stay at their
initial values.

The solve is one jit-compiled `lax.while_loop` around the solver's own `init` / `step` /
`terminate` (what `optimistix.least_squares` runs, less the adjoint we don't need), so that
the loss after every step is recorded in the loop's carry and reported to the terminal as it
happens. Targets, the start and the prepared frames are traced arguments: a new target, a
new start, or another scene of the same shapes reuses the compiled executable.

At the solution, the Jacobian of the residual with respect to u (jax.jacfwd; it has as many
columns as fitted parameters) tells which parameters the images constrain: a column that is
~0 relative to the largest, or a singular direction ~0 relative to the largest singular
value, names a parameter (or a combination) as unidentifiable. `auto_freeze` refits with
those frozen at their initial values, and says so.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from . import _sharding
from ._render import Params, Prepared, RenderConfig, render_stack
from ._scene import PARAM_NAMES

SOLVERS = ("lm", "gn", "dogleg", "bfgs", "nelder-mead")
_LEAST_SQUARES = ("lm", "gn", "dogleg")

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

# Python-side trace counters: each increments only while JAX traces (= compiles) the
# function, so tests can assert that a new target does not recompile.
TRACE_COUNT = {"solve": 0, "jacobian": 0}

_RESULT_NAMES = {int(item._value): name for name, item in optx.RESULTS._name_to_item.items()}


class FitError(ValueError):
    """Input a fit cannot start from (unknown names, bad start, wrong target shape); one
    line."""


def loss_of(residual) -> jax.Array:
    """The objective every solver sees: 0.5 * sum of squared residuals."""
    return 0.5 * jnp.sum(jnp.square(residual))


# --- parameters <-> the solver's unknowns --------------------------------------------------

def check_names(names: tuple) -> tuple:
    """The fitted parameters' names: at least one, each known, none twice (FitError)."""
    if not names:
        raise FitError("no parameters to fit")
    for n in names:
        if n not in PARAM_NAMES:
            raise FitError(f"unknown parameter {n!r} (known: {', '.join(PARAM_NAMES)})")
    if len(set(names)) != len(names):
        raise FitError(f"parameter named twice in {', '.join(names)}")
    return names


def check_params(values: dict, where: str = "") -> dict[str, float]:
    """Validate a {name: value} dict of model parameters; returns plain floats."""
    out = {}
    for k, v in values.items():
        if k not in PARAM_NAMES:
            raise FitError(f"{where}unknown parameter {k!r} (known: {', '.join(PARAM_NAMES)})")
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise FitError(f"{where}parameter {k} must be a number, got {v!r}") from None
        if not math.isfinite(v):
            raise FitError(f"{where}parameter {k} must be finite, got {v}")
        if v < 0 or (k == "softness" and v == 0):
            raise FitError(f"{where}parameter {k} must be {'> 0' if k == 'softness' else '>= 0'},"
                           f" got {v}")
        out[k] = v
    return out


def _to_params(u, scale, fit_index: tuple) -> Params:
    """p = p_init * exp(u) for the fitted parameters, p_init for the frozen ones."""
    logs = jnp.zeros_like(scale).at[jnp.asarray(fit_index, jnp.int32)].set(u)
    p = scale * jnp.exp(logs)
    return Params(*(p[i] for i in range(len(PARAM_NAMES))))


def _residual(u, scale, targets, frames, cfg: RenderConfig, fit_index: tuple):
    if isinstance(frames, _sharding.ShardedFrames):  # several devices: see _sharding
        return _sharding.sharded_residual(_to_params(u, scale, fit_index), targets, frames, cfg)
    return (render_stack(_to_params(u, scale, fit_index), frames, cfg) - targets).reshape(-1)


# --- the compiled solve --------------------------------------------------------------------

def make_solver(name: str, rtol: float, atol: float):
    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if name == "gn":
        return optx.GaussNewton(rtol=rtol, atol=atol)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    if name == "nelder-mead":
        # u0 = 0: the default simplex (2.5e-4 wide there) would start far too small
        return optx.NelderMead(rtol=rtol, atol=atol, adelta=0.3)
    raise FitError(f"unknown solver {name!r} (known: {', '.join(SOLVERS)})")


_progress_sink: list = [None]   # the callback of the fit now running (not part of the trace)


def _emit(step, loss, step_size):
    cb = _progress_sink[0]
    if cb is not None:
        cb(int(step), float(loss), float(step_size))


def _state_loss(state, lsq: bool):
    """The loss at the solver's current iterate, where its state already holds it (saves a
    render per step); None where it doesn't."""
    f_info = getattr(state, "f_info", None)
    if lsq and hasattr(f_info, "residual"):
        return loss_of(f_info.residual)
    if not lsq and hasattr(f_info, "f"):
        return f_info.f
    return None


def _solve(u0, scale, targets, frames, max_steps, *, cfg, fit_index, solver_name, rtol, atol,
           capacity):
    """The whole solve, traced once: returns (u, num_steps, result index, losses [C+1],
    step sizes [C+1], u after each step [C+1, n]); entry 0 is the start, NaN past num_steps.
    max_steps is traced (<= capacity, the static length of the history)."""
    TRACE_COUNT["solve"] += 1
    lsq = solver_name in _LEAST_SQUARES
    solver = make_solver(solver_name, rtol, atol)
    args = (scale, targets, frames)

    def residual(u, a):
        return _residual(u, *a, cfg, fit_index)

    if lsq:
        fn = lambda u, a: (residual(u, a), None)
        options = {"jac": "fwd"}  # forward mode: few unknowns, many residuals
    else:
        fn = lambda u, a: (loss_of(residual(u, a)), None)
        options = {}
    tags = frozenset()
    f_struct, aux_struct = jax.eval_shape(fn, u0, args)
    state = solver.init(fn, u0, args, options, f_struct, aux_struct, tags)
    dyn0, static = eqx.partition(state, eqx.is_array)

    def loss_at(u, st):
        v = _state_loss(st, lsq)
        return loss_of(residual(u, args)) if v is None else v

    loss0 = loss_of(residual(u0, args))
    nan = jnp.full((capacity + 1,), jnp.nan, loss0.dtype)
    losses = nan.at[0].set(loss0)
    sizes = nan.at[0].set(0.0)
    path = jnp.full((capacity + 1,) + u0.shape, jnp.nan, u0.dtype).at[0].set(u0)
    term0, res0 = solver.terminate(fn, u0, args, options, state, tags)

    def cond(c):
        _, k, _, term, res, losses, _, _ = c
        return (~term) & (res == optx.RESULTS.successful) & (k < max_steps) \
            & jnp.isfinite(losses[k])

    def body(c):
        u, k, dyn, _, _, losses, sizes, path = c
        st = eqx.combine(static, dyn)
        new_u, new_st, _ = solver.step(fn, u, args, options, st, tags)
        term, res = solver.terminate(fn, new_u, args, options, new_st, tags)
        finite = jnp.all(jnp.isfinite(new_u))
        res = optx.RESULTS.where(finite, res, optx.RESULTS.nonfinite)
        new_dyn, new_static = eqx.partition(new_st, eqx.is_array)
        assert eqx.tree_equal(static, new_static) is True
        loss = loss_at(new_u, new_st)
        size = jnp.sqrt(jnp.sum(jnp.square(new_u - u)))
        # ordered effects are single-device only; on a mesh the loop's own sequence orders
        # the callbacks
        jax.debug.callback(_emit, k + 1, loss, size,
                           ordered=not isinstance(frames, _sharding.ShardedFrames))
        return (new_u, k + 1, new_dyn, term, res, losses.at[k + 1].set(loss),
                sizes.at[k + 1].set(size), path.at[k + 1].set(new_u))

    carry = (u0, jnp.array(0), dyn0, term0, res0, losses, sizes, path)
    u, k, dyn, term, res, losses, sizes, path = jax.lax.while_loop(cond, body, carry)
    res = optx.RESULTS.where((res == optx.RESULTS.successful) & ~term,
                             optx.RESULTS.nonlinear_max_steps_reached, res)
    u, _, _ = solver.postprocess(fn, u, None, args, options, eqx.combine(static, dyn), tags, res)
    return u, k, res._value, losses, sizes, path


def _jacobian(u, scale, targets, frames, *, cfg, fit_index):
    """Scaled Jacobian dr/du at u: column norms, singular values and right singular vectors,
    the share of the loss that one Gauss-Newton step would remove, and that step [n] over
    the constrained directions (singular values >= SINGULAR_RTOL of the largest)."""
    TRACE_COUNT["jacobian"] += 1

    def f(v):
        r = _residual(v, scale, targets, frames, cfg, fit_index)
        return r, r

    jac, r = jax.jacfwd(f, has_aux=True)(u)
    uu, s, vt = jnp.linalg.svd(jac, full_matrices=False)
    # share of the loss a Gauss-Newton step from u would remove: ~0 at a minimum
    decrease = jnp.sum(jnp.square(uu.T @ r)) / jnp.maximum(jnp.sum(jnp.square(r)), 1e-30)
    keep = s >= SINGULAR_RTOL * jnp.max(s)
    step = -vt.T @ jnp.where(keep, (uu.T @ r) / jnp.where(keep, s, 1.0), 0.0)
    return jnp.sqrt(jnp.sum(jnp.square(jac), 0)), s, vt, decrease, step


_COMPILED: dict = {}
_COMPILED_MAX = 32   # executables kept (each holds a compiled scene); oldest dropped first


def _shape_key(tree):
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((tuple(x.shape), str(x.dtype)) for x in leaves)


def _compiled(kind: str, fun, args, static: dict):
    """A compiled executable for `fun(*args, **static)`, built once per shapes and statics.
    Returns (compiled, seconds spent compiling now: 0.0 when it came from the cache)."""
    key = (kind, _shape_key(args), tuple(sorted(static.items())))
    hit = _COMPILED.get(key)
    if hit is not None:
        return hit, 0.0
    t0 = time.perf_counter()
    exe = jax.jit(lambda *a: fun(*a, **static)).lower(*args).compile()
    while len(_COMPILED) >= _COMPILED_MAX:
        _COMPILED.pop(next(iter(_COMPILED)))
    _COMPILED[key] = exe
    return exe, time.perf_counter() - t0


# --- the result ----------------------------------------------------------------------------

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

    def summary(self) -> str:
        status = "converged" if self.converged else f"FAILED: {self.failure}"
        err = self.max_relative_error
        e = f", max relative error {err:.2e}" if err is not None else ""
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


# --- identifiability -----------------------------------------------------------------------

def identifiability(col_norms, singular, vt, names: tuple, loss: float = 0.0,
                    num_residuals: int = 0) -> dict:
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
        "unidentifiable": list(unident),
        "reasons": unident,
        "degenerate": degenerate,
        "column_rtol": COLUMN_RTOL,
        "singular_rtol": SINGULAR_RTOL,
        "standard_error_max": STANDARD_ERROR_MAX,
    }


# --- the entry point -----------------------------------------------------------------------

def _check_targets(prepared: Prepared, targets) -> np.ndarray:
    t = np.asarray(targets, np.float32)
    cfg = prepared.cfg
    want = (prepared.count, cfg.height, cfg.width, 3)
    if t.ndim == 3 and prepared.count == 1:
        t = t[None]
    if t.shape != want:
        raise FitError(f"targets: expected shape {want} (frames x views = {prepared.count}, "
                       f"{cfg.width}x{cfg.height} RGB), got {tuple(t.shape)}")
    if not np.all(np.isfinite(t)):
        raise FitError("targets hold NaN or inf")
    return t


def fit(prepared: Prepared, targets, names: tuple | list | None = None,
        init: dict | None = None, truth: dict | None = None, *, solver: str = "lm",
        max_steps: int = 50, rtol: float = 1e-5, atol: float = 1e-4,
        progress: Callable[[int, float, float], None] | None = None,
        auto_freeze: bool = False, devices=None) -> FitResult:
    """Fit the parameters `names` of a prepared scene to `targets` [K, H, W, 3] linear RGB
    (K = prepared.count, frames x views in prepared order).

    init: start values, any subset of PARAM_NAMES (the rest from the scene's [params]);
    a fitted parameter must start > 0 (it moves by a factor, u = log(p / p_init)).
    truth: known parameters (any subset), for `relative_error`. solver: one of SOLVERS.
    rtol, atol: the solver's tolerances on the scaled unknowns u and on the residuals.
    progress(step, loss, step_size) is called after each solver step. auto_freeze: refit
    with the parameters found unidentifiable frozen at their initial values (the report
    says which). devices: None for all of jax.devices(), an int n for the first n, or a list
    of jax devices; the K items are split across them (at most K of them; see _sharding).
    With one device there is no mesh: the single-device fit, unchanged."""
    if solver not in SOLVERS:
        raise FitError(f"unknown solver {solver!r} (known: {', '.join(SOLVERS)})")
    if int(max_steps) < 1:
        raise FitError(f"max_steps must be >= 1, got {max_steps}")
    names = check_names(tuple(PARAM_NAMES) if names is None else tuple(names))
    start = {k: float(getattr(prepared.scene.params, k)) for k in PARAM_NAMES}
    start.update(check_params(init or {}, "init: "))
    truth = None if truth is None else check_params(truth, "truth: ")
    for n in names:
        if start[n] == 0:
            raise FitError(f"init: cannot fit {n} from 0 (it is solved for as a factor of its "
                           "start); give a positive start")
    t = _check_targets(prepared, targets)

    devs = _sharding.frame_devices(devices, prepared.count)
    sharded = _sharding.shard_frames(prepared.frames, devs) if len(devs) > 1 else None
    res = _fit_once(prepared, t, names, start, truth, solver, int(max_steps), rtol, atol,
                    progress, sharded)
    if not auto_freeze:
        # a value for a parameter the images do not constrain is not a result: say so
        unident = [n for n in names if n in res.identifiability.get("unidentifiable", ())]
        if res.converged and unident:
            res.converged = False
            res.result = "unidentifiable"
            res.failure = (f"{', '.join(unident)} not constrained by the images (fit them "
                           "frozen, or with auto_freeze)")
        return res
    ident = res.identifiability
    drop = list(ident.get("unidentifiable", ())) + [d["freeze"] for d in
                                                    ident.get("degenerate", ())]
    drop = tuple(n for n in names if n in drop)
    if not drop:
        return res
    keep = tuple(n for n in names if n not in drop)
    if not keep:
        res.auto_frozen = drop
        res.converged = False
        res.failure = f"no parameter is identifiable ({', '.join(drop)})"
        return res
    first = {"fitted": list(names), "num_steps": res.num_steps, "loss_final": res.loss_final,
             "converged": res.converged, "params_fit": res.params_fit,
             "unidentifiable": list(drop), "seconds_solve": res.seconds_solve,
             "failure": res.failure, "identifiability": ident}
    res2 = _fit_once(prepared, t, keep, start, truth, solver, int(max_steps), rtol, atol,
                     progress, sharded)
    res2.auto_frozen = drop
    res2.first_pass = first
    res2.identifiability["frozen"] = list(res2.frozen)
    res2.identifiability["auto_frozen"] = list(drop)
    res2.seconds_compile += res.seconds_compile
    return res2


def _fit_once(prepared, targets, names, start, truth, solver, max_steps, rtol, atol,
              progress, sharded: _sharding.ShardedFrames | None = None) -> FitResult:
    cfg = prepared.cfg
    fit_index = tuple(PARAM_NAMES.index(n) for n in names)
    frozen = tuple(n for n in PARAM_NAMES if n not in names)
    scale = jnp.asarray([start[k] for k in PARAM_NAMES], jnp.float32)
    u0 = jnp.zeros((len(names),), jnp.float32)
    tj = jnp.asarray(targets)
    frames = prepared.frames
    if sharded is not None:
        tj, frames = _sharding.shard_targets(targets, sharded), sharded
        scale, u0 = _sharding.replicate((scale, u0), sharded)
    # the history's length is static: round it up so that most max_steps share one compile
    capacity = max(64, 1 << (max_steps - 1).bit_length())
    args = (u0, scale, tj, frames, jnp.asarray(max_steps, jnp.int32))
    static = dict(cfg=cfg, fit_index=fit_index, solver_name=solver, rtol=float(rtol),
                  atol=float(atol), capacity=capacity)
    solve, t_compile = _compiled("solve", _solve, args, static)

    _progress_sink[0] = progress
    try:
        t0 = time.perf_counter()
        u, k, code, losses, sizes, path = solve(*args)
        jax.block_until_ready(u)
        jax.effects_barrier()  # the progress callbacks have all run
        t_solve = time.perf_counter() - t0
    finally:
        _progress_sink[0] = None

    k = int(k)
    losses = np.asarray(losses, np.float64)[: k + 1]
    sizes = np.asarray(sizes, np.float64)[: k + 1]
    path = np.asarray(path, np.float64)[: k + 1]
    scale_np = np.asarray([start[n] for n in names], np.float64)
    u = np.asarray(u, np.float64)
    # a diverging solver can leave u finite but past exp's range (u ~ 800 after a wild
    # Gauss-Newton step): p is then inf, reported as non-finite below, not an OverflowError
    with np.errstate(over="ignore", invalid="ignore"):
        trajectory = [{n: float(v) for n, v in zip(names, scale_np * np.exp(row))}
                      for row in path]
        p_fit = dict(start)
        for n, ui in zip(names, u):
            p_fit[n] = float(start[n] * np.exp(ui)) if math.isfinite(ui) else float("nan")
    result = _RESULT_NAMES.get(int(code), str(int(code)))
    loss_init = float(losses[0])
    loss_final = float(losses[-1])

    failure = None
    finite_p = all(math.isfinite(p_fit[n]) for n in names)
    if not (finite_p and math.isfinite(loss_final)) or result == "nonfinite":
        bad = int(np.argmax(~np.isfinite(losses))) if not np.all(np.isfinite(losses)) else k
        failure = f"non-finite parameters or loss at step {bad}"
        result = "nonfinite"
    elif result == "nonlinear_max_steps_reached":
        last = np.abs(path[-1] - path[-2]) if k >= 1 else np.zeros(len(names))
        moving = [n for n, d, ui in zip(names, last, path[-1]) if d > atol + rtol * abs(ui)]
        failure = (f"max steps reached ({max_steps}) before the tolerances were met (loss "
                   f"{loss_init:.4g} -> {loss_final:.4g}"
                   + (f"; still moving: {', '.join(moving)}" if moving else "") + ")")
    elif result != "successful":
        msg = optx.RESULTS._index_to_message[int(code)].splitlines()[0]
        failure = f"solver stopped: {result}: {msg}"
    elif loss_final > loss_init:
        failure = f"diverged: loss rose from {loss_init:.4g} to {loss_final:.4g}"
        result = "diverged"

    ident = {"error": "not computed (non-finite solution)"}
    if failure is None or result != "nonfinite":
        jac_args = (jnp.asarray(u, jnp.float32), scale, tj, frames)
        jac, t_jac = _compiled("jacobian", _jacobian, jac_args,
                               dict(cfg=cfg, fit_index=fit_index))
        t_compile += t_jac
        cols, s, vt, decrease, gn_step = jac(*jac_args)
        ident = identifiability(cols, s, vt, names, loss_final, int(np.asarray(targets).size))
        ident["gauss_newton_decrease"] = float(decrease)
        gn_step = np.abs(np.asarray(gn_step, np.float64))
        ident["gauss_newton_step"] = {n: float(v) for n, v in zip(names, gn_step)}
        removable = float(decrease) * loss_final / loss_init if loss_init > 0 else 0.0
        worst = int(np.argmax(gn_step)) if gn_step.size else 0
        if failure is None and float(decrease) > STALL_SHARE and removable > STALL_FLOOR:
            # a solver that stopped where a linear model still promises most of the loss
            # away (Nelder-Mead's simplex collapsing, say) has not found a minimum
            failure = (f"stalled: stopped at loss {loss_final:.4g}, of which one Gauss-Newton "
                       f"step would remove {100 * float(decrease):.0f}%")
            result = "stalled"
        elif failure is None and gn_step.size and gn_step[worst] > STALL_STEP:
            failure = (f"stalled: stopped at loss {loss_final:.4g}, where one Gauss-Newton "
                       f"step would still move {names[worst]} by {100 * gn_step[worst]:.2g}%")
            result = "stalled"
    ident["frozen"] = list(frozen)
    ident["auto_frozen"] = []

    return FitResult(
        solver=solver, fitted=names, frozen=frozen, params_init=dict(start), params_fit=p_fit,
        params_true=truth, converged=failure is None, result=result, failure=failure,
        num_steps=k, loss_init=loss_init, loss_final=loss_final,
        seconds_compile=t_compile, seconds_solve=t_solve,
        history=[float(x) for x in losses], step_sizes=[float(x) for x in sizes],
        trajectory=trajectory,
        identifiability=ident, max_steps=max_steps, num_residuals=int(np.asarray(targets).size),
        extra={} if sharded is None else {"devices": sharded.num_devices})


def render_params(prepared: Prepared, params: dict) -> np.ndarray:
    """Render all K prepared frames at `params` (dict over PARAM_NAMES): [K, H, W, 3]."""
    from ._render import render_stack_jit
    p = Params.make(**check_params(params))
    return np.asarray(render_stack_jit(p, prepared.frames, prepared.cfg))


def perturbed(params: dict, names, factors) -> dict[str, float]:
    """params with params[n] *= factor for each fitted n (a start for a recovery test)."""
    out = dict(params)
    for n, f in zip(names, factors):
        out[n] = params[n] * float(f)
    return out
