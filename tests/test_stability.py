"""Stability where methods fail: hard shadows (softness -> 0), extreme parameter
values, broken meshes, particles the camera or the light cannot see, a light inside a mesh,
shadow acne, and LM's basin of convergence on the default scene. Each test asserts what
happens; the comments say why and give the numbers.
"""

import functools
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsmoke
from jsmoke._camera import lead, pixel_rays
from jsmoke._fit import TRACE_COUNT, fit
from jsmoke._params import PARAM_NAMES, Params
from jsmoke._render import render, render_params, smoke_layer, smoke_layer_jit
from jsmoke._scao import scao_scale
from jsmoke._shadow import hard_lit, shadow_taps, soft_lit
from jsmoke._splat import FootprintError, coverage, patches, splat_sum

SCENE = "tests/scenes/fit_softness.toml"
SMALL = ["render.width=32", "render.height=32", "smoke.per_slot=12", "render.splat_bound=16",
         "light.shadow_map_size=32"]


def truth_of(scene) -> dict:
    return {k: getattr(scene.params, k) for k in PARAM_NAMES}


@pytest.fixture(scope="module")
def soft_case():
    scene = jsmoke.load_scene(SCENE, SMALL)
    return scene, jsmoke.prepare(scene)


def fragments(prep, k=0):
    """(taps, coverage) of every fragment of frame k, flat, over all footprint classes."""
    return _fragments(prep.frame(k), prep.cfg)


@functools.partial(jax.jit, static_argnums=1)
def _fragments(fr, cfg):
    sm = fr.smoke
    out_t, out_c = [], []
    start = 0
    for bound, cap in cfg.buckets:
        sl = slice(start, start + cap)
        pt = patches(fr.view, cfg.width, cfg.height, bound, sm.pos[sl], sm.radius[sl])
        out_c.append(coverage(pt, sm.fade[sl], fr.mesh.depth, cfg.soft_fade_distance).ravel())
        t = shadow_taps(fr.light_view, fr.shadow_map, pt.world)
        out_t.append(jax.tree.map(lambda a: a.reshape((-1,) + a.shape[3:]), t))
        start += cap
    taps = jax.tree.map(lambda *a: jnp.concatenate(a), *out_t)
    return taps, jnp.concatenate(out_c)


@functools.partial(jax.jit, static_argnums=1)
def _hard_lit_sum(fr, cfg):
    """sum over fragments of kappa f phi times the hard shadow-map test (2x2 PCF)."""
    hard = lambda pt, sl: hard_lit(shadow_taps(fr.light_view, fr.shadow_map, pt.world), cfg.bias)
    return splat_sum(fr.view, cfg.width, cfg.height, cfg.buckets, fr.smoke.pos, fr.smoke.radius,
                     fr.smoke.fade, fr.mesh.depth, cfg.soft_fade_distance, hard)


# --- softness -> 0 ---------------------------------------------------------------------------

SOFTNESSES = (0.1, 1e-2, 1e-3, 1e-4, 1e-6)


