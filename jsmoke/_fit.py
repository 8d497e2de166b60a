"""Fitting the model's parameters to target images with optimistix: the solve.

The unknowns are a few scalars (`Params`); everything else about a frame was computed once
by `prepare`. The residual is `render_stack(params) - targets` over all pixels of all K
prepared frames (frames x views), flattened. A fitted parameter p is solved for as
u = log(p / p_init): positive by construction and O(1) whatever p's units, so one set of
tolerances serves density (~0.02) and scao_gain (~3) alike. Frozen parameters stay at their
initial values.

The solve is one jit-compiled `lax.while_loop` around the solver's own `init` / `step` /
`terminate` (what `optimistix.least_squares` runs, less the adjoint we don't need), so that
the loss after every step is recorded in the loop's carry. With progress asked for, the
host runs the loop in chunks and reports each chunk's steps as they come; the program holds
no host callback, so JAX's persistent cache keeps it between runs. Targets, the start and
the prepared frames are traced arguments: a new target, a new start, or another scene of
the same shapes reuses the compiled executable.

At the solution, `_identify` reads the Jacobian: which parameters the images constrain,
and whether the solver stalled. `auto_freeze` refits with the unconstrained ones frozen at
their initial values, and says so.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax import lax

from . import _cache, _sharding
from ._executables import compiled
from ._frame import Prepared, RenderConfig
from ._identify import SINGULAR_RTOL, identifiability, stall
from ._params import PARAM_NAMES, Params
from ._params import check_names as _check_names
from ._params import check_params as _check_params
from ._render import render_stack
from ._report import FitResult
from ._solvers import LEAST_SQUARES as _LEAST_SQUARES
from ._solvers import MAX_STEPS, SOLVERS

# Python-side trace counters: each increments only while JAX traces (= compiles) the
# function, so tests can assert that a new target does not recompile.
TRACE_COUNT = {"solve": 0, "jacobian": 0}

# The optimistix results a fit can end with, by name (optx.RESULTS's public attributes).
_RESULT_NAMES = ("successful", "nonlinear_max_steps_reached", "nonlinear_divergence",
                 "singular", "breakdown", "stagnation", "nonfinite", "max_steps_reached")


def result_name(item) -> str:
    """The name of an optimistix RESULTS item (host side)."""
    for name in _RESULT_NAMES:
        ref = getattr(optx.RESULTS, name, None)
        if ref is not None and bool(np.all(np.asarray(item == ref))):
            return name
    return "solver_error"


class FitError(ValueError):
    """Input a fit cannot start from (unknown names, bad start, wrong target shape); one
    line."""


def loss_of(residual) -> jax.Array:
    """The objective every solver sees: 0.5 * sum of squared residuals."""
    return 0.5 * jnp.sum(jnp.square(residual))


# --- parameters <-> the solver's unknowns --------------------------------------------------

def default_names(cfg: RenderConfig) -> tuple:
    """The parameters of the passes a scene builds (MODEL.md 5: model no more than the scene
    needs); whether the images constrain them is the Jacobian's to say. The lit gain only
    with blend = over or wboit: on the additive rung the smoke is density * rho_s (A_s sum
    kappa f phi + g I_L sum kappa f phi F lit), where density * A_s and density * g are all
    that the images see (MODEL.md 8.3). The bounce gain only where `[smoke] bounce` draws
    its term over meshes (MODEL.md 8.7)."""
    names = []
    if cfg.has_smoke:
        names.append("density")
        if cfg.has_shadow:
            names.append("softness")
        names.append("smoke_ambient")
        if cfg.blend in ("over", "wboit"):
            names.append("lit_gain")
        if cfg.bounce_px > 0 and cfg.has_mesh:
            # over a constant background the term is b rho_s (1 - T) bg, the ambient's
            # shape: only surfaces give it a shape of its own
            names.append("bounce_gain")
    if cfg.has_mesh:
        names += ["scao_ambient", "scao_gain", "scao_ridge"]
    return tuple(names)


def check_names(names: tuple) -> tuple:
    """The fitted parameters' names: at least one, each known, none twice (FitError)."""
    return _check_names(names, error=FitError)


def check_params(values: dict, where: str = "") -> dict[str, float]:
    """Validate a {name: value} dict of model parameters (FitError); plain floats out."""
    return _check_params(values, where, error=FitError)


