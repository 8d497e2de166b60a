"""The fitted parameters: their names, the one rule for their values, and `Params`.

The scene loader (`[params]`, `[init]`), the fit (start, truth) and both back ends check
values with `check_params`, so a value is accepted or refused the same way everywhere.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:
    import jax

#: In the order of `Params`' fields (and of the fit's scale vector).
#: `lit_gain`, then `bounce_gain`, came last, so the earlier names keep their indices.
PARAM_NAMES = ("density", "softness", "smoke_ambient", "scao_ambient", "scao_gain", "scao_ridge",
               "lit_gain", "bounce_gain")

#: Parameters that `Params.make` may be given without: their value on the thesis's rung,
#: where they change nothing (a lit gain of 1: c = rho_s (A_s + I_L lit); no light of the
#: surfaces scattered by the smoke, which only `[smoke] bounce` > 0 draws anyway).
THESIS_VALUES = {"lit_gain": 1.0, "bounce_gain": 0.0}


class ParamError(ValueError):
    """A parameter name or value that cannot be used; the message is one line."""


def value_problem(name: str, value) -> str | None:
    """What is wrong with `value` for parameter `name` ("must be > 0, got 0.0"), or None.
    The rule: a finite number, >= 0, and > 0 for softness (it divides the soft weight's
    argument)."""
    if name not in PARAM_NAMES:
        return f"unknown parameter (known: {', '.join(PARAM_NAMES)})"
    if isinstance(value, bool):
        return f"must be a number, got {value!r}"
    try:
        v = float(value)
    except (TypeError, ValueError):
        return f"must be a number, got {value!r}"
    if not math.isfinite(v):
        return f"must be finite, got {v}"
    if name == "softness" and not v > 0:
        return f"must be > 0, got {v}"
    if v < 0:
        return f"must be >= 0, got {v}"
    return None


def check_value(name: str, value, where: str = "", error: type[Exception] = ParamError) -> float:
    """One parameter's value as a float, by `value_problem`'s rule; raises `error` with a
    one-line message ("{where}parameter softness must be > 0, got 0.0")."""
    if name not in PARAM_NAMES:
        raise error(f"{where}unknown parameter {name!r} (known: {', '.join(PARAM_NAMES)})")
    problem = value_problem(name, value)
    if problem is not None:
        raise error(f"{where}parameter {name} {problem}")
    return float(value)


def check_params(values: Mapping, where: str = "", error: type[Exception] = ParamError
                 ) -> dict[str, float]:
    """Validate a {name: value} mapping (any subset of PARAM_NAMES); plain floats out."""
    return {k: check_value(k, v, where, error) for k, v in values.items()}


def check_names(names, error: type[Exception] = ParamError) -> tuple:
    """Parameter names to fit: at least one, each known, none twice."""
    names = tuple(names)
    if not names:
        raise error("no parameters to fit")
    for n in names:
        if n not in PARAM_NAMES:
            raise error(f"unknown parameter {n!r} (known: {', '.join(PARAM_NAMES)})")
    if len(set(names)) != len(names):
        raise error(f"parameter named twice in {', '.join(names)}")
    return names


class Params(NamedTuple):
    """The fitted parameters, scalars (a pytree: a change never recompiles).

    density: particle opacity (per unit of kernel x fade x soft-particle coverage);
    softness: width of the external shadow's soft weight (scene units, > 0); smoke_ambient:
    A_s; scao_ambient: k_a; scao_gain: k_c (concavity); scao_ridge: k_r; lit_gain: g, the
    lit term's gain, c = rho_s (A_s + g I_L lit) (MODEL.md 8.3; 1 on the thesis's rung);
    bounce_gain: b, the share of the surfaces' light around the smoke that it scatters toward
    the camera (MODEL.md 8.7; drawn only with `[smoke] bounce` > 0)."""
    density: jax.Array
    softness: jax.Array
    smoke_ambient: jax.Array
    scao_ambient: jax.Array
    scao_gain: jax.Array
    scao_ridge: jax.Array
    lit_gain: jax.Array
    bounce_gain: jax.Array

    @classmethod
    def make(cls, dtype=None, **values) -> Params:
        """All of PARAM_NAMES by name, checked by `check_params` (ParamError); those of
        THESIS_VALUES may be left out (their thesis value). float32 by default."""
        import jax.numpy as jnp

        values = {**THESIS_VALUES, **values}
        missing = [k for k in PARAM_NAMES if k not in values]
        if missing:
            raise ParamError(f"missing parameter(s): {', '.join(missing)}")
        checked = check_params(values)
        dtype = jnp.float32 if dtype is None else dtype
        return cls(**{k: jnp.asarray(checked[k], dtype) for k in PARAM_NAMES})

    @classmethod
    def from_scene(cls, scene, dtype=None) -> Params:
        """The scene's `[params]`."""
        return cls.make(dtype, **scene.param_values())

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in zip(self._fields, self)}


def perturbed(params: Mapping, names, factors) -> dict[str, float]:
    """params with params[n] *= factor for each n of `names` (a start for a recovery test)."""
    out = dict(params)
    for n, f in zip(names, factors):
        out[n] = params[n] * float(f)
    return out