def test_softness_to_zero_tends_to_the_hard_shadow_map_test(soft_case):
    scene, prep = soft_case
    fr, cfg = prep.frame(0), prep.cfg
    taps, cov = fragments(prep)
    live = np.asarray(cov > 0)
    hard = np.asarray(hard_lit(taps, cfg.bias))[live]
    # per fragment: the coverage-weighted mean |soft - hard| over the frame's fragments
    c = np.asarray(cov)[live]
    errs = [float(np.sum(c * np.abs(np.asarray(soft_lit(taps, cfg.bias, s))[live] - hard))
                  / c.sum()) for s in SOFTNESSES]
    assert all(a > b for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 1e-6 and errs[0] > 1e-2, errs

    # and the image: smoke_layer(softness) against the same splat with the hard test
    hard_sum = _hard_lit_sum(fr, cfg)
    p = Params.from_scene(scene)
    albedo = jnp.asarray(cfg.smoke_albedo)[None, None, :]
    hard_img = p.density * albedo * (p.smoke_ambient * fr.smoke.coverage_sum[..., None]
                                     + fr.light_intensity[None, None, :] * hard_sum[..., None])
    img_errs = [float(jnp.abs(smoke_layer_jit(p._replace(softness=jnp.float32(s)), fr, cfg)
                              - hard_img).max()) for s in SOFTNESSES]
    assert all(a > b for a, b in zip(img_errs, img_errs[1:])), img_errs
    assert img_errs[-1] < 1e-5 * float(jnp.abs(hard_img).max()), img_errs


def test_softness_gradient_vanishes_as_softness_goes_to_zero(soft_case):
    scene, prep = soft_case
    fr, cfg = prep.frame(0), prep.cfg
    w = jnp.asarray(np.random.default_rng(0).standard_normal((cfg.height, cfg.width, 3)),
                    jnp.float32)
    p = Params.from_scene(scene)
    g = jax.jit(jax.grad(lambda s: jnp.sum(w * render(p._replace(softness=s), fr, cfg))))
    at = {s: float(g(jnp.float32(s))) for s in (scene.params.softness,) + SOFTNESSES[1:]
          + (1e-8, 1e-30)}
    g0 = abs(at[scene.params.softness])
    assert g0 > 1e-3
    # d/d log(softness), the fit's own variable (u = log(s / s0)), falls with softness ...
    dlog = [abs(s * at[s]) for s in (scene.params.softness,) + SOFTNESSES[1:]]
    assert all(a > b for a, b in zip(dlog, dlog[1:])), dlog
    # ... and d/d softness itself is exactly 0 once every fragment's margin |z_i + bias - z|
    # is many softnesses wide. Below ~5e-20 it used to be NaN in float32 (1/softness^2
    # overflowed, 0 * inf); soft_step now clamps softness at SOFTNESS_FLOOR = 1e-12.
    assert at[1e-8] == 0.0 and at[1e-30] == 0.0, at


def test_fit_of_softness_started_at_the_hard_limit_reports_it(soft_case):
    # The target has softness 0.15; the start is 1e-6, where every sigmoid is saturated:
    # the Jacobian column of softness is exactly 0, so no local method can move it. The fit
    # must say so rather than return 1e-6 as an answer.
    scene, prep = soft_case
    truth = truth_of(scene)
    targets = render_params(prep, truth)
    init = dict(truth, softness=1e-6)
    res = fit(prep, targets, ("softness",), init, truth, max_steps=20)
    assert res.params_fit["softness"] == pytest.approx(1e-6)       # it did not move
    ident = res.identifiability
    assert "softness" in ident["unidentifiable"], ident
    assert "do not depend" in ident["reasons"]["softness"] or \
        "standard error" in ident["reasons"]["softness"]
    # without auto_freeze the fit is not called converged either: its softness is no answer
    # (here the stall check fires first; a converged fit with an unidentifiable parameter
    # is turned into result "unidentifiable")
    assert not res.converged and res.result in ("stalled", "unidentifiable") and res.failure
    # `jsmoke fit` (auto_freeze) does not freeze on the verdict of a pass that failed: a
    # freeze there would hide the failure behind "converged" on what is left. The failure
    # is reported as it is, nothing frozen.
    res = fit(prep, targets, ("softness",), init, truth, max_steps=20, auto_freeze=True)
    assert not res.converged and res.auto_frozen == () and res.first_pass is None
    assert res.result in ("stalled", "unidentifiable") and res.failure
    # (Fitting all six from there, auto_freeze names softness and freezes it at its start:
    # test_fit.py's default-scene case, where softness is saturated everywhere, is that.)


# --- extreme parameter values ------------------------------------------------------------------

EXTREMES = [("density", 1e-8), ("density", 1e4), ("softness", 1e-8), ("softness", 1e-30),
            ("softness", 1e4), ("scao_gain", 0.0), ("scao_gain", 1e4), ("scao_ridge", 0.0),
            ("scao_ridge", 1e4), ("scao_ambient", 0.0), ("scao_ambient", 1e4),
            ("smoke_ambient", 0.0), ("smoke_ambient", 1e4)]


@pytest.mark.parametrize("overrides", [[], ["render.shadow_mode=center"]],
                         ids=["pixel", "center"])
def test_extreme_parameters_give_finite_images_and_gradients(overrides):
    scene = jsmoke.load_scene(SCENE, SMALL + overrides)
    prep = jsmoke.prepare(scene)
    fr, cfg = prep.frame(0), prep.cfg
    w = jnp.asarray(np.random.default_rng(1).standard_normal((cfg.height, cfg.width, 3)),
                    jnp.float32)
    f = jax.jit(lambda th: jnp.sum(w * render(Params(*th), fr, cfg)))
    g = jax.jit(jax.grad(lambda th: jnp.sum(w * render(Params(*th), fr, cfg))))
    base = np.array([getattr(scene.params, k) for k in PARAM_NAMES], np.float32)
    for name, value in EXTREMES:
        th = base.copy()
        th[PARAM_NAMES.index(name)] = value
        th = jnp.asarray(th)
        assert np.isfinite(float(f(th))), (name, value)
        assert np.all(np.isfinite(np.asarray(g(th)))), (name, value, np.asarray(g(th)))
    # SCAO's limits: k_c -> inf darkens the valleys' ambient to 0, k_r = 0 leaves ridges at 1
    img = np.asarray(render(Params(*jnp.asarray(base).at[4].set(1e4)), fr, cfg))
    assert np.all(np.isfinite(img)) and img.min() >= 0.0
    # a larger k_c only darkens (valleys' ambient shrinks) and does darken: k_c multiplying
    # instead of dividing the ambient fails it
    was = np.asarray(render(Params(*jnp.asarray(base)), fr, cfg))
    assert np.all(img <= was + 1e-6) and (was - img).max() > 1e-3


def test_soft_lit_gradient_is_finite_at_any_softness(soft_case):
    # the uncached path's soft weight (the cached one is covered above): d/d softness of
    # sigma(margin / softness) carries 1/softness^2, NaN below ~5e-20 in float32 before
    # soft_step clamped softness at SOFTNESS_FLOOR; the value is the hard test there
    _, prep = soft_case
    taps, cov = fragments(prep)
    w = cov * jnp.asarray(np.random.default_rng(2).standard_normal(cov.shape), jnp.float32)
    g = jax.jit(jax.value_and_grad(lambda s: jnp.sum(w * soft_lit(taps, 0.03, s))))
    hard = float(jnp.sum(w * hard_lit(taps, 0.03)))
    for s in (1e-8, 1e-19, 1e-30, 1e-45):
        v, d = g(jnp.float32(s))
        assert np.isfinite(float(d)) and float(d) == 0.0, (s, float(d))
        assert float(v) == pytest.approx(hard, rel=1e-6, abs=1e-6)


# --- broken meshes through load_meshes and the full render ----------------------------------

def write_obj(path, vertices, faces):
    with open(path, "w") as fh:
        for v in vertices:
            fh.write("v {:.17g} {:.17g} {:.17g}\n".format(*map(float, v)))
        for f in faces:
            fh.write("f {} {} {}\n".format(*(int(i) + 1 for i in f)))
    return path


TETRA_V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) * 0.4
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])     # outward, CCW