def _to_params(u, scale, fit_index: tuple) -> Params:
    """p = p_init * exp(u) for the fitted parameters, p_init for the frozen ones."""
    logs = jnp.zeros_like(scale).at[jnp.asarray(fit_index, jnp.int32)].set(u)
    p = scale * jnp.exp(logs)
    return Params(*(p[i] for i in range(len(PARAM_NAMES))))


def _residual(u, scale, targets, frames, cfg: RenderConfig, fit_index: tuple,
              clip: bool = False):
    """sqrt(w) * (render - target), flattened. targets: (images [K, H, W, 3], sqrt of the
    per-pixel weights [K, H, W] or None); clip: the model is clipped to [0, 1] first, as an
    8-bit target was when it was written."""
    t, sw = targets
    if isinstance(frames, _sharding.ShardedFrames):  # several devices: see _sharding
        return _sharding.sharded_residual(_to_params(u, scale, fit_index), t, frames, cfg)
    img = render_stack(_to_params(u, scale, fit_index), frames, cfg)
    return weighted_residual(img, t, sw, clip, jnp).reshape(-1)


def weighted_residual(img, target, sqrt_weight, clip: bool, xp=jnp):
    """sqrt(w)[..., None] * (clip(img) - target) for images [..., H, W, 3]; xp: jax.numpy in
    the solve, numpy (float64) for the host's loss checks."""
    if clip:
        img = xp.clip(img, 0.0, 1.0)
    r = img - target
    return r if sqrt_weight is None else sqrt_weight[..., None] * r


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


def _state_loss(state, lsq: bool):
    """The loss at the solver's current iterate, where its state already holds it (saves a
    render per step); None where it doesn't."""
    f_info = getattr(state, "f_info", None)
    if lsq and hasattr(f_info, "residual"):
        return loss_of(f_info.residual)
    if not lsq and hasattr(f_info, "f"):
        return f_info.f
    return None


# The solve is one compiled program without a host callback (JAX keeps no program with
# one in its persistent cache, so a callback for progress would cost its compile on every
# run). It runs the solver's loop from the start, or, with `resume`, from the carry of an
# earlier call (the start not computed), until the solve stops or `until` steps are done.
# Without progress one call runs the whole loop; with progress the host runs it in chunks
# and reports each chunk's steps between calls. Each step is the same compiled loop body
# either way, so chunks change no bit of the result. The carry: (u, steps done, the solver
# state's arrays, terminate flag, result, losses [C+1], step sizes [C+1], u after each step
# [C+1, n]); entry 0 is the start, NaN past the steps done.

def _problem(cfg, fit_index, solver_name, rtol, atol, clip):
    """(lsq, solver, fn, options, tags, residual): the solver and the function it sees."""
    lsq = solver_name in _LEAST_SQUARES
    solver = make_solver(solver_name, rtol, atol)

    def residual(u, a):
        return _residual(u, *a, cfg, fit_index, clip)

    if lsq:
        fn = lambda u, a: (residual(u, a), None)
        options = {"jac": "fwd"}  # forward mode: few unknowns, many residuals
    else:
        fn = lambda u, a: (loss_of(residual(u, a)), None)
        options = {}
    return lsq, solver, fn, options, frozenset(), residual


def _start(problem, u0, args, capacity: int):
    """(the carry at the start u0, the static half of the solver's state)."""
    lsq, solver, fn, options, tags, residual = problem
    # the solver's output structure from the start's own residual (what fn returns: the
    # residual, or its loss, and no aux), not from a trace of fn of its own: each trace of
    # fn is a render's, and the start is traced up to three times in a first fit
    r0 = residual(u0, args)
    loss0 = loss_of(r0)
    f0 = r0 if lsq else loss0
    f_struct, aux_struct = jax.ShapeDtypeStruct(f0.shape, f0.dtype), None
    state = solver.init(fn, u0, args, options, f_struct, aux_struct, tags)
    dyn0, static = eqx.partition(state, eqx.is_array)
    nan = jnp.full((capacity + 1,), jnp.nan, loss0.dtype)
    losses = nan.at[0].set(loss0)
    sizes = nan.at[0].set(0.0)
    path = jnp.full((capacity + 1,) + u0.shape, jnp.nan, u0.dtype).at[0].set(u0)
    term0, res0 = solver.terminate(fn, u0, args, options, state, tags)
    return (u0, jnp.array(0), dyn0, term0, res0, losses, sizes, path), static


def _solve_start(u0, scale, targets, frames, *, cfg, fit_index, solver_name, rtol, atol,
                 capacity, clip):
    """The carry at the start (for its shapes: `jax.eval_shape`)."""
    problem = _problem(cfg, fit_index, solver_name, rtol, atol, clip)
    return _start(problem, u0, (scale, targets, frames), capacity)[0]


