"""Fitting (jsmoke._fit, `jsmoke fit`): recovery from JAX and GL targets, multi-frame and
multi-view fits, identifiability, one compile per scene shape, failures that say how.

GL tests skip with the reason when no OpenGL context can be made, except under CI=true,
where that fails them.
"""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from jsmoke._fit import TRACE_COUNT, FitError, fit
from jsmoke._identify import SINGULAR_RTOL
from jsmoke._params import PARAM_NAMES, perturbed
from jsmoke._prepare import prepare
from jsmoke._render import render_params
from jsmoke._scene import load_scene
from jsmoke.cli import main

SCENES = Path(__file__).resolve().parent / "scenes"

# Recovery bars. JAX targets are the model itself: only float32 rounding is left
# (the fits below reach ~1e-6), so 0.1% is the bar with room.
JAX_RTOL = 1e-3
# GL targets: the reference back end. With the rasterisers' coverage alike (silhouettes
# included) only float32 rounding of two implementations is left: the fits below reach
# 0.9e-5 to 7.8e-5 from both starts, so the same 0.1%.
GL_RTOL = 1e-3
MAX_STEPS = 50
# Every parameter starts 50% off the truth, alternately high and low, and the other way.
STARTS = ((1.5, 0.5, 1.5, 0.5, 1.5, 0.5, 1.5), (0.5, 1.5, 0.5, 1.5, 0.5, 1.5, 0.5))
# The parameters the tests' scenes draw: all but the bounce gain, which only `[smoke] bounce`
# draws (tests/test_bounce.py fits it).
DRAWN = tuple(n for n in PARAM_NAMES if n != "bounce_gain")
# The parameters these (additive) scenes fit: those drawn but the lit gain, which the
# additive rung cannot tell from density (density * A_s and density * g are what its images
# fix).
FITTED = tuple(n for n in DRAWN if n != "lit_gain")

# The default scene at test size, 96 px. GL-target fits reach 7.8e-5 here (and 1.4e-4 at
# 48 px, since the JAX rasteriser follows GL's edge rules; before, two silhouette pixels
# pulled scao_ridge 21% off at 48). Not 48: there the saturated-softness refit ends at a
# loss of 1.9e-13, float32's floor, where one Gauss-Newton step would remove 29% of it, and
# the stall test calls that a stall.
DEFAULT_SMALL = ["render.width=96", "render.height=96", "smoke.per_slot=24",
                 "light.shadow_map_size=64", "render.splat_bound=24"]
# The orbiting light of the thesis; 10 steps between frames so the two frames differ.
ORBIT = ["light.orbit={center=[0.0, 0.0, -0.7], radius=3.0, height=2.0, angular_speed=0.8}",
         "render.frames=2", "render.steps_per_frame=10"]

IN_CI = os.environ.get("CI", "").lower() == "true"


def truth_of(scene) -> dict:
    return {k: getattr(scene.params, k) for k in PARAM_NAMES}


class Case:
    """A prepared scene and its truth (module-scoped fixtures: prepare once)."""

    def __init__(self, path, overrides=()):
        self.scene = load_scene(path, list(overrides))
        self.prepared = prepare(self.scene)
        self.truth = truth_of(self.scene)
        self._jax = None

    @property
    def jax_targets(self):
        if self._jax is None:
            self._jax = render_params(self.prepared, self.truth)
        return self._jax

    def gl_targets(self):
        try:
            from jsmoke.gl import GLRenderer, gl_available
            ok, why = gl_available()
        except ImportError as e:
            ok, why = False, f"jsmoke.gl cannot be imported: {e}"
        if not ok:
            (pytest.fail if IN_CI else pytest.skip)(f"no OpenGL context: {why}")
        views = tuple(range(len(self.scene.cameras)))
        with GLRenderer() as gl:
            res = gl.render_scene(self.scene, self.truth, frames=self.scene.render.frames,
                                  views=views)
        frames = np.asarray(res.frames, np.float32)
        assert frames.shape == self.jax_targets.shape
        return frames


@pytest.fixture(scope="module")
def default_case():
    return Case(None, DEFAULT_SMALL)


@pytest.fixture(scope="module")
def softness_case():
    return Case(SCENES / "fit_softness.toml")


@pytest.fixture(scope="module")
def orbit_case():
    return Case(SCENES / "fit_softness.toml", ORBIT)


@pytest.fixture(scope="module")
def two_views_case():
    return Case(SCENES / "fit_two_views.toml")


