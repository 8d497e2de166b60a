"""Tests that kill mutants no other fast test killed (benchmarks/mutate.py): the fit's
convergence and identifiability checks at hand-made points, on the host, without a solve.

- `_identify.stall`: the share test, its floor and the Gauss-Newton step test, each on both
  sides of its threshold;
- `_identify.identifiability`: a Jacobian built by hand (orthogonal columns of chosen norms,
  a zero column, two equal columns, a column below the singular-value bar), so that each
  reason (column, singular direction, degenerate combination, standard error) is reached
  and the standard errors have a closed form;
- `_fit.confirm_freezes`: the freeze check against a loss function of our own (the render is
  not the point here), with a tolerance that the float32 floor term dominates;
- a receiver lit from behind (N.L < 0) in both back ends: no diffuse term (max(N.L, 0), not
  |N.L|), so only the ambient term is left;
- the depth test's tie rule in both back ends: on equal depth the lowest face index (the
  first [[mesh]]) stays (the JAX rasteriser's strict `<` over faces in order, GL's
  depth_func '<' over parts in order), on two coincident planes of different albedo.
"""

from __future__ import annotations

import math
import os
from types import SimpleNamespace

import numpy as np
import pytest

from jsmoke import _fit, _identify, load_scene
from jsmoke._compare import MESH_SHADING, jax_buffers
from jsmoke._identify import identifiability, stall
from jsmoke._params import Params
from jsmoke._prepare import prepare

NAMES = ("a", "b", "c")


# --- _identify.stall ------------------------------------------------------------------------

def test_stall_share_test_both_sides():
    """A Gauss-Newton step that would remove 50% of a loss that is still 1e-3 of the start
    (removable 5e-4 >> STALL_FLOOR 1e-8): stalled. 5% (< STALL_SHARE 0.1): not, when the
    step is small (1e-5 < STALL_STEP 1e-3)."""
    small = [1e-5, 2e-5, 1e-5]
    msg = stall(0.5, small, 1.0, 1e-3, NAMES)
    assert msg is not None and msg.startswith("stalled") and "50%" in msg
    assert stall(0.05, small, 1.0, 1e-3, NAMES) is None


def test_stall_share_floor_at_float32_rounding():
    """At the float32 floor (loss 1e-10 of the start) a share of 50% is rounding: removable
    0.5 * 1e-10 = 5e-11 < STALL_FLOOR, so not a stall; at 1e-7 of the start (removable
    5e-8 > 1e-8) it is."""
    small = [1e-6, 1e-6, 1e-6]
    assert stall(0.5, small, 2.0, 2e-10, NAMES) is None
    assert stall(0.5, small, 2.0, 2e-7, NAMES) is not None


def test_stall_step_test_both_sides():
    """A step that would still move b by 2% in u (> STALL_STEP 1e-3) at a share of 1%:
    stalled, naming b; a step of at most 1e-4 everywhere: not."""
    msg = stall(0.01, [1e-5, -2e-2, 3e-4], 1.0, 1e-3, NAMES)
    assert msg is not None and " b by 2%" in msg
    assert stall(0.01, [1e-5, -1e-4, 3e-5], 1.0, 1e-3, NAMES) is None


# --- _identify.identifiability --------------------------------------------------------------

def _ident(jac, names, loss, m=None):
    jac = np.asarray(jac, np.float64)
    _, s, vt = np.linalg.svd(jac, full_matrices=False)
    return identifiability(np.linalg.norm(jac, axis=0), s, vt, names, loss,
                           jac.shape[0] if m is None else m)


def _orthogonal_columns(norms, m=40, seed=0):
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((m, len(norms))))
    return q * np.asarray(norms, np.float64)