def broken_meshes():
    """name -> (vertices, faces) of the meshes MODEL.md 3.1 and docs/MODEL.md 7 talk about."""
    import trimesh
    cube = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    cube.apply_translation((0.2, 0.2, 0.2))
    cv, cf = np.asarray(cube.vertices), np.asarray(cube.faces)
    top = np.all(np.isclose(cv[cf][:, :, 1], 0.4), axis=1)
    return {
        "single": (np.array([[0, 0, 0], [0.4, 0, 0], [0, 0.4, 0]]), np.array([[0, 1, 2]])),
        # a tetrahedron with a repeated-vertex face and a collinear face hung on its edges
        "zero_area": (np.vstack([TETRA_V, [[0.2, 0.0, 0.0]]]),
                      np.vstack([TETRA_F, [[0, 1, 0], [0, 4, 1]]])),
        "open_box": (cv, cf[~top]),                           # boundary edges round the rim
        # three faces on one edge: f0 floor, f1 a wall over it (valley), f2 a wall under it
        "non_manifold": (np.array([[0, 0, 0], [1, 0, 0], [0, 0, -1], [0, 1, 0], [0, -1, 0]])
                         * 0.4, np.array([[0, 1, 2], [1, 0, 3], [1, 0, 4]])),
        # every face with its own three vertices (a "triangle soup" file)
        "duplicated": (TETRA_V[TETRA_F].reshape(-1, 3), np.arange(12).reshape(4, 3)),
        "tetra": (TETRA_V, TETRA_F),
        "inverted": (TETRA_V, TETRA_F[:, ::-1]),
    }


