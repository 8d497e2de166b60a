"""Gradient checks: every differentiable stage and the whole frame, in float64,
central finite differences vs jax.jacfwd (forward mode, what LM uses) vs jax.grad (reverse
mode); a float32 check with its tolerances; points at the kinks.

Image-valued outputs are projected to a scalar with fixed random weights before they are
compared (jax.test_util.check_grads on an image scales its tolerance by the output size and
checks almost nothing).

float64: `prepare` is float32 by design (MODEL.md: floats are float32 unless a test asks for
float64; make_view, Params.make, make_consts, the mesh table and the bucketing all build
float32). Everything `prepare` returns is a constant of the fitted parameters (G-buffer,
shadow map, particle positions, fragment cache), so the checks cast the prepared FrameData
to float64 (`as_float64`) under the `x64` fixture: every operation that `render` applies to
the parameters then runs in float64, and the float32 inputs are just the (exactly
representable) data the function is evaluated on.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsmoke
from jsmoke._camera import make_view
from jsmoke._params import PARAM_NAMES, Params
from jsmoke._render import render, smoke_layer
from jsmoke._scao import ambient_occlusion
from jsmoke._shading import mesh_color
from jsmoke._shadow import Taps, shadow_taps, soft_lit, soft_lit_at
from jsmoke._splat import kernel, patches, soft_particle

SCENE = "tests/scenes/fit_softness.toml"   # softness reaches the image here (sigma unsaturated)
SMALL = ["render.width=32", "render.height=32", "smoke.per_slot=12", "render.splat_bound=16",
         "light.shadow_map_size=32"]

# float64 tolerances. Central differences with h = H_REL * |x|: truncation ~ h^2 |f'''|,
# rounding ~ 1e-16 |f| / h; with |f| ~ 30 and |x| ~ 0.05..3 both stay below ~1e-9 of the
# largest partial. Forward and reverse mode differ only by summation order.
H_REL = 1e-5
FD_RTOL = 1e-6       # of max(|partial|, largest partial * FD_FLOOR)
FD_FLOOR = 1e-3
AD_RTOL = 1e-10


def weights(shape, seed=0):
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape))


def as_float64(tree):
    """Cast every floating leaf of a pytree to float64 (integer leaves, None kept)."""
    def cast(a):
        a = jnp.asarray(a)
        return a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a
    return jax.tree.map(cast, tree)


def central_differences(f, x, h_rel=H_REL):
    x = np.asarray(x, np.float64)
    out = np.zeros_like(x)
    for i in range(x.size):
        h = h_rel * max(abs(x[i]), 1e-3)
        e = np.zeros_like(x)
        e[i] = h
        out[i] = (float(f(jnp.asarray(x + e))) - float(f(jnp.asarray(x - e)))) / (2 * h)
    return out


@functools.cache
def _jitted(f):
    """One compile per function, however many points it is checked at."""
    return jax.jit(f), jax.jit(jax.grad(f)), jax.jit(jax.jacfwd(f))


def prepare_float32(scene):
    """`prepare` in float32 (what the fit caches), inside a float64 test: the prepared
    frames are then cast with `as_float64` for the gradient check."""
    import jsmoke
    x64 = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        return jsmoke.prepare(scene)
    finally:
        jax.config.update("jax_enable_x64", x64)


def assert_every_drawn_parameter_reaches(g):
    """g [len(PARAM_NAMES)], the gradient in every parameter of a frame without `[smoke]
    bounce`: each partial but the bounce gain's is nonzero (the frame depends on it), and
    the bounce gain's is exactly 0 (nothing of its term is drawn)."""
    g = np.asarray(g)
    drawn = np.array([n != "bounce_gain" for n in PARAM_NAMES])
    assert np.all(np.abs(g[drawn]) > 1e-5 * np.abs(g).max()), dict(zip(PARAM_NAMES, g))
    assert np.all(g[~drawn] == 0.0), dict(zip(PARAM_NAMES, g))


