"""The solvers `fit` offers, by name, and each one's default step budget: apart from `_fit`
so that the command line can list them without importing optimistix and equinox (about 1.5 s
of a `jsmoke render` that never fits)."""

from __future__ import annotations

SOLVERS = ("lm", "gn", "dogleg", "bfgs", "nelder-mead")
# Each solver's default step budget: least squares converge in ~10 steps from anywhere they
# converge at all; BFGS needs a few dozen; Nelder-Mead stops by itself (its simplex
# collapses) well before 1000 (fitting/basin.py's runs).
MAX_STEPS = {"lm": 50, "gn": 50, "dogleg": 50, "bfgs": 200, "nelder-mead": 1000}
LEAST_SQUARES = ("lm", "gn", "dogleg")