@pytest.fixture(scope="module")
def smoke_only_case():
    return Case(SCENES / "fit_smoke_only.toml")


def assert_recovered(res, rtol, names=FITTED):
    assert res.converged, res.failure
    assert res.num_steps <= MAX_STEPS
    err = res.relative_error
    assert set(err) == set(names)
    bad = {k: v for k, v in err.items() if not v < rtol}
    assert not bad, f"relative errors above {rtol}: {bad} ({res.summary()})"


def fit_from(case, targets, factors, **kw):
    init = perturbed(case.truth, FITTED, factors)
    return fit(case.prepared, targets, FITTED, init, case.truth, max_steps=MAX_STEPS, **kw)


# --- recovery --------------------------------------------------------------------------------

@pytest.mark.parametrize("factors", STARTS)
def test_default_scene_jax_targets(default_case, factors):
    res = fit_from(default_case, default_case.jax_targets, factors, auto_freeze=True)
    assert res.auto_frozen == ()
    assert_recovered(res, JAX_RTOL)


def test_saturated_soft_weight_leaves_softness_unidentifiable():
    # The default scene with a hard-ish softness (0.04 units): the smoke lies ~2.6 units
    # behind the figure in light depth, so sigma((z_i + bias - z) / softness) is saturated
    # (0 or 1) at every fragment and softness does not reach the image. It must be named and
    # frozen, and the rest recovered.
    case = Case(None, DEFAULT_SMALL + ["params.softness=0.04"])
    res = fit_from(case, case.jax_targets, STARTS[0], auto_freeze=True)
    assert res.auto_frozen == ("softness",)
    assert "softness" in res.first_pass["unidentifiable"]
    assert res.identifiability["auto_frozen"] == ["softness"]
    assert_recovered(res, JAX_RTOL, [n for n in FITTED if n != "softness"])


@pytest.mark.parametrize("case", ["softness_case", "orbit_case", "two_views_case"])
@pytest.mark.parametrize("factors", STARTS)
def test_jax_targets_recovered(case, factors, request):
    c = request.getfixturevalue(case)
    res = fit_from(c, c.jax_targets, factors)
    assert not res.identifiability["unidentifiable"]
    assert_recovered(res, JAX_RTOL)


@pytest.mark.gl
@pytest.mark.parametrize("case", ["default_case", "softness_case", "orbit_case",
                                  "two_views_case"])
def test_gl_targets_recovered(case, request):
    c = request.getfixturevalue(case)
    targets = c.gl_targets()
    for factors in STARTS:
        res = fit_from(c, targets, factors)
        assert not res.identifiability["unidentifiable"]
        assert_recovered(res, GL_RTOL)


def test_multi_frame_and_multi_view_stack_all_images(orbit_case, two_views_case):
    assert orbit_case.prepared.frame_index == (0, 1)
    assert two_views_case.prepared.view_index == (0, 1)
    for c in (orbit_case, two_views_case):
        t = c.jax_targets
        assert t.shape[0] == 2 and np.abs(t[0] - t[1]).max() > 0.05  # two different images


# --- identifiability -------------------------------------------------------------------------

def test_unidentifiable_parameters_are_named(smoke_only_case):
    c = smoke_only_case
    res = fit_from(c, c.jax_targets, STARTS[0], auto_freeze=False)   # the first pass alone
    ident = res.identifiability
    # no mesh: the SCAO constants and softness have exactly zero Jacobian columns
    for n in ("softness", "scao_ambient", "scao_gain", "scao_ridge"):
        assert n in ident["unidentifiable"]
        assert ident["column_norms"][n] == 0.0
        assert "do not depend" in ident["reasons"][n]
    # white light, lit = 1: smoke = density * albedo * (A_s + 1) * coverage, one direction
    ratios = ident["singular_value_ratios"]
    assert sum(r < SINGULAR_RTOL for r in ratios) == 5
    assert "smoke_ambient" in ident["unidentifiable"]
    assert "density" in ident["reasons"]["smoke_ambient"]
    assert "density" not in ident["unidentifiable"]
    # and such a fit is not "converged": the values of those parameters are no answer
    assert not res.converged and res.result in ("unidentifiable", "stalled"), res.result
    if res.result == "unidentifiable":
        assert "not constrained by the images" in res.failure