def mesh_scene(tmp_path, meshes, extra=""):
    entries = []
    for i, (name, (v, f)) in enumerate(meshes.items()):
        write_obj(tmp_path / f"{name}.obj", v, f)
        x = -1.5 + 0.5 * i
        entries.append(f'[[mesh]]\nname = "{name}"\npath = "{name}.obj"\n'
                       f"translate = [{x}, 0.0, 0.0]\n")
    text = textwrap.dedent(f"""
        smoke = false
        [render]
        width = 32
        height = 32
        splat_bound = 16
        {extra}
        [camera]
        eye = [0.0, 0.8, 4.0]
        target = [0.0, 0.2, 0.0]
        fov_deg = 50.0
        [light]
        position = [1.0, 3.0, 2.0]
        target = [0.0, 0.0, 0.0]
        shadow_map_size = 32
        [[mesh]]
        name = "floor"
        primitive = "plane"
        scale = [6.0, 1.0, 6.0]
        translate = [0.0, -0.01, 0.0]
        scao = false
        """) + "\n".join(entries)
    p = tmp_path / "meshes.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("scao_mode", ["flat", "smooth"])
def test_broken_meshes_load_render_and_differentiate(tmp_path, scao_mode):
    meshes = broken_meshes()
    scene = jsmoke.load_scene(mesh_scene(tmp_path, meshes), [f"render.scao_mode={scao_mode}"])
    prep = jsmoke.prepare(scene)
    sm = prep.mesh
    parts = {p.settings.name: p for p in sm.parts}
    x = {n: sm.scao_x[p.start:p.stop] for n, p in parts.items()}
    lam = {n: scao_scale(p.vertices) for n, p in parts.items()}
    for n, xs in x.items():
        assert np.all(np.isfinite(xs)), n
        assert np.all(np.isfinite(sm.normals[parts[n].start:parts[n].stop])), n
    # duplicated vertices are merged on load: the soup is the tetrahedron
    assert len(parts["duplicated"].vertices) == 4
    np.testing.assert_array_equal(x["duplicated"], x["tetra"])
    # inverted winding: every bend changes sign, the convex body reads as concave (SCAO
    # darkens it: ao < 1), and its shading normals point inwards
    # (reversing a face reverses its corners: compare corner k with corner 2 - k)
    np.testing.assert_allclose(x["inverted"][:, ::-1], -x["tetra"], rtol=1e-6)
    assert np.all(x["tetra"] > 0) and np.all(x["inverted"] < 0)
    if scao_mode == "flat":
        # a single triangle: all three edges boundary, bend 0 (docs/MODEL.md 7.1), x = 0
        np.testing.assert_array_equal(x["single"], 0.0)
        # zero-area faces get x = 0, and are no neighbour's bend (7.1)
        zx = x["zero_area"]
        np.testing.assert_array_equal(zx[4:], 0.0)
        assert np.all(zx[:4] >= 0)
        # open box: a triangle on a side keeps the +pi/2 bends of its legs on box edges;
        # where a leg lies on the open rim the bend is 0, not pi: H = pi/4 instead of pi/2
        # (side 0.4: H_f = sum l beta / (4 A) = 0.4 (pi/2) k / (4 * 0.08))
        ob = x["open_box"][:, 0] / lam["open_box"]
        side = 0.4 * (np.pi / 2) / (4 * 0.08)
        assert set(np.round(ob / side, 6)) <= {1.0, 2.0}
        assert np.sum(np.isclose(ob, side)) == 4      # one triangle of each side on the rim
        # non-manifold edge: f0 takes f1 (runs the edge the other way, lowest index): a
        # valley of -pi/2 over one leg, H = 0.4 (-pi/2) / (4 * 0.08)
        nm = x["non_manifold"][:, 0] / lam["non_manifold"]
        np.testing.assert_allclose(nm, np.array([-1, -1, 1]) * 0.4 * np.pi / 2 / 0.32,
                                   rtol=1e-6)
    # the frame and its gradient with respect to the SCAO constants: finite
    fr, cfg = prep.frame(0), prep.cfg
    p = Params.from_scene(scene)
    img = np.asarray(render(p, fr, cfg))
    assert np.all(np.isfinite(img))
    g = jax.grad(lambda k: jnp.sum(render(p._replace(scao_ambient=k[0], scao_gain=k[1],
                                                     scao_ridge=k[2]), fr, cfg)))
    gk = np.asarray(g(jnp.asarray([p.scao_ambient, p.scao_gain, p.scao_ridge])))
    assert np.all(np.isfinite(gk)) and gk[0] > 0