def check_frame_gradient(scene, fr, cfg, names, seed):
    """check_gradient of sum(w * render(params)) in the parameters `names` (the others at
    the scene's values), w standard normal weights of `seed`, at the float64 frame `fr`;
    also that no partial vanishes (each parameter reaches the image). Returns the
    gradient."""
    from jsmoke._params import PARAM_NAMES, Params
    from jsmoke._render import render
    th0 = np.array([getattr(scene.params, k) for k in PARAM_NAMES])
    idx = jnp.asarray([PARAM_NAMES.index(n) for n in names])
    w = weights((cfg.height, cfg.width, 3), seed)

    def f(x):
        return jnp.sum(w * render(Params(*jnp.asarray(th0).at[idx].set(x)), fr, cfg))

    g = check_gradient(f, th0[np.asarray(idx)], list(names))
    assert np.all(np.abs(g) > 1e-5 * np.abs(g).max()), dict(zip(names, g))
    return g


def check_gradient(f, x, names=None, fd_rtol=FD_RTOL, fd_floor=FD_FLOOR, ad_rtol=AD_RTOL,
                   h_rel=H_REL, scale=None):
    """f: R^n -> R. Asserts jax.grad == jax.jacfwd (to ad_rtol) == central differences (to
    fd_rtol) relative to max(|partial|, fd_floor * largest partial), or to `scale` where
    given (a gradient size from elsewhere, for points where every partial is ~0); returns
    the reverse gradient."""
    x = jnp.asarray(x, jnp.float64)
    assert jax.eval_shape(f, x).dtype == jnp.float64
    jf, jrev, jfwd = _jitted(f)
    rev = np.asarray(jrev(x))
    fwd = np.asarray(jfwd(x))
    fd = central_differences(jf, x, h_rel)
    names = names or [str(i) for i in range(x.size)]
    # a gradient of zeros (a parameter that reaches nothing) would pass the bars below
    # vacuously; points where every partial is ~0 say so by passing `scale`
    assert scale is not None or np.abs(rev).max() > 0, f"every partial is 0: {names}"
    ref = fd_floor * np.abs(rev).max() if scale is None else scale
    scale = np.maximum(np.abs(rev), ref)
    assert np.all(np.isfinite(rev)) and np.all(np.isfinite(fwd))
    for i, n in enumerate(names):
        assert abs(fwd[i] - rev[i]) <= ad_rtol * scale[i] + 1e-300, (n, fwd[i], rev[i])
        assert abs(fd[i] - rev[i]) <= fd_rtol * scale[i] + 1e-300, (n, fd[i], rev[i])
    return rev


# --- the prepared scenes ----------------------------------------------------------------------

_PREPARED = {}


def prepared(shadow_mode="pixel", scao_mode="flat", cache=True):
    """The test scene, prepared once per mode (float32, as users run it)."""
    key = (shadow_mode, scao_mode, cache)
    if key not in _PREPARED:
        ov = SMALL + [f"render.shadow_mode={shadow_mode}", f"render.scao_mode={scao_mode}"]
        if not cache:
            ov.append("render.fragment_cache_mb=0")
        scene = jsmoke.load_scene(SCENE, ov)
        x64 = jax.config.jax_enable_x64
        jax.config.update("jax_enable_x64", False)
        try:
            _PREPARED[key] = (scene, jsmoke.prepare(scene))
        finally:
            jax.config.update("jax_enable_x64", x64)
    return _PREPARED[key]


def theta_of(scene):
    return np.array([getattr(scene.params, k) for k in PARAM_NAMES], np.float64)


MODES = [("pixel", "flat"), ("pixel", "smooth"), ("center", "flat"), ("center", "smooth")]


def test_cast_frame_is_float64(x64):
    scene, prep = prepared()
    leaves = jax.tree.leaves(prep.frames)
    assert all(x.dtype in (jnp.float32, jnp.int32, jnp.bool_) for x in leaves)  # as prepared
    fr = as_float64(prep.frame(0))
    assert all(x.dtype != jnp.float32 for x in jax.tree.leaves(fr))
    img = render(Params(*jnp.asarray(theta_of(scene))), fr, prep.cfg)
    assert img.dtype == jnp.float64


# --- the whole frame --------------------------------------------------------------------------