def test_auto_freeze_refits_with_unidentifiable_frozen(smoke_only_case):
    c = smoke_only_case
    res = fit_from(c, c.jax_targets, STARTS[0], auto_freeze=True)
    assert res.converged, res.failure
    assert set(res.auto_frozen) == {"softness", "smoke_ambient", "scao_ambient", "scao_gain",
                                    "scao_ridge"}
    assert res.fitted == ("density",)
    for n in res.auto_frozen:
        assert res.params_fit[n] == res.params_init[n]
    # density now absorbs the frozen A_s: density * (A_s + 1) is what the images fix
    a0, a1 = c.truth["smoke_ambient"], res.params_fit["smoke_ambient"]
    want = c.truth["density"] * (a0 + 1.0) / (a1 + 1.0)
    assert abs(res.params_fit["density"] / want - 1.0) < JAX_RTOL
    rep = res.to_report()
    assert rep["auto_frozen"] == list(res.auto_frozen)
    assert rep["first_pass"]["fitted"] == list(FITTED)
    # the refit started where the first pass ended, not at the user's start
    assert res.trajectory[0]["density"] == pytest.approx(
        res.first_pass["params_fit"]["density"], rel=1e-6)
    assert res.params_init["density"] != pytest.approx(res.trajectory[0]["density"], rel=1e-3)


def test_auto_freeze_undone_when_the_images_depend_on_the_parameter(softness_case,
                                                                     monkeypatch):
    # Every parameter flagged by its standard error (the bar lowered to ~0) while the images
    # plainly depend on each: no freeze is confirmed, and the fit says the parameters are
    # not pinned instead of freezing them and calling the rest converged.
    from jsmoke import _identify
    c = softness_case
    rng = np.random.default_rng(0)
    noisy = c.jax_targets + rng.normal(0.0, 0.01, c.jax_targets.shape).astype(np.float32)
    monkeypatch.setattr(_identify, "STANDARD_ERROR_MAX", 1e-12)
    res = fit_from(c, noisy, STARTS[0], auto_freeze=True)
    assert res.auto_frozen == ()
    assert not res.converged and res.result == "unidentifiable", res.failure
    assert set(res.first_pass["freeze_undone"]) == set(res.fitted)


def test_a_refit_worse_than_the_first_pass_is_not_converged():
    from jsmoke._fit import worse_than
    assert worse_than(5804.0, 4296.0, 1e5)
    assert not worse_than(4296.0, 4296.0, 1e5)
    assert not worse_than(4296.0 * (1 + 1e-5), 4296.0, 1e5)   # float32 rounding of a loss


# --- compile once ----------------------------------------------------------------------------

def test_new_target_and_start_do_not_recompile(softness_case):
    c = softness_case
    fit_from(c, c.jax_targets, STARTS[0])     # compiled here or by an earlier test
    before = dict(TRACE_COUNT)
    other = dict(c.truth, density=0.07, softness=0.1, scao_gain=2.0)
    targets = render_params(c.prepared, other)
    init = perturbed(other, FITTED, STARTS[1])
    res = fit(c.prepared, targets, FITTED, init, other, max_steps=MAX_STEPS)
    assert TRACE_COUNT == before
    assert res.seconds_compile == 0.0
    assert_recovered(res, JAX_RTOL)
    # max_steps is traced too: a short fit reuses the same executable
    fit(c.prepared, targets, FITTED, init, other, max_steps=3)
    assert TRACE_COUNT == before


def test_progress_in_chunks_changes_no_bit(softness_case, smoke_only_case, monkeypatch):
    """With progress the solve runs in chunks, each resuming the carry of the last; the
    steps are the same compiled loop body, so every number equals the single call's."""
    from jsmoke import _fit
    for c, names, solver in ((softness_case, FITTED, "lm"),
                             (smoke_only_case, ("density",), "nelder-mead")):
        init = perturbed(c.truth, names, STARTS[0])
        kw = dict(solver=solver, max_steps=MAX_STEPS)
        whole = fit(c.prepared, c.jax_targets, names, init, c.truth, **kw)
        monkeypatch.setattr(_fit, "PROGRESS_SECONDS", 0.0)   # one step a call
        seen = []
        chunked = fit(c.prepared, c.jax_targets, names, init, c.truth,
                      progress=lambda k, loss, du: seen.append((k, loss, du)), **kw)
        monkeypatch.undo()
        assert whole.num_steps > 3, whole.summary()
        assert chunked.num_steps == whole.num_steps
        assert chunked.result == whole.result
        assert chunked.params_fit == whole.params_fit      # exact, not approximate
        assert chunked.history == whole.history
        assert chunked.step_sizes == whole.step_sizes
        assert chunked.trajectory == whole.trajectory
        # every step reported once, in order, with the numbers the report holds (a refit
        # after a freeze reports its own steps from 1 again)
        firsts = [i for i, (k, _, _) in enumerate(seen) if k == 1]
        last = seen[firsts[-1]:]
        assert [k for k, _, _ in last] == list(range(1, chunked.num_steps + 1))
        assert [loss for _, loss, _ in last] == chunked.history[1:]
        assert [du for _, _, du in last] == chunked.step_sizes[1:]