# --- particles the camera or the light cannot see; the light inside a mesh ------------------

def smoke_scene(tmp_path, smoke, name="s.toml"):
    """The light in the middle of a closed box of side 1, looking down at a floor; the
    camera at z = 4 looking down -z; smoke without jitter, so that particles rise on
    straight lines over their slots (y <= 0.45, below the box). The scenes of this section
    differ in their smoke only, so they share one compile of the rasteriser and one shadow
    map."""
    text = textwrap.dedent("""
        [render]
        width = 32
        height = 32
        splat_bound = 16
        [camera]
        eye = [0.0, 0.6, 4.0]
        target = [0.0, 0.6, 0.0]
        near = 0.1
        [light]
        position = [0.0, 1.5, -1.0]
        target = [0.0, 0.0, -1.0]
        up = [0.0, 0.0, -1.0]
        near = 0.05
        shadow_map_size = 32
        [[mesh]]
        name = "box"
        primitive = "box"
        translate = [0.0, 1.5, -1.0]
        [[mesh]]
        name = "floor"
        primitive = "plane"
        subdivisions = 0
        scale = [8.0, 1.0, 8.0]
        scao = false
        [smoke]
        per_slot = 16
        jitter = 0.0
        spawn_jitter = 0.0
        buoyancy = 0.0
        rise_speed = 0.15
        radius = 0.1
        growth = 0.0
        {smoke}
        """).format(smoke=smoke)
    p = tmp_path / name
    p.write_text(text)
    return jsmoke.load_scene(p)


def test_particles_behind_the_camera_and_inside_the_near_plane_are_not_drawn(tmp_path):
    # Three columns: in front of the camera (view depth 5.05), between the eye and the near
    # plane (depth 0.05) and behind the eye (depth -4.95). Only the first may show, so the
    # frame equals that of the first column alone, and so does its gradient.
    three = smoke_scene(tmp_path, "grid = [1, 3]\nspacing = 5.0\ncenter = [0.0, 0.0, 3.95]",
                        name="three.toml")
    one = smoke_scene(tmp_path, "grid = [1, 1]\ncenter = [0.0, 0.0, -1.05]", name="one.toml")
    p3, p1 = jsmoke.prepare(three), jsmoke.prepare(one)
    pos = np.asarray(p3.frame(0).smoke.pos)[np.asarray(p3.frame(0).smoke.order) >= 0]
    depth = 4.0 - pos[:, 2]
    assert np.sum(depth > 5) == 16 and np.sum(np.abs(depth - 0.05) < 1e-5) == 16 \
        and np.sum(depth < 0) == 16
    params = Params.from_scene(three)
    a = np.asarray(render(params, p3.frame(0), p3.cfg))
    b = np.asarray(render(params, p1.frame(0), p1.cfg))
    no_smoke = render(params._replace(density=jnp.float32(0)), p1.frame(0), p1.cfg)
    assert np.abs(b - np.asarray(no_smoke)).max() > 1e-3       # the front column shows
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    da = jax.grad(lambda d: jnp.sum(render(params._replace(density=d), p3.frame(0), p3.cfg)))
    db = jax.grad(lambda d: jnp.sum(render(params._replace(density=d), p1.frame(0), p1.cfg)))
    assert float(da(params.density)) == pytest.approx(float(db(params.density)), rel=1e-5)


def test_particle_just_beyond_the_near_plane_is_a_footprint_error(tmp_path):
    # At view depth 0.15 a billboard of radius 0.1 spans ~50 px of a 32 px image: it is
    # drawn (GL draws it too), but not in a 16 px patch. prepare says what to raise.
    s = smoke_scene(tmp_path, "grid = [1, 1]\ncenter = [0.0, 0.0, 3.85]")
    with pytest.raises(FootprintError) as e:
        jsmoke.prepare(s)
    msg = str(e.value)
    assert "\n" not in msg and "raise splat_bound to at least" in msg