def test_identifiability_standard_errors_closed_form():
    """Orthogonal columns of norms 3, 1, 0.5 (M = 40 residuals, n = 3): J^T J is diagonal, so
    the standard error of u_i is sqrt(s^2) / norm_i with s^2 = 2 loss / (M - n). loss = 0.037:
    s^2 = 0.074 / 37 = 0.002, sqrt = 0.0447..., se = (0.0149, 0.0447, 0.0894), all below
    STANDARD_ERROR_MAX 0.1: nothing is flagged (and no singular value is small)."""
    norms = np.array([3.0, 1.0, 0.5])
    ident = _ident(_orthogonal_columns(norms), NAMES, 0.037)
    want = math.sqrt(2 * 0.037 / 37) / norms
    got = np.array([ident["standard_errors"][n] for n in NAMES])
    np.testing.assert_allclose(got, want, rtol=1e-10)
    assert ident["unidentifiable"] == [] and ident["degenerate"] == []
    np.testing.assert_allclose(ident["singular_value_ratios"], norms / 3.0, rtol=1e-10)
    assert ident["condition_number"] == pytest.approx(6.0, rel=1e-10)


def test_identifiability_flags_the_large_standard_error_only():
    """The same columns with loss 0.74: sqrt(s^2) = sqrt(1.48 / 37) = 0.2, se = (0.0667, 0.2,
    0.4): b and c are above 0.1, a is not."""
    ident = _ident(_orthogonal_columns([3.0, 1.0, 0.5]), NAMES, 0.74)
    assert ident["unidentifiable"] == ["b", "c"]
    assert ident["reasons"]["b"].startswith("standard error 0.2")
    assert ident["standard_errors"]["a"] == pytest.approx(0.2 / 3.0, rel=1e-10)


def test_identifiability_zero_column():
    """c's column is 0: the images do not depend on it (column test, which also owns the
    zero singular value along c); a and b are constrained."""
    jac = _orthogonal_columns([2.0, 1.0, 1.0])
    jac[:, 2] = 0.0
    ident = _ident(jac, NAMES, 1e-6)
    assert ident["unidentifiable"] == ["c"]
    assert ident["reasons"]["c"].startswith("the images do not depend on it")
    assert ident["column_norms_relative"]["c"] == 0.0


def test_identifiability_small_singular_value_on_one_parameter():
    """c's column is 1e-5 of the largest: above COLUMN_RTOL (1e-6), so the column test
    passes, but the singular value along c is 1e-5 < SINGULAR_RTOL (1e-4) of the largest,
    carried by c alone (share 1 >= DOMINANT_SHARE): c is named for that direction. Its
    standard error comes from the constrained directions only, so it is not inf."""
    ident = _ident(_orthogonal_columns([1.0, 0.5, 1e-5]), NAMES, 1e-8)
    assert ident["unidentifiable"] == ["c"]
    assert ident["reasons"]["c"].startswith("a singular value 1.0e-05 of the largest")
    assert ident["degenerate"] == []
    # (J^T J)^+ over the constrained directions: c's 1 / (1e-5)^2 is left out, so its
    # standard error is ~0, not sqrt(s^2) * 1e5 = 2.3 (which would also flag it)
    assert ident["standard_errors"]["c"] < 1e-6


def test_identifiability_degenerate_combination():
    """a and b have equal columns: the null direction (1, -1, 0)/sqrt 2 shares its weight
    0.5 / 0.5 (< DOMINANT_SHARE), so it is a degenerate combination to freeze one of, not a
    parameter named unidentifiable."""
    jac = _orthogonal_columns([1.0, 1.0, 0.7])
    jac[:, 1] = jac[:, 0]
    ident = _ident(jac, NAMES, 1e-8)
    assert ident["unidentifiable"] == []
    (deg,) = ident["degenerate"]
    assert set(deg["direction"]) == {"a", "b"} and deg["freeze"] in ("a", "b")
    assert deg["singular_value_ratio"] < 1e-8
    assert abs(abs(deg["direction"]["a"]) - math.sqrt(0.5)) < 1e-8


# --- _fit.confirm_freezes -------------------------------------------------------------------

BASE = {"a": 1.0, "b": 2.0, "c": 3.0, "d": 4.0}