def _solve_with_callback(u0, scale, targets, frames, max_steps, *, cfg, fit_index,
                         solver_name, rtol, atol, capacity, clip, emit):
    """The solve as one program with its progress as a host callback in the loop (as it was
    before the chunks): the reference the chunked solve must equal bit for bit."""
    import equinox as eqx
    import jax
    import optimistix as optx

    from jsmoke import _fit
    problem = _fit._problem(cfg, fit_index, solver_name, rtol, atol, clip)
    lsq, solver, fn, options, tags, residual = problem
    args = (scale, targets, frames)
    carry, static = _fit._start(problem, u0, args, capacity)

    def body(c):
        u, k, dyn, _, _, losses, sizes, path = c
        st = eqx.combine(static, dyn)
        new_u, new_st, _ = solver.step(fn, u, args, options, st, tags)
        term, res = solver.terminate(fn, new_u, args, options, new_st, tags)
        res = optx.RESULTS.where(jax.numpy.all(jax.numpy.isfinite(new_u)), res,
                                 optx.RESULTS.nonfinite)
        new_dyn, _ = eqx.partition(new_st, eqx.is_array)
        v = _fit._state_loss(new_st, lsq)
        loss = _fit.loss_of(residual(new_u, args)) if v is None else v
        size = jax.numpy.sqrt(jax.numpy.sum(jax.numpy.square(new_u - u)))
        jax.debug.callback(emit, k + 1, loss, size, ordered=True)
        return (new_u, k + 1, new_dyn, term, res, losses.at[k + 1].set(loss),
                sizes.at[k + 1].set(size), path.at[k + 1].set(new_u))

    def cond(c):
        _, k, _, term, res, losses, _, _ = c
        return (~term) & (res == optx.RESULTS.successful) & (k < max_steps) \
            & jax.numpy.isfinite(losses[k])

    u, k, _, _, _, losses, sizes, path = jax.lax.while_loop(cond, body, carry)
    return u, k, losses, sizes, path


@pytest.mark.parametrize("solver", ["lm", "bfgs"])
def test_chunked_solve_equals_the_solve_with_a_progress_callback(softness_case, monkeypatch,
                                                                 solver):
    import jax
    import jax.numpy as jnp

    from jsmoke import _fit
    c = softness_case
    init = perturbed(c.truth, FITTED, STARTS[0])
    monkeypatch.setattr(_fit, "PROGRESS_SECONDS", 0.0)   # one step a call
    seen = []
    res = fit(c.prepared, c.jax_targets, FITTED, init, c.truth, solver=solver,
              max_steps=MAX_STEPS, auto_freeze=False,
              progress=lambda k, loss, du: seen.append((k, loss, du)))
    start = {k: float(getattr(c.scene.params, k)) for k in PARAM_NAMES}
    start.update(init)
    scale = jnp.asarray([start[k] for k in PARAM_NAMES], jnp.float32)
    u0 = jnp.zeros((len(FITTED),), jnp.float32)
    emitted = []
    ref = jax.jit(lambda *a: _solve_with_callback(
        *a, cfg=c.prepared.cfg, fit_index=tuple(PARAM_NAMES.index(n) for n in FITTED),
        solver_name=solver, rtol=1e-5, atol=1e-4, capacity=64, clip=False,
        emit=lambda k, loss, du: emitted.append((int(k), float(loss), float(du)))))
    u, k, losses, sizes, path = ref(u0, scale, (jnp.asarray(c.jax_targets), None),
                                    c.prepared.frames, jnp.asarray(MAX_STEPS, jnp.int32))
    jax.effects_barrier()
    k = int(k)
    assert res.num_steps == k > 3
    assert res.history == [float(x) for x in np.asarray(losses, np.float64)[:k + 1]]
    assert res.step_sizes == [float(x) for x in np.asarray(sizes, np.float64)[:k + 1]]
    scale_np = np.asarray([start[n] for n in FITTED], np.float64)
    assert res.trajectory == [{n: float(v) for n, v in zip(FITTED, scale_np * np.exp(row))}
                              for row in np.asarray(path, np.float64)[:k + 1]]
    assert res.params_fit == dict(start, **{n: float(start[n] * np.exp(x)) for n, x in
                                            zip(FITTED, np.asarray(u, np.float64))})
    assert seen == emitted