def _solve(u0, scale, targets, frames, max_steps, until, resume, carry_in, *, cfg,
           fit_index, solver_name, rtol, atol, capacity, clip):
    """Solver steps from u0 (resume False) or from carry_in (resume True) while the solve
    goes on and fewer than `until` steps are done. max_steps, until (<= capacity, the static
    length of the history), resume: traced; carry_in: a carry of an earlier call, or one of
    the same shapes when resume is False. Returns (carry, whether the solve goes on, u as
    the solver reports it, the result as it stands)."""
    TRACE_COUNT["solve"] += 1
    problem = _problem(cfg, fit_index, solver_name, rtol, atol, clip)
    lsq, solver, fn, options, tags, residual = problem
    args = (scale, targets, frames)
    # the static half of the solver's state, traced only (its arrays come in the carry)
    _, static = eqx.filter_eval_shape(lambda: _start(problem, u0, args, capacity))

    def loss_at(u, st):
        v = _state_loss(st, lsq)
        return loss_of(residual(u, args)) if v is None else v

    # resuming skips the start (a render and the solver's init)
    carry = jax.lax.cond(resume, lambda: carry_in,
                         lambda: _start(problem, u0, args, capacity)[0])

    def going(c):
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
        return (new_u, k + 1, new_dyn, term, res, losses.at[k + 1].set(loss),
                sizes.at[k + 1].set(size), path.at[k + 1].set(new_u))

    carry = jax.lax.while_loop(lambda c: going(c) & (c[1] < until), body, carry)
    u, k, dyn, term, res, _, _, _ = carry
    res = optx.RESULTS.where((res == optx.RESULTS.successful) & ~term,
                             optx.RESULTS.nonlinear_max_steps_reached, res)
    u, _, _ = solver.postprocess(fn, u, None, args, options, eqx.combine(static, dyn), tags,
                                 res)
    return carry, going(carry), u, res


# With progress, each call of the loop runs about this long (seconds), so that the steps
# are reported as they come without a call per step where steps are short.
PROGRESS_SECONDS = 0.25


def _jacobian(u, scale, targets, frames, *, cfg, fit_index, clip):
    """Scaled Jacobian dr/du at u: column norms, singular values and right singular vectors,
    the share of the loss that one Gauss-Newton step would remove, that step [n] over
    the constrained directions (singular values >= SINGULAR_RTOL of the largest), and
    J^T diag(r^2) J [n, n] for the robust (sandwich) standard errors."""
    TRACE_COUNT["jacobian"] += 1

    def f(v):
        r = _residual(v, scale, targets, frames, cfg, fit_index, clip)
        return r, r

    jac, r = jax.jacfwd(f, has_aux=True)(u)
    uu, s, vt = jnp.linalg.svd(jac, full_matrices=False)
    # the products in full float32 on every device (JAX's default lets a GPU round a float32
    # matrix product's inputs to TF32, 10 bits, which the standard errors would carry)
    dot = lambda a, b: jnp.matmul(a, b, precision=lax.Precision.HIGHEST)
    ur = dot(uu.T, r)
    # share of the loss a Gauss-Newton step from u would remove: ~0 at a minimum
    decrease = jnp.sum(jnp.square(ur)) / jnp.maximum(jnp.sum(jnp.square(r)), 1e-30)
    keep = s >= SINGULAR_RTOL * jnp.max(s)
    step = -dot(vt.T, jnp.where(keep, ur / jnp.where(keep, s, 1.0), 0.0))
    # the sandwich's meat J^T diag(r^2) J [n, n]: how the residuals actually spread
    jr = jac * r[:, None]
    return jnp.sqrt(jnp.sum(jnp.square(jac), 0)), s, vt, decrease, step, dot(jr.T, jr)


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