def _fake_loss(prepared, targets, params):
    """loss 1 at BASE; a moves it by 0.005 when doubled, b by 0.5, c by 10, d by 10."""
    p = {k: params[k] / BASE[k] for k in BASE}        # 1 at the solution, 2 when doubled
    return 1.0 + 0.005 * (p["a"] - 1) + 0.5 * (p["b"] - 1) + 10 * (p["c"] - 1) \
        + 10 * (p["d"] - 1)


@pytest.fixture
def freeze_case(monkeypatch):
    monkeypatch.setattr(_fit, "_loss_at", _fake_loss)
    reasons = {"a": "standard error 0.3 in log(p) given the residual (> 0.1)",
               "b": "standard error 0.2 in log(p) given the residual (> 0.1)",
               "c": "a singular value 3.0e-06 of the largest lies along it"}
    res = SimpleNamespace(params_fit=dict(BASE), loss_init=1e5,
                          identifiability={"reasons": reasons})
    return res


def test_freeze_confirmed_within_the_tolerance(freeze_case):
    """tol = FREEZE_LOSS_RTOL * base + FREEZE_LOSS_ATOL * loss_init = 1e-3 + 1e-7 * 1e5 =
    0.011: doubling a moves the loss by 0.005 (frozen), doubling b by 0.5 (undone, with the
    losses in the message)."""
    assert _fit.FREEZE_LOSS_RTOL == 1e-3 and _fit.FREEZE_LOSS_ATOL == 1e-7
    confirmed, undone = _fit.confirm_freezes(None, None, freeze_case, ("a", "b"), {})
    assert confirmed == ("a",)
    assert list(undone) == ["b"] and "-> 1.5 at x2" in undone["b"]


def test_freeze_of_a_parameter_the_loss_does_not_see(freeze_case):
    """A parameter the loss does not change at all (moved = base, difference 0) is frozen:
    0 <= tol, which holds only while tol >= 0 (the float32 floor term adds to it)."""
    freeze_case.identifiability["reasons"]["e"] = "standard error 1 in log(p) (> 0.1)"
    freeze_case.params_fit["e"] = 7.0
    confirmed, undone = _fit.confirm_freezes(None, None, freeze_case, ("e",), {})
    assert confirmed == ("e",) and undone == {}


def test_structural_freezes_need_no_loss_check(freeze_case):
    """c carries a near-null singular direction (its reason), d a degenerate combination
    (`directions`): both are frozen although doubling either moves the loss by 10 (the
    direction is curved in u, so no single step tests it)."""
    confirmed, undone = _fit.confirm_freezes(None, None, freeze_case, ("c", "d"),
                                             {"d": {"d": 0.7, "a": -0.7}})
    assert confirmed == ("c", "d") and undone == {}


def test_thresholds_are_the_documented_ones():
    """The numbers the tests above are built around (and README quotes)."""
    assert (_identify.STALL_SHARE, _identify.STALL_FLOOR, _identify.STALL_STEP) == \
        (0.1, 1e-8, 1e-3)
    assert (_identify.COLUMN_RTOL, _identify.SINGULAR_RTOL, _identify.STANDARD_ERROR_MAX,
            _identify.DOMINANT_SHARE) == (1e-6, 1e-4, 0.1, 0.9)


def _gl_or_skip():
    from jsmoke.gl import gl_available

    ok, why = gl_available()
    if not ok:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(why)
        pytest.skip(why)


def _both(tmp_path, text):
    """(scene, GL mesh layer [H, W, 3], JAX mesh layer, mask of pixels on a mesh) of a
    scene without smoke."""
    from jsmoke.gl import GLRenderer

    path = tmp_path / "scene.toml"
    path.write_text(text)
    scene = load_scene(path)
    prep = prepare(scene)
    params = Params.from_scene(scene)
    jx = jax_buffers(scene, prep, params)["mesh"][0]
    with GLRenderer() as gl:
        res = gl.render_scene(scene, params, mesh=prep.mesh)
    return scene, res.mesh[0], jx, res.depth[0] < scene.camera.far