@pytest.mark.parametrize("shadow_mode, scao_mode", MODES)
def test_render_gradient_every_parameter(x64, shadow_mode, scao_mode):
    scene, prep = prepared(shadow_mode, scao_mode)
    assert prep.cfg.has_mesh and prep.cfg.has_smoke and prep.cfg.has_shadow
    assert prep.cfg.shadow_mode == shadow_mode
    fr, cfg = as_float64(prep.frame(0)), prep.cfg
    w = weights((cfg.height, cfg.width, 3))
    f = lambda th: jnp.sum(w * render(Params(*th), fr, cfg))
    g = check_gradient(f, theta_of(scene), PARAM_NAMES)
    # every fitted parameter reaches this frame (else the check above would be vacuous)
    assert_every_drawn_parameter_reaches(g)


@pytest.mark.parametrize("shadow_mode", ["pixel", "center"])
def test_render_gradient_without_fragment_cache(x64, shadow_mode):
    # the uncached path recomputes patches and shadow taps per call: the same function
    scene, prep = prepared(shadow_mode, "flat", cache=False)
    assert not prep.cfg.cached
    _, cached = prepared(shadow_mode, "flat")
    th = jnp.asarray(theta_of(scene))
    fr, cfg = as_float64(prep.frame(0)), prep.cfg
    w = weights((cfg.height, cfg.width, 3))
    f = lambda th: jnp.sum(w * render(Params(*th), fr, cfg))
    g = check_gradient(f, th, PARAM_NAMES)
    fc = as_float64(cached.frame(0))
    gc = jax.grad(lambda th: jnp.sum(w * render(Params(*th), fc, cached.cfg)))(th)
    # the two paths differ by float32 rounding of their (prepared) inputs only
    np.testing.assert_allclose(gc, g, rtol=1e-4, atol=1e-6 * np.abs(g).max())


# --- the stages -------------------------------------------------------------------------------

@pytest.mark.parametrize("shadow_mode", ["pixel", "center"])
def test_smoke_layer_gradient_density_softness_ambient(x64, shadow_mode):
    scene, prep = prepared(shadow_mode)
    fr, cfg = as_float64(prep.frame(0)), prep.cfg
    th0 = theta_of(scene)
    w = weights((cfg.height, cfg.width, 3), 1)
    idx = [PARAM_NAMES.index(n) for n in ("density", "softness", "smoke_ambient")]

    def f(x):
        th = jnp.asarray(th0).at[jnp.asarray(idx)].set(x)
        return jnp.sum(w * smoke_layer(Params(*th), fr, cfg))

    g = check_gradient(f, th0[idx], ["density", "softness", "smoke_ambient"])
    # alpha-additive: the smoke is linear in density
    assert g[0] == pytest.approx(float(f(jnp.asarray(th0[idx]))) / th0[idx[0]], rel=1e-10)


@pytest.mark.parametrize("scao_mode", ["flat", "smooth"])
def test_mesh_color_gradient_scao_constants(x64, scao_mode):
    scene, prep = prepared("pixel", scao_mode)
    layer = as_float64(prep.frame(0).mesh)
    x = np.asarray(layer.scao_x)
    assert (x > 0).any() and (x < 0).any()      # ridges and valleys: both branches of ao
    w = weights(layer.base.shape, 2)
    f = lambda k: jnp.sum(w * mesh_color(layer, k[0], k[1], k[2]))
    k0 = [scene.params.scao_ambient, scene.params.scao_gain, scene.params.scao_ridge]
    check_gradient(f, k0, ["scao_ambient", "scao_gain", "scao_ridge"])


@pytest.mark.parametrize("k", [(2.0, 0.5), (0.0, 0.0), (1e4, 1e4)])
def test_ambient_occlusion_gradient(x64, k):
    # x = lambda * H on both sides of the kink at 0 (fixed geometry, not a parameter)
    x = jnp.asarray([-2.0, -0.3, -1e-9, 0.0, 1e-9, 0.01, 0.7, 3.0])
    w = weights(x.shape, 3)
    f = lambda kk: jnp.sum(w * ambient_occlusion(x, kk[0], kk[1]))
    check_gradient(f, k, ["k_c", "k_r"])