def test_the_solve_is_kept_by_the_persistent_cache(smoke_only_case, caplog, monkeypatch):
    """JAX writes no program with a host callback to its persistent cache; the solve has
    none: compiled again after the executables in memory are dropped, it is read from the
    cache. (Without the stored level, which would read the whole executable back and
    compile nothing; tests/test_stored_jit.py has it.)"""
    import logging
    monkeypatch.setenv("JSMOKE_STORED_EXECUTABLES", "off")

    from jsmoke import _cache, _executables
    if _cache.enable() is None:     # only where the user turned it off: CI runs with it on
        in_ci = os.environ.get("CI", "").lower() == "true"
        (pytest.fail if in_ci else pytest.skip)("the persistent compilation cache is off")
    c = smoke_only_case
    run = lambda: fit(c.prepared, c.jax_targets, ("density",), dict(c.truth, density=0.05),
                      c.truth, max_steps=MAX_STEPS, progress=lambda *a: None)
    drop = lambda: [_executables.COMPILED.pop(k) for k in list(_executables.COMPILED)
                    if k[0] == "solve"]
    drop()     # compiled by an earlier test with the stored level, which skips this cache
    with caplog.at_level(logging.DEBUG, logger="jax._src.compiler"):
        run()
        drop()
        caplog.clear()
        res = run()
    assert res.seconds_compile > 0.0     # compiled again, not kept in memory
    assert "Persistent compilation cache hit for 'jit_solve'" in caplog.text
    assert "host callbacks" not in caplog.text


# --- failures --------------------------------------------------------------------------------

def test_max_steps_failure_says_how(softness_case):
    c = softness_case
    steps = []
    res = fit(c.prepared, c.jax_targets, FITTED, perturbed(c.truth, FITTED, STARTS[0]),
              c.truth, max_steps=2, progress=lambda k, loss, du: steps.append((k, loss, du)))
    assert not res.converged
    assert res.result == "nonlinear_max_steps_reached"
    assert res.failure.startswith("max steps reached (2)")
    assert res.num_steps == 2 and len(res.history) == 3 and len(res.trajectory) == 3
    assert [k for k, _, _ in steps] == [1, 2]
    assert steps[-1][1] == pytest.approx(res.history[-1])


def test_non_finite_start_fails_as_non_finite(softness_case):
    c = softness_case
    init = dict(c.truth, density=1e30)   # the loss overflows float32
    res = fit(c.prepared, c.jax_targets, FITTED, init, c.truth, max_steps=MAX_STEPS)
    assert not res.converged
    assert res.result == "nonfinite"
    assert "non-finite" in res.failure


@pytest.mark.parametrize("solver", ["gn", "dogleg", "bfgs", "nelder-mead"])
def test_other_solvers(smoke_only_case, solver):
    c = smoke_only_case
    init = dict(c.truth, density=1.5 * c.truth["density"])
    res = fit(c.prepared, c.jax_targets, ("density",), init, c.truth, solver=solver,
              max_steps=200)
    assert res.solver == solver
    assert res.converged, res.failure
    assert res.relative_error["density"] < JAX_RTOL


def test_bad_inputs_are_one_line_errors(smoke_only_case):
    c = smoke_only_case
    t = c.jax_targets
    cases = [
        (dict(names=("bogus",)), "unknown parameter 'bogus'"),
        (dict(names=("density", "density")), "named twice"),
        (dict(init={"softness": 0.0}), "softness must be > 0"),
        (dict(init={"density": float("nan")}), "must be finite"),
        (dict(init={"density": 0.0}), "cannot fit density from 0"),
        (dict(solver="adam"), "unknown solver 'adam'"),
        (dict(targets=t[:, :40]), "expected shape (1, 48, 48, 3)"),
        (dict(max_steps=0), "max_steps must be >= 1"),
    ]
    for kw, msg in cases:
        args = dict(targets=t, names=("density",), init=None, solver="lm", max_steps=5)
        args.update(kw)
        with pytest.raises(FitError) as e:
            fit(c.prepared, args["targets"], args["names"], args["init"], None,
                solver=args["solver"], max_steps=args["max_steps"])
        assert msg in str(e.value) and "\n" not in str(e.value), (kw, str(e.value))