# --- a receiver lit from behind, both back ends ----------------------------------------------

BACK_LIT = """
smoke = false

[render]
width = 32
height = 24

[camera]
eye = [0.4, 1.5, 2.0]
target = [0.0, 0.0, 0.0]
fov_deg = 50.0

[light]
# below the plane y = 0, whose normals are +y: N.L < 0 at every pixel
position = [0.3, -2.0, 0.5]
target = [0.0, 0.0, 0.0]
intensity = [1.0, 0.9, 0.8]

[[mesh]]
primitive = "plane"
scale = [3.0, 1.0, 3.0]
albedo = [0.6, 0.5, 0.4]
specular = 0.0
scao = false
casts_shadow = false

[params]
scao_ambient = 0.3
"""


def test_back_lit_receiver_gets_ambient_only(tmp_path):
    """MODEL.md section 3 with max(N.L, 0) = 0 (light below the plane), ks = 0, no rim, no
    SCAO (ao = 1), nothing casting a shadow: C_mesh = rho * k_a = (0.18, 0.15, 0.12) at
    every plane pixel, in both back ends (|N.L| would add rho I |N.L|, up to ~0.5)."""
    _gl_or_skip()
    scene, gl, jx, hit = _both(tmp_path, BACK_LIT)
    assert hit.sum() > 200
    want = np.float32(0.3) * np.asarray([0.6, 0.5, 0.4], np.float32)
    for img in (gl, jx):
        np.testing.assert_allclose(img[hit], np.broadcast_to(want, img[hit].shape),
                                   rtol=1e-6, atol=1e-7)


# --- the depth test's ties, both back ends --------------------------------------------------

TWO_PLANES = """
smoke = false

[render]
width = 32
height = 24

[camera]
eye = [0.4, 1.5, 2.0]
target = [0.0, 0.0, 0.0]
fov_deg = 50.0

[light]
position = [0.5, 3.0, 1.0]
target = [0.0, 0.0, 0.0]

[[mesh]]
name = "first"
primitive = "plane"
scale = [3.0, 1.0, 3.0]
albedo = [0.8, 0.2, 0.1]
specular = 0.0
scao = false
casts_shadow = false

[[mesh]]
name = "second"
primitive = "plane"
scale = [3.0, 1.0, 3.0]
albedo = [0.1, 0.2, 0.8]
specular = 0.0
scao = false
casts_shadow = false
"""


def test_coincident_faces_keep_the_first_in_both_back_ends(tmp_path):
    """Two identical planes (the same triangles, bit for bit, so every pixel is an exact
    depth tie): the first [[mesh]] is seen everywhere, red over blue, in the JAX G-buffer and
    in GL's mesh pass, and the two agree within the mesh bar."""
    _gl_or_skip()
    _, gl, jx, hit = _both(tmp_path, TWO_PLANES)
    assert hit.sum() > 200
    for img in (gl, jx):
        assert (img[hit, 0] > 2.0 * img[hit, 2]).all()     # the first plane's albedo
    assert not MESH_SHADING.failures(gl, jx)


def test_every_mutant_still_applies():
    """Each planted bug of benchmarks/mutate.py replaces text that occurs exactly once in
    its file: an edit of the code that moves a mutant's text away is caught here, not at
    the next (long) mutation run, where the mutant would stop with an error."""
    import importlib.util
    import sys
    from pathlib import Path
    path = Path(__file__).resolve().parent.parent / "benchmarks" / "mutate.py"
    spec = importlib.util.spec_from_file_location("jsmoke_mutate", path)
    mutate = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mutate      # its dataclasses look their module up there
    spec.loader.exec_module(mutate)
    pool = mutate.MUTANTS + mutate.EQUIVALENT
    assert len(pool) > 100
    faults = [msg for m in pool if (msg := mutate.check_mutant(m)) is not None]
    assert not faults, "\n".join(faults)