# --- the soft shadow weight, at the shadow edge ---------------------------------------------

S = 8                                        # shadow-map texels a side
Z_OCC, Z_FAR, BIAS = 2.0, 20.0, 0.02


def light_and_map():
    light = make_view((0.0, 5.0, 0.0), (0.0, 0.0, 0.0), (0, 0, -1), 60.0, 1.0, 0.5, 30.0,
                      dtype=jnp.float64)
    smap = np.full((S, S), Z_FAR)
    smap[:, : S // 2] = Z_OCC                # an occluder over the columns s < 0.5: an edge
    return light, jnp.asarray(smap)


def edge_points(light, offsets):
    """World points whose texture s lies at `offsets` (in texels) from the edge column
    boundary s = 0.5, t inside a texel cell, at light depth Z_OCC + BIAS (the sigmoid's
    centre: the most sensitive place)."""
    tan = float(light.tan_half_fov)
    z = Z_OCC + BIAS
    s = 0.5 + np.asarray(offsets) / S
    t = np.full_like(s, (2 + 0.3) / S)
    x = (2 * s - 1) * tan * z               # light right = +x, up = -z, forward = -y
    y = 5.0 - z
    zz = -(2 * t - 1) * tan * z
    return jnp.asarray(np.stack([x, np.full_like(x, y), zz], -1))


def test_soft_lit_gradient_softness_and_depth_at_shadow_edge(x64):
    light, smap = light_and_map()
    # fragments whose 4 taps straddle the depth edge (offsets within +-1 texel of it), at
    # and around the sigmoid's centre
    pts = edge_points(light, [-0.45, -0.3, -0.1, 0.05, 0.25, 0.45])
    taps = shadow_taps(light, smap, pts)
    d = np.asarray(taps.depths)
    assert np.all((d.min(-1) == Z_OCC) & (d.max(-1) == Z_FAR))   # every one straddles it
    np.testing.assert_allclose(taps.z, Z_OCC + BIAS, rtol=1e-12)
    w = weights(taps.z.shape, 4)
    for dz in (0.0, 0.03, -0.07):            # at the centre, in the lit and the dark tail

        def f(x):
            t = Taps(taps.weights, taps.depths, taps.z + x[1], taps.inside)
            return jnp.sum(w * soft_lit(t, BIAS, x[0]))

        check_gradient(f, [0.05, dz], ["softness", "z"])


def test_soft_lit_gradient_through_the_light_projection(x64):
    # the query point moved along its light ray: (s, t) fixed, linear light depth scaled
    light, smap = light_and_map()
    pts = edge_points(light, [-0.4, -0.2, 0.3])
    w = weights((3,), 5)

    def f(x):
        p = light.eye[None, :] + (1.0 + x[1]) * (pts - light.eye[None, :])
        return jnp.sum(w * soft_lit(shadow_taps(light, smap, p), BIAS, x[0]))

    check_gradient(f, [0.05, 0.01], ["softness", "ray scale"])


def test_soft_lit_at_gradient_through_the_light_projection(x64):
    # the uncached sums' tap-by-tap weight, the same points and moves, both soft weights
    light, smap = light_and_map()
    pts = edge_points(light, [-0.4, -0.2, 0.3])
    w = weights((3,), 5)
    for one_sided in (False, True):

        def f(x, one_sided=one_sided):
            p = light.eye[None, :] + (1.0 + x[1]) * (pts - light.eye[None, :])
            return jnp.sum(w * soft_lit_at(light, smap, p, BIAS, x[0], one_sided))

        check_gradient(f, [0.05, 0.01], ["softness", "ray scale"])


def test_soft_lit_lateral_kink_at_texel_centres(x64):
    # The bilinear weights are piecewise linear in s: lit is continuous across a texel
    # centre, its derivative jumps there (fixed geometry, not a fitted parameter). Inside a
    # cell AD matches central differences; on a centre it matches one of the one-sided ones.
    light, smap = light_and_map()
    base = edge_points(light, [0.0])[0]
    tan = float(light.tan_half_fov)
    z = Z_OCC + BIAS
    ds = 2 * tan * z / S                     # world x per texel at this depth

    def lit_at(u):                           # u: offset from the edge, in texels
        p = base + jnp.asarray([1.0, 0.0, 0.0]) * (u * ds)
        return soft_lit(shadow_taps(light, smap, p[None]), BIAS, 0.05)[0]

    h = 1e-6
    for u in (-0.3, 0.2):                    # inside cells
        fd = (lit_at(u + h) - lit_at(u - h)) / (2 * h)
        assert float(jax.grad(lit_at)(u)) == pytest.approx(float(fd), rel=1e-6)
    for u in (-0.5, 0.5):                    # on the texel centres either side of the edge
        left = (lit_at(u) - lit_at(u - h)) / h
        right = (lit_at(u + h) - lit_at(u)) / h
        assert abs(float(left - right)) > 1e-2                # a real kink
        g = float(jax.grad(lit_at)(u))
        assert min(abs(g - float(left)), abs(g - float(right))) < 1e-4
    # across the edge itself (u = 0, between two texel centres) lit is smooth
    fd = (lit_at(h) - lit_at(-h)) / (2 * h)
    assert float(jax.grad(lit_at)(0.0)) == pytest.approx(float(fd), rel=1e-6)


# --- soft particles: the fade's ends --------------------------------------------------------

@pytest.mark.parametrize("x_end", [0.0, 1.0, 0.5])
def test_soft_particle_fade_is_c1_at_its_ends(x64, x_end):
    # C(x) = 0.5 (2 sat(x))^2 below 1/2, 1 - 0.5 (2 sat(1 - x))^2 above: value and slope
    # continuous at x = 0 and 1 (slope 0 on both sides) and at 1/2 (slope 2 / delta)
    delta, zf = 0.3, 1.7
    phi = lambda zs: soft_particle(zs, zf, delta)
    zs0 = zf + x_end * delta
    h = 1e-7
    g = float(jax.grad(phi)(zs0))
    left = float((phi(zs0) - phi(zs0 - h)) / h)
    right = float((phi(zs0 + h) - phi(zs0)) / h)
    want = 2.0 / delta if x_end == 0.5 else 0.0
    for v in (g, left, right):
        assert v == pytest.approx(want, abs=1e-5 / delta)
    assert float(jax.jacfwd(phi)(zs0)) == pytest.approx(g, abs=1e-12)


def test_alpha_gradient_at_fade_ends_and_footprint_edge(x64):
    # One billboard in front of a wall: the wall's depth puts the fragments at x = 0 (where
    # the fade starts), x = 1 (where it ends) or x = 1/2, and the radius puts one pixel
    # centre exactly on the kernel's support edge |q| = 1 (and just inside, just outside).
    # alpha = density kappa f phi: d/d density exact; d/d (radius, wall depth) C^1 there.
    W = H = 32
    view = make_view((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), (0, 1, 0), 40.0, 1.0, 0.1, 50.0,
                     dtype=jnp.float64)
    pos = jnp.asarray([[0.0, 0.0, 0.0]])     # view depth 5
    tan = float(view.tan_half_fov)
    col, row = 16 + 5, 16                    # this pixel centre at |q| = 1
    sx = ((col + 0.5) / W * 2 - 1) * tan
    sy = (1 - (row + 0.5) / H * 2) * tan
    r_edge = 5.0 * np.hypot(sx, sy)
    delta = 0.3
    w = weights((H * W + 1,), 6).at[-1].set(0.0)

    def alpha_sum(x):                        # x = (density, radius, wall depth)
        pt = patches(view, W, H, 24, pos, x[1][None])
        zs = jnp.full((H * W,), x[2])[jnp.minimum(pt.index, H * W - 1)]
        a = x[0] * pt.kernel * soft_particle(zs, pt.depth[:, None, None], delta)
        return jnp.sum(w[pt.index] * a)

    pt = patches(view, W, H, 24, pos, jnp.asarray([r_edge]))
    i = np.nonzero(np.asarray(pt.index[0]) == row * W + col)
    q2 = ((np.asarray(pt.world[0])[i] - 0.0) ** 2)[:, :2].sum() / r_edge ** 2
    assert q2 == pytest.approx(1.0, abs=1e-12) and float(pt.kernel[0][i][0]) < 1e-24
    # the gradient's size at a smooth point, for the ends where every partial is ~0
    ref = np.abs(np.asarray(jax.grad(alpha_sum)(jnp.asarray([0.05, 0.8 * r_edge,
                                                             5.0 + 0.5 * delta])))).max()
    for wall in (5.0, 5.0 + delta, 5.0 + 0.5 * delta):     # phi at x = 0, x = 1, x = 1/2
        for r in (r_edge, r_edge * (1 + 1e-9), r_edge * (1 - 1e-9)):
            check_gradient(alpha_sum, [0.05, r, wall], ["density", "radius", "wall depth"],
                           h_rel=1e-8, fd_rtol=1e-5, scale=ref)


def test_kernel_is_c1_at_the_footprint_edge(x64):
    # kappa(q) = max(0, 1 - |q|^2)^2: slope 0 on both sides of |q| = 1
    for q2 in (1.0 - 1e-9, 1.0, 1.0 + 1e-9):
        g = float(jax.grad(kernel)(q2))
        assert abs(g) < 1e-8
    assert float(jax.grad(kernel)(0.25)) == pytest.approx(-2 * 0.75, rel=1e-12)


# --- float32 ----------------------------------------------------------------------------------

@pytest.mark.parametrize("shadow_mode", ["pixel", "center"])
def test_float32_gradient_matches_float64(shadow_mode):
    # What the fit runs, against the float64 gradient of the same prepared frame.
    # AD in float32: each partial is a sum over ~3000 pixels (~5000 fragments) of float32
    # products, so its relative error is ~ sqrt(N) * 6e-8 ~ 1e-6..1e-5 (observed: <= 6e-6
    # of the partial, softness worst, its sigmoid terms cancelling). Bar: 3e-5 of each
    # partial + 1e-7 of the largest (~8x margin). Forward and reverse mode meet the same bar.
    # Central differences in float32 need h ~ eps^(1/3) |x| = 5e-3 |x| (error ~ h^2 |f'''|
    # + eps |f| / h, ~2e-5 of |f| / |x|); observed <= 2.6e-3 of the partial and <= 1.4e-4 of
    # the largest. Bar: 3e-3 of each partial + 3e-4 of the largest (~20x: the differences'
    # noise moves with the rounding of each evaluation).
    scene, prep = prepared(shadow_mode)
    fr, cfg = prep.frame(0), prep.cfg
    th = theta_of(scene)
    w = np.random.default_rng(0).standard_normal((cfg.height, cfg.width, 3))
    w32 = jnp.asarray(w, jnp.float32)
    f32 = lambda t: jnp.sum(w32 * render(Params(*t), fr, cfg))
    x32 = jnp.asarray(th, jnp.float32)
    rev32 = np.asarray(jax.jit(jax.grad(f32))(x32), np.float64)
    fwd32 = np.asarray(jax.jit(jax.jacfwd(f32))(x32), np.float64)
    fd32 = central_differences(jax.jit(f32), th.astype(np.float32), h_rel=5e-3)
    assert rev32.dtype == np.float64 and np.asarray(x32).dtype == np.float32
    jax.config.update("jax_enable_x64", True)
    try:
        fr64 = as_float64(fr)
        w64 = jnp.asarray(w)
        f64 = lambda t: jnp.sum(w64 * render(Params(*t), fr64, cfg))
        ref = np.asarray(jax.jit(jax.grad(f64))(jnp.asarray(th)))
    finally:
        jax.config.update("jax_enable_x64", False)
    big = np.abs(ref).max()
    for name, got, rel, floor in (("reverse", rev32, 3e-5, 1e-7), ("forward", fwd32, 3e-5, 1e-7),
                                  ("differences", fd32, 3e-3, 3e-4)):
        err = np.abs(got - ref)
        bar = rel * np.abs(ref) + floor * big
        assert np.all(err <= bar), (name, dict(zip(PARAM_NAMES, err / np.maximum(bar, 1e-30))))
