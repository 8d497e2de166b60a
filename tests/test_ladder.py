"""The model ladder's bookkeeping (jsmoke/_ladder.py): the rungs' scene settings, their
names, and the rule that chooses one (its docstring: the first usable rung within
CHOICE_FACTOR x the noise RMS on smoke pixels, else the usable one of least smoke RMSE).
The fits themselves are tested in test_reference_fit.py."""

from __future__ import annotations

import pytest

from jsmoke._bench import rung_label
from jsmoke._ladder import CHOICE_FACTOR, OIT_RUNGS, RUNGS, RungResult, choose, rung_named
from jsmoke._scene import load_scene


def result(name, smoke_rmse, noise=0.02, converged=True, result="converged"):
    return RungResult(rung=name, names=("density",), params={"density": 0.03},
                      converged=converged, steps=10, seconds_compile=1.0,
                      seconds_per_step=0.01, rmse=smoke_rmse, smoke_rmse=smoke_rmse,
                      noise_rms=noise, smoke_noise_rms=noise, result=result)


@pytest.mark.parametrize("rung", RUNGS + OIT_RUNGS, ids=lambda r: r.name)
def test_each_rung_sets_what_its_name_says(rung):
    scene = load_scene(None, list(rung.overrides))
    assert rung_label(scene) == rung.name
    assert rung_named(rung.name) is rung


def test_the_ladder_goes_from_the_thesis_up():
    assert RUNGS[0].name == "additive"
    assert load_scene(None, list(RUNGS[0].overrides)) == load_scene(None, [])
    assert len({r.name for r in RUNGS + OIT_RUNGS}) == len(RUNGS) + len(OIT_RUNGS)


def test_unknown_rung_names_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown rung 'ovr'.*over \+ opacity"):
        rung_named("ovr")


def test_choice_is_the_first_rung_within_the_factor():
    noise = 0.02
    rs = [result("additive", 5.0 * noise), result("over", 1.2 * noise),
          result("over + opacity", 1.01 * noise)]
    i, why = choose(rs)
    assert i == 1 and "1.20x" in why
    # just above the factor does not explain the target: the next one within it is chosen
    rs[1] = result("over", (CHOICE_FACTOR + 1e-3) * noise)
    assert choose(rs)[0] == 2


def test_choice_without_a_rung_within_the_factor_is_the_least_residual():
    noise = 0.02
    rs = [result("additive", 5.0 * noise), result("over", 2.0 * noise),
          result("over + opacity", 1.6 * noise), result("over + falloff", 1.8 * noise)]
    i, why = choose(rs)
    assert i == 2 and "least smoke-pixel RMSE" in why and "1.60x" in why


def test_choice_skips_fits_that_failed():
    noise = 0.02
    rs = [result("additive", 1.0 * noise, converged=False, result="max_steps"),
          result("over", 1.1 * noise)]
    assert choose(rs)[0] == 1
    # a fit that ended at a minimum with a parameter the images do not pin is usable
    rs[0] = result("additive", 1.0 * noise, converged=False, result="unidentifiable")
    assert choose(rs)[0] == 0
    assert choose([result("over", noise, converged=False, result="stalled")])[0] == -1