# --- the command line ------------------------------------------------------------------------

def test_cli_fit_writes_report_and_pictures(tmp_path, capsys, softness_case):
    report = tmp_path / "report.json"
    rc = main(["fit", str(SCENES / "fit_softness.toml"), "--target-backend", "jax",
               "--report", str(report), "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "step   1" in out and "loss" in out and "|du|" in out
    rep = json.loads(report.read_text(), parse_constant=lambda s: pytest.fail(f"JSON has {s}"))
    for key in ("params_true", "params_init", "params_fit", "relative_error", "converged",
                "result", "num_steps", "loss_init", "loss_final", "seconds_compile",
                "seconds_solve", "solver", "history", "identifiability"):
        assert key in rep, key
    assert rep["converged"] and rep["result"] == "successful" and rep["solver"] == "lm"
    assert rep["params_init"]["density"] == pytest.approx(1.5 * rep["params_true"]["density"])
    assert max(rep["relative_error"].values()) < JAX_RTOL
    assert len(rep["history"]) == rep["num_steps"] + 1
    assert set(rep["identifiability"]) >= {"singular_values", "column_norms", "unidentifiable",
                                           "frozen"}
    import imageio.v3 as iio
    panel = iio.imread(tmp_path / "out" / "panel.png")
    assert panel.shape[1] == 4 * panel.shape[0]    # target | start | fit | diff, one row
    assert (tmp_path / "out" / "loss.png").stat().st_size > 0


def test_cli_failed_fit_exits_1(tmp_path, capsys):
    rc = main(["fit", str(SCENES / "fit_smoke_only.toml"), "--target-backend", "jax",
               "--params", "density", "--max-steps", "1", "-q",
               "--report", str(tmp_path / "r.json")])
    err = capsys.readouterr().err
    assert rc == 1
    assert "fit failed: max steps reached (1)" in err
    assert json.loads((tmp_path / "r.json").read_text())["converged"] is False


@pytest.mark.parametrize("argv, msg", [
    (["--init", "softness=0"], "softness must be > 0"),
    (["--init", "softness=-1"], "softness must be > 0"),
    (["--init", "bogus=1"], "unknown parameter 'bogus'"),
    (["--init", "density=nan"], "must be finite"),
    (["--init", "density=inf"], "must be finite"),
    (["--init", "density"], "expected name=value"),
    (["--params", "density,bogus"], "unknown parameter 'bogus'"),
    (["--report", "r.txt"], "must be a .json file"),
    (["--max-steps", "0"], "--max-steps must be >= 1"),
])
def test_cli_user_errors_exit_2(argv, msg, capsys):
    rc = main(["fit", str(SCENES / "fit_smoke_only.toml"), "--target-backend", "jax"] + argv)
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and msg in err, err


def test_cli_wrong_target_shape(tmp_path, capsys):
    bad = tmp_path / "t.npy"
    np.save(bad, np.zeros((40, 48, 3), np.float32))
    rc = main(["fit", str(SCENES / "fit_smoke_only.toml"), "--target", str(bad)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert "expected 48x48 images" in err and "(40, 48, 3)" in err
    two = tmp_path / "two.npy"
    np.save(two, np.zeros((2, 48, 48, 3), np.float32))
    rc = main(["fit", str(SCENES / "fit_smoke_only.toml"), "--target", str(two), "--frames", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "expected 1 image(s)" in err and "got 2" in err


# --- weights and clipped targets ---------------------------------------------------------------

def test_weights_ignore_corrupted_pixels(softness_case):
    # a target with one quarter brightened by half: with those pixels at weight 0 the truth
    # is recovered as from the clean target; unweighted, the fit is pulled off (so the
    # weights are what makes the difference)
    c = softness_case
    bad = c.jax_targets.copy()
    h, w = bad.shape[1] // 2, bad.shape[2] // 2
    bad[:, :h, :w] *= 1.5
    weights = np.ones(bad.shape[:-1], np.float32)
    weights[:, :h, :w] = 0.0
    res = fit_from(c, bad, STARTS[0], weights=weights)
    assert_recovered(res, JAX_RTOL)
    assert res.num_residuals == 3 * int(weights.sum())
    plain = fit_from(c, bad, STARTS[0])
    assert not (plain.converged and plain.max_relative_error < JAX_RTOL)


def test_clipped_model_recovers_a_clipped_target(softness_case):
    # an 8-bit file clips at 1: compared with the model clipped the same way, the fit
    # recovers the truth; compared unclipped, the clipped pixels pull density down
    c = softness_case
    brighter = dict(c.truth, density=c.truth["density"] * 4.0)
    img = render_params(c.prepared, brighter)
    assert (img > 1.0).mean() > 0.005          # the test needs clipped pixels
    clipped = np.clip(img, 0.0, 1.0)
    init = perturbed(brighter, FITTED, STARTS[0])
    res = fit(c.prepared, clipped, FITTED, init, brighter, max_steps=MAX_STEPS,
              clip_model=True)
    assert_recovered(res, JAX_RTOL)
    plain = fit(c.prepared, clipped, FITTED, init, brighter, max_steps=MAX_STEPS)
    assert not (plain.converged and plain.max_relative_error < JAX_RTOL)


def test_weights_are_checked(softness_case):
    c = softness_case
    t = c.jax_targets
    for w, msg in [(np.ones((2, 3), np.float32), "weights: expected shape"),
                   (-np.ones(t.shape[:-1], np.float32), "finite and >= 0"),
                   (np.zeros(t.shape[:-1], np.float32), "every pixel has weight 0")]:
        with pytest.raises(FitError, match=msg):
            fit_from(c, t, STARTS[0], weights=w)


def test_save_params_round_trips_through_render(tmp_path, capsys, smoke_only_case):
    # jsmoke fit --save-params writes a [params] table; jsmoke render --params renders with
    # exactly those values (the raw frame equals one rendered from the report's params_fit)
    saved, report, raw = tmp_path / "fitted.toml", tmp_path / "r.json", tmp_path / "f.npy"
    target = tmp_path / "t.npy"
    scene = str(SCENES / "fit_smoke_only.toml")
    # a target at twice the scene's density, so that the fitted file differs from [params]
    double = 2.0 * smoke_only_case.truth["density"]
    assert main(["render", scene, "--set", f"params.density={double}", "--raw", str(target),
                 "-o", str(tmp_path / "t.png")]) == 0
    rc = main(["fit", scene, "--target", str(target), "--params", "density", "-q",
               "--save-params", str(saved), "--report", str(report)])
    assert rc == 0, capsys.readouterr()
    fitted = json.loads(report.read_text())["params_fit"]
    assert fitted["density"] == pytest.approx(double, rel=1e-4)
    from jsmoke._scene import read_params_file
    assert read_params_file(saved) == fitted          # floats written exactly
    assert main(["render", scene, "--params", str(saved), "-o", str(tmp_path / "f.png"),
                 "--raw", str(raw)]) == 0
    # prepared as `jsmoke render` prepares (drawn once: its own footprint classes)
    want = render_params(prepare(load_scene(scene), frames=1, views=(0,), once=True),
                         fitted)[0]
    np.testing.assert_array_equal(np.load(raw), want)


def test_bad_fit_names_are_refused_before_preparation(tmp_path, capsys, monkeypatch):
    # --params names are checked before prepare runs (it takes seconds)
    import jsmoke._prepare
    monkeypatch.setattr(jsmoke._prepare, "prepare",
                        lambda *a, **k: pytest.fail("prepared before checking --params"))
    rc = main(["fit", str(SCENES / "fit_smoke_only.toml"), "--params", "densty"])
    assert rc == 2 and "unknown parameter 'densty'" in capsys.readouterr().err


def test_summary_says_how_far_off_a_frozen_parameter_is(smoke_only_case):
    c = smoke_only_case
    init = dict(c.truth, smoke_ambient=c.truth["smoke_ambient"] * 1.5)
    res = fit(c.prepared, c.jax_targets, ("density",), init, c.truth, max_steps=MAX_STEPS)
    assert res.frozen_error["smoke_ambient"] == pytest.approx(0.5)
    assert "frozen: smoke_ambient 5.00e-01 off" in res.summary()
    assert res.to_report()["frozen_error"]["smoke_ambient"] == pytest.approx(0.5)


def test_default_step_budget_is_per_solver(smoke_only_case):
    from jsmoke._fit import MAX_STEPS
    c = smoke_only_case
    init = dict(c.truth, density=1.5 * c.truth["density"])
    for solver in ("lm", "bfgs"):
        res = fit(c.prepared, c.jax_targets, ("density",), init, c.truth, solver=solver)
        assert res.max_steps == MAX_STEPS[solver]
    assert MAX_STEPS["bfgs"] > MAX_STEPS["lm"] and MAX_STEPS["nelder-mead"] > MAX_STEPS["bfgs"]


def test_png_target_with_clipped_pixels_recovers_the_default_scene(tmp_path, capsys,
                                                                    default_case):
    # The default scene rendered at a density that clips part of the smoke at 1, written
    # as an 8-bit sRGB PNG (quantised, clipped) and fitted through the CLI: sRGB-decoded,
    # clipped pixels at weight 0 and the model clipped, the truth comes back within 2%.
    from jsmoke._color import ColorSettings
    from jsmoke._io import write_frames
    c = default_case
    truth = dict(c.truth, density=4.0 * c.truth["density"])
    img = render_params(c.prepared, truth)[0]
    assert (img.max(-1) > 1.0).mean() > 0.01           # some pixels do clip
    png = tmp_path / "t.png"
    write_frames(png, img, color=ColorSettings())
    report = tmp_path / "r.json"
    args = ["fit", "--target", str(png), "--report", str(report), "-q"]
    for s in DEFAULT_SMALL:
        args += ["--set", s]
    args += ["--set", f"params.density={truth['density']}"]
    rc = main(args)
    out = capsys.readouterr().out
    assert "clipped at 255" in out
    rep = json.loads(report.read_text())
    err = {k: abs(rep["params_fit"][k] / truth[k] - 1.0) for k in rep["params_fitted"]}
    assert rc == 0 and rep["converged"], (out, rep["failure"])
    assert max(err.values()) < 0.02, err


def test_a_step_within_the_noise_is_not_a_stall():
    from jsmoke._identify import STALL_SIGMA, STALL_STEP, stall
    names = ("density", "softness")
    step = [1e-5, 0.0017]
    # without a residual's standard error, 0.17% is a stall
    assert "softness by 0.17%" in stall(0.0, step, 1.0, 1e-3, names)
    # the same step inside half a standard error of 1.3% is the noise floor's minimum
    assert stall(0.0, step, 1.0, 1e-3, names, [0.004, 0.013]) is None
    # and beyond it a stall again
    assert stall(0.0, step, 1.0, 1e-3, names, [0.004, 0.0017 / STALL_SIGMA * 0.9]) is not None
    assert stall(0.0, [0.0, 0.9 * STALL_STEP], 1.0, 1e-3, names) is None


@pytest.mark.parametrize("solver, factor", [("bfgs", 1.5), ("gn", 0.3)])
def test_no_fit_reports_convergence_with_wrong_values(softness_case, solver, factor):
    # GL targets (the back ends differ at silhouettes), the additive six, auto-freeze on:
    # BFGS from x1.5 and Gauss-Newton from x0.3 once "converged" with parameters 9-68% off
    # through the auto-freeze path. Whatever they end with now, a converged fit is right.
    c = softness_case
    targets = c.gl_targets()
    init = {k: c.truth[k] * factor for k in FITTED}
    res = fit(c.prepared, targets, FITTED, init, c.truth, solver=solver)
    every = dict(res.relative_error, **(res.frozen_error or {}))
    if res.converged:
        assert max(every.values()) < GL_RTOL, (res.summary(), every)
    else:
        assert res.failure


def test_robust_standard_errors_are_the_sandwich_and_see_outliers():
    from jsmoke._identify import identifiability
    rng = np.random.default_rng(3)
    m, n = 400, 3
    jac = rng.normal(size=(m, n))
    r = rng.normal(scale=1e-3, size=m)
    r[7] = 0.5                                        # one pixel carries the residual
    jac[7] *= 20.0                                    # ... and it moves with the parameters
    u, s, vt = np.linalg.svd(jac, full_matrices=False)
    jr = jac * r[:, None]
    ident = identifiability(np.linalg.norm(jac, axis=0), s, vt, ("a", "b", "c"),
                            0.5 * float(r @ r), m, jr.T @ jr)
    inv = np.linalg.inv(jac.T @ jac)
    want = np.sqrt(np.diag(inv @ (jac.T * r**2) @ jac @ inv))
    got = np.array([ident["standard_errors_robust"][k] for k in "abc"])
    np.testing.assert_allclose(got, want, rtol=1e-10)
    classic = np.array([ident["standard_errors"][k] for k in "abc"])
    assert np.all(got > 2.0 * classic)      # the outlier makes the classical ones optimistic


def test_fit_report_has_robust_standard_errors(softness_case):
    c = softness_case
    res = fit_from(c, c.gl_targets(), STARTS[0])
    robust = res.identifiability["standard_errors_robust"]
    assert set(robust) == set(res.fitted) and all(v > 0 for v in robust.values())