def _check_weights(prepared: Prepared, weights) -> np.ndarray:
    w = np.asarray(weights, np.float32)
    cfg = prepared.cfg
    want = (prepared.count, cfg.height, cfg.width)
    if w.ndim == 2 and prepared.count == 1:
        w = w[None]
    if w.shape != want:
        raise FitError(f"weights: expected shape {want}, got {tuple(w.shape)}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise FitError("weights must be finite and >= 0")
    if not np.any(w > 0):
        raise FitError("weights: every pixel has weight 0")
    return w


def fit(prepared: Prepared, targets, names: tuple | list | None = None,
        init: dict | None = None, truth: dict | None = None, *, solver: str = "lm",
        max_steps: int | None = None, rtol: float = 1e-5, atol: float = 1e-4,
        progress: Callable[[int, float, float], None] | None = None,
        auto_freeze: bool = True, devices=None, weights=None,
        clip_model: bool = False) -> FitResult:
    """Fit the parameters `names` of a prepared scene to `targets` [K, H, W, 3] linear RGB
    (K = prepared.count, frames x views in prepared order); names None: `default_names`,
    the parameters of the passes the scene builds.

    init: start values, any subset of PARAM_NAMES (the rest from the scene's [params]);
    a fitted parameter must start > 0 (it moves by a factor, u = log(p / p_init)).
    truth: known parameters (any subset), for `relative_error`. solver: one of SOLVERS.
    max_steps: the step budget (default MAX_STEPS[solver]). rtol, atol: the solver's
    tolerances on the scaled unknowns u and on the residuals.
    progress(step, loss, step_size) is called for each solver step, a chunk of steps at a
    time (about PROGRESS_SECONDS a chunk; the result is the same without it). auto_freeze
    (on by default, as in `jsmoke fit`): refit with the parameters found unidentifiable, and
    confirmed so by the images, frozen at their initial values (the report says which);
    off: an unidentifiable parameter makes the fit "unidentifiable", not converged.
    devices: None for all of jax.devices(), an int n for the first n, or a list of jax
    devices; the K items are split across them (at most K of them; see _sharding).
    With one device there is no mesh: the single-device fit, unchanged. weights: per-pixel
    weights [K, H, W] (>= 0) on the squared residual, e.g. a target's alpha with its clipped
    pixels at 0 (`jsmoke._io.residual_weights`); clip_model: compare the model clipped to
    [0, 1], as an 8-bit target was clipped when it was written (`jsmoke._io.model_clip`).
    Both need a single device."""
    _cache.enable()
    if solver not in SOLVERS:
        raise FitError(f"unknown solver {solver!r} (known: {', '.join(SOLVERS)})")
    max_steps = MAX_STEPS[solver] if max_steps is None else max_steps
    if int(max_steps) < 1:
        raise FitError(f"max_steps must be >= 1, got {max_steps}")
    names = check_names(default_names(prepared.cfg) if names is None else tuple(names))
    start = {k: float(getattr(prepared.scene.params, k)) for k in PARAM_NAMES}
    start.update(check_params(init or {}, "init: "))
    truth = None if truth is None else check_params(truth, "truth: ")
    for n in names:
        if start[n] == 0:
            raise FitError(f"init: cannot fit {n} from 0 (it is solved for as a factor of its "
                           "start); give a positive start")
    t = _check_targets(prepared, targets)
    w = None if weights is None else _check_weights(prepared, weights)

    devs = _sharding.frame_devices(devices, prepared.count)
    if len(devs) > 1 and (w is not None or clip_model):
        raise FitError("weights and clip_model need a single device (devices=1)")
    sharded = _sharding.shard_frames(prepared.frames, devs) if len(devs) > 1 else None
    t = (t, w, bool(clip_model))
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
    if not res.converged:
        # the identifiability verdict of a pass that failed (stalled, singular, non-finite,
        # out of steps) is not trusted: a large residual makes parameters look
        # unconstrained, and freezing them at their starts would hide the failure
        return res
    ident = res.identifiability
    directions = {d["freeze"]: d["direction"] for d in ident.get("degenerate", ())}
    flagged = tuple(n for n in names if n in ident.get("unidentifiable", ()) or n in directions)
    if not flagged:
        return res
    drop, kept_back = confirm_freezes(prepared, t, res, flagged, directions)
    first = {"fitted": list(names), "num_steps": res.num_steps, "loss_final": res.loss_final,
             "converged": res.converged, "params_fit": res.params_fit,
             "unidentifiable": list(flagged), "frozen_confirmed": list(drop),
             "freeze_undone": kept_back, "seconds_solve": res.seconds_solve,
             "failure": res.failure, "identifiability": ident}
    if not drop:
        # the images do depend on every flagged parameter: nothing may be frozen, and the
        # flagged ones are still not pinned: say so, as without auto_freeze
        res.converged = False
        res.result = "unidentifiable"
        res.failure = (f"{', '.join(flagged)} not pinned by the images, yet the images change "
                       "with them (no freeze confirmed)")
        res.first_pass = first
        return res
    keep = tuple(n for n in names if n not in drop)
    if not keep:
        res.auto_frozen = drop
        res.converged = False
        res.failure = f"no parameter is identifiable ({', '.join(drop)})"
        return res
    # the refit starts where the first pass ended (frozen parameters at their start)
    start2 = dict(start)
    start2.update({n: res.params_fit[n] for n in keep})
    res2 = _fit_once(prepared, t, keep, start2, truth, solver, int(max_steps), rtol, atol,
                     progress, sharded, loss_scale=res.loss_init)
    res2.params_init = dict(start)
    res2.auto_frozen = drop
    res2.first_pass = first
    res2.identifiability["frozen"] = list(res2.frozen)
    res2.identifiability["auto_frozen"] = list(drop)
    res2.seconds_compile += res.seconds_compile
    unident = [n for n in keep if n in res2.identifiability.get("unidentifiable", ())]
    if res2.converged and unident:
        res2.converged = False
        res2.result = "unidentifiable"
        res2.failure = f"after freezing {', '.join(drop)}: {', '.join(unident)} not pinned"
    worse = worse_than(res2.loss_final, res.loss_final, res.loss_init)
    if res2.converged and worse:
        res2.converged = False
        res2.result = "worse"
        res2.failure = (f"the refit ended at loss {res2.loss_final:.6g}, above the first "
                        f"pass's {res.loss_final:.6g}")
    return res2


# A parameter the Jacobian flags on its own is frozen only if the images agree: moving it
# by a factor FREEZE_FACTOR from the solution changes the loss by at most FREEZE_LOSS_RTOL
# of the final loss (plus float32 rounding, FREEZE_LOSS_ATOL of the starting loss). A
# parameter the images do depend on is not frozen, however large its standard error.
FREEZE_FACTOR = 2.0
FREEZE_LOSS_RTOL = 1e-3
FREEZE_LOSS_ATOL = 1e-7


def _loss_at(prepared, targets, params: dict) -> float:
    """The fit's loss at `params`, on the host: targets as `_fit_once` takes them."""
    from ._render import render_params
    t, weights, clip = targets
    img = render_params(prepared, params).astype(np.float64)
    r = weighted_residual(img, t, None if weights is None else np.sqrt(weights), clip, np)
    return 0.5 * float(np.sum(r * r))


def confirm_freezes(prepared, targets, res, flagged: tuple, directions: dict):
    """(confirmed, undone): which flagged parameters the images let be frozen.

    A parameter flagged by its Jacobian column (~0) or by its standard error (above the
    bar, given the residual left) is moved by FREEZE_FACTOR from the solution; it is frozen
    only when the loss does not change beyond FREEZE_LOSS_RTOL. A parameter that carries a
    near-null singular direction of the Jacobian (below SINGULAR_RTOL of the largest, at a
    converged solution), alone or in a degenerate combination (`directions`), is frozen:
    moving it alone changes the images through the direction's other members, and the
    direction is curved in u, so no single step tests it."""
    base = _loss_at(prepared, targets, res.params_fit)
    tol = FREEZE_LOSS_RTOL * base + FREEZE_LOSS_ATOL * res.loss_init
    confirmed, undone = [], {}
    reasons = res.identifiability.get("reasons", {})
    for n in flagged:
        if n in directions or reasons.get(n, "").startswith("a singular value"):
            confirmed.append(n)     # structural: a near-null direction of the Jacobian
            continue
        p = dict(res.params_fit)
        p[n] = p[n] * FREEZE_FACTOR
        moved = _loss_at(prepared, targets, p)
        if abs(moved - base) <= tol:
            confirmed.append(n)
        else:
            undone[n] = f"loss {base:.6g} -> {moved:.6g} at x{FREEZE_FACTOR:g}"
    return tuple(confirmed), undone


def worse_than(loss: float, best: float, loss_init: float) -> bool:
    """A loss above one already reached (beyond float32 rounding of the loss)."""
    return loss > best + FREEZE_LOSS_RTOL * best + FREEZE_LOSS_ATOL * loss_init


def _fit_once(prepared, targets, names, start, truth, solver, max_steps, rtol, atol,
              progress, sharded: _sharding.ShardedFrames | None = None,
              loss_scale: float | None = None) -> FitResult:
    cfg = prepared.cfg
    fit_index = tuple(PARAM_NAMES.index(n) for n in names)
    frozen = tuple(n for n in PARAM_NAMES if n not in names)
    scale = jnp.asarray([start[k] for k in PARAM_NAMES], jnp.float32)
    u0 = jnp.zeros((len(names),), jnp.float32)
    images, weights, clip = targets
    tj = (jnp.asarray(images), None if weights is None else jnp.sqrt(jnp.asarray(weights)))
    frames = prepared.frames
    if sharded is not None:
        tj, frames = (_sharding.shard_targets(images, sharded), None), sharded
        scale, u0 = _sharding.replicate((scale, u0), sharded)
    # residuals that count: 3 a pixel of non-zero weight
    num_residuals = int(images.size if weights is None else 3 * np.count_nonzero(weights))
    # the history's length is static: round it up so that most max_steps share one compile
    capacity = max(64, 1 << (max_steps - 1).bit_length())
    static = dict(cfg=cfg, fit_index=fit_index, solver_name=solver, rtol=float(rtol),
                  atol=float(atol), capacity=capacity, clip=clip)
    limit = jnp.asarray(max_steps, jnp.int32)
    # the first call's carry_in is a stand-in of the carry's shapes (not read: resume False)
    shapes = jax.eval_shape(functools.partial(_solve_start, **static), u0, scale, tj, frames)
    # host zeros, put on the device as they are: jnp.zeros compiles one small program
    # per distinct shape (0.4 s of the default scene's first fit)
    blank = jax.device_put(jax.tree.map(lambda a: np.zeros(a.shape, a.dtype), shapes))
    if sharded is not None:
        blank = _sharding.replicate(blank, sharded)
    args = (u0, scale, tj, frames, limit, limit, jnp.asarray(False), blank)
    solve, t_compile = compiled("solve", _solve, args, static)

    t0 = time.perf_counter()
    if progress is None:   # the whole loop in one call
        carry, _, u, code = solve(*args)
    else:
        done, chunk, resume, carry = 0, 1, False, blank
        while True:
            t_call = time.perf_counter()
            until = jnp.asarray(min(done + chunk, max_steps), jnp.int32)
            carry, going, u, code = solve(u0, scale, tj, frames, limit, until,
                                          jnp.asarray(resume), carry)
            k_now, going = int(carry[1]), bool(going)
            losses_now, sizes_now = np.asarray(carry[5]), np.asarray(carry[6])
            for i in range(done + 1, k_now + 1):
                progress(i, float(losses_now[i]), float(sizes_now[i]))
            if not going or k_now >= max_steps or k_now == done:
                break
            # the next call runs about PROGRESS_SECONDS at the pace of this one
            per_step = (time.perf_counter() - t_call) / (k_now - done)
            chunk = max(1, int(PROGRESS_SECONDS / max(per_step, 1e-6)))
            done, resume = k_now, True
            if sharded is not None:
                # on a mesh the compiler may lay out the carry it returns unlike the one it
                # takes (replicated, as `blank`): move it back before the next call
                carry = jax.device_put(carry, solve.input_shardings[0][7])
    jax.block_until_ready(u)
    t_solve = time.perf_counter() - t0
    _, k, _, _, _, losses, sizes, path = carry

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
    result = result_name(code)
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
        msg = optx.RESULTS[code].splitlines()[0]
        failure = f"solver stopped: {result}: {msg}"
    elif loss_final > loss_init:
        failure = f"diverged: loss rose from {loss_init:.4g} to {loss_final:.4g}"
        result = "diverged"

    ident = {"error": "not computed (non-finite solution)"}
    if failure is None or result != "nonfinite":
        jac_args = (jnp.asarray(u, jnp.float32), scale, tj, frames)
        jac, t_jac = compiled("jacobian", _jacobian, jac_args,
                               dict(cfg=cfg, fit_index=fit_index, clip=clip))
        t_compile += t_jac
        cols, s, vt, decrease, gn_step, meat = jac(*jac_args)
        ident = identifiability(cols, s, vt, names, loss_final, num_residuals, meat)
        ident["gauss_newton_decrease"] = float(decrease)
        gn_step = np.abs(np.asarray(gn_step, np.float64))
        ident["gauss_newton_step"] = {n: float(v) for n, v in zip(names, gn_step)}
        if failure is None:
            se = [ident["standard_errors"][n] for n in names]
            # the stall floor is relative to the whole fit's start: a refit starts at the
            # first pass's minimum, where float32 rounding alone is most of its loss
            scale = loss_init if loss_scale is None else max(loss_init, loss_scale)
            failure = stall(float(decrease), gn_step, scale, loss_final, names, se)
            if failure is not None:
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
        identifiability=ident, max_steps=max_steps, num_residuals=num_residuals,
        extra={} if sharded is None else {"devices": sharded.num_devices})