def test_light_inside_a_closed_box_and_smoke_outside_its_frustum(tmp_path):
    # The light sits in the middle of a closed box of side 1, looking down: the shadow map
    # holds the box's bottom wall, linear depth 0.5, in every texel. So inside the light's
    # frustum everything beyond the wall is in shadow: the floor's PCF factor is 0 and the
    # smoke's lit ~ 0. Outside the frustum the model answers lit = 1 (MODEL.md 4: the
    # shadow map is a spotlight's, 60 degrees here): smoke and floor there are lit as if the
    # box were not there. A point light enclosed by a mesh is not modelled beyond its shadow
    # map's frustum. Columns at x = 0 (under the light) and x = 1.6 (outside its frustum).
    s = smoke_scene(tmp_path, "grid = [2, 1]\nspacing = 1.6\ncenter = [0.8, 0.0, -1.0]")
    prep = jsmoke.prepare(s)
    fr, cfg = prep.frame(0), prep.cfg
    assert cfg.has_shadow
    np.testing.assert_allclose(np.asarray(fr.shadow_map), 0.5, rtol=1e-5)
    sm = fr.smoke
    real = np.asarray(sm.order) >= 0
    taps = shadow_taps(fr.light_view, fr.shadow_map, sm.pos)
    lit = np.asarray(soft_lit(taps, cfg.bias, s.params.softness))[real]
    inside = np.asarray(taps.inside)[real]
    x = np.asarray(sm.pos)[real, 0]
    np.testing.assert_array_equal(inside, x < 0.8)
    # sigma((0.5 + bias - z) / softness) with light depth z >= 1.05: <= sigma(-10.6)
    assert lit[inside].max() < 1e-4
    np.testing.assert_array_equal(lit[~inside], 1.0)
    # the floor the camera sees: PCF 0 inside the frustum, 1 outside
    view = fr.view
    world = lead(view.eye, 3) + fr.mesh.depth[..., None] * pixel_rays(view, cfg.width, cfg.height)
    floor = np.asarray(jnp.abs(world[..., 1]) < 1e-3)
    fin = np.asarray(shadow_taps(fr.light_view, fr.shadow_map, world).inside)
    sh = np.asarray(fr.mesh.shadow)
    assert (floor & fin).sum() > 10 and (floor & ~fin).sum() > 10
    assert sh[floor & fin].max() == 0.0 and sh[floor & ~fin].min() == 1.0
    # the smoke's image: on the right (the x = 1.6 column alone) lit = 1, exactly the
    # unshadowed density rho (A_s + I_L) coverage, and no softness in it; on the left
    # (x = 0) only the ambient part is left
    p = Params.from_scene(s)
    got = np.asarray(smoke_layer(p, fr, cfg))
    cov = np.asarray(fr.smoke.coverage_sum)[..., None]
    rho = np.asarray(cfg.smoke_albedo)
    il = np.asarray(fr.light_intensity)
    right = np.zeros(cov.shape[:2], bool)
    right[:, 24:] = True
    assert cov[right].max() > 1e-3 and cov[~right].max() > 1e-3
    unshadowed = float(p.density) * rho * (float(p.smoke_ambient) + il) * cov
    ambient = float(p.density) * rho * float(p.smoke_ambient) * cov
    np.testing.assert_allclose(got[right], unshadowed[right], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(got[~right], ambient[~right], rtol=1e-3, atol=1e-6)
    mask = jnp.asarray(right[..., None].astype(np.float32))
    gs = jax.grad(lambda v: jnp.sum(mask * smoke_layer(p._replace(softness=v), fr, cfg)))
    assert float(gs(p.softness)) == 0.0
    assert np.all(np.isfinite(np.asarray(render(p, fr, cfg))))


# --- shadow acne -------------------------------------------------------------------------------

def test_shadow_acne_grows_as_the_bias_goes_to_zero(tmp_path):
    # A lone floor that casts (and receives) its own shadow, the light 50 degrees off its
    # normal: every floor pixel is lit, so any PCF factor s < 1 is acne. The map holds the
    # floor's depth at texel centres, and 2x2 PCF compares a pixel's depth with taps up to a
    # texel away: ~0.043 world units here (fov 70, 128 texels, ~3.9 from the light), over
    # which the floor's light depth changes by ~0.043 tan(50 deg) ~ 0.05. So the bias must
    # exceed ~0.05, and with none about half the taps fail. Measured (32x32 frame, 620 floor
    # pixels in the light's frustum; fraction with s < 0.999, mean of 1 - s):
    #   bias 0.1: 0, 0            0.05: 0.13, 0.021        0.02: 0.57, 0.18
    #   bias 0.01: 0.80, 0.32     0.005: 0.91, 0.41        0.002: 0.95, 0.44
    #   bias 0: 0.997, 0.49 (half the taps, as argued)
    # The default scene (bias 0.05, a 512 map: texels 4x smaller) is on the clean side.
    text = textwrap.dedent("""
        smoke = false
        [render]
        width = 32
        height = 32
        [camera]
        eye = [0.0, 2.5, 4.0]
        target = [0.0, 0.0, 0.0]
        [light]
        position = [3.0, 2.5, 0.0]
        target = [0.0, 0.0, 0.0]
        shadow_map_size = 128
        fov_deg = 70.0
        [[mesh]]
        name = "floor"
        primitive = "plane"
        scale = [4.0, 1.0, 4.0]
        scao = false
        """)
    (tmp_path / "acne.toml").write_text(text)
    fractions, means = [], []
    for bias in (0.1, 0.05, 0.02, 0.01, 0.005, 0.002, 0.0):
        s = jsmoke.load_scene(tmp_path / "acne.toml", [f"light.bias={bias}"])
        fr = jsmoke.prepare(s).frame(0)
        world = lead(fr.view.eye, 3) + fr.mesh.depth[..., None] * pixel_rays(fr.view, 32, 32)
        floor = np.asarray(fr.mesh.depth < fr.view.far * 0.999)
        fin = floor & np.asarray(shadow_taps(fr.light_view, fr.shadow_map, world).inside)
        sh = np.asarray(fr.mesh.shadow)[fin]
        fractions.append(float(np.mean(sh < 0.999)))
        means.append(float(np.mean(1.0 - sh)))
    assert fin.sum() > 500
    assert fractions[0] == 0.0 and means[0] == 0.0
    assert all(a <= b for a, b in zip(fractions, fractions[1:])), fractions
    assert all(a < b for a, b in zip(means, means[1:])), means
    assert fractions[1] < 0.3 and fractions[-1] > 0.95, fractions
    assert 0.4 < means[-1] < 0.55, means


# --- LM's basin on the default scene -----------------------------------------------------------

# the default scene at 96 px, JAX targets
DEFAULT_SMALL = ["render.width=96", "render.height=96", "smoke.per_slot=24",
                 "light.shadow_map_size=64", "render.splat_bound=24"]
BASIN_RTOL = 1e-3     # JAX targets: a recovered start is exact to float32 rounding (~1e-6)


# the additive rung's parameters: the lit gain is density's there (density * g is what the
# images fix)
FITTED = tuple(n for n in PARAM_NAMES if n not in ("lit_gain", "bounce_gain"))


def test_lm_succeeds_from_95_percent_of_starts_within_50_percent():
    scene = jsmoke.load_scene(None, DEFAULT_SMALL)
    prep = jsmoke.prepare(scene)
    truth = truth_of(scene)
    targets = render_params(prep, truth)
    # every parameter x U(0.5, 1.5), independently; fitting all six (softness reaches the
    # default scene's image: its soft weight is unsaturated at 0.6)
    rng = np.random.default_rng(20)
    ok, traces = [], None
    for k in range(20):
        factors = rng.uniform(0.5, 1.5, len(FITTED))
        init = {n: truth[n] * f for n, f in zip(FITTED, factors)}
        res = fit(prep, targets, FITTED, init, truth, solver="lm", max_steps=50)
        ok.append(res.converged and res.max_relative_error < BASIN_RTOL)
        if k == 0:
            traces = dict(TRACE_COUNT)
        else:
            assert res.seconds_compile == 0.0       # a new start never recompiles
    assert TRACE_COUNT == traces
    assert np.mean(ok) >= 0.95, ok
