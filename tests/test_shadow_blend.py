"""`[render] shadow_mode = "blend"` (MODEL.md 4): the external shadow looked up per fragment
at w_beta = (1 - beta) w + beta c, beta = `render.shadow_blend`, in both back ends.

- beta = 0 is pixel mode bit for bit, beta = 1 is center mode's lookup (to rounding);
- the lit value of single fragments, from the shadow map by hand (numpy), at beta = 0.3;
- JAX-GL parity per buffer: additive, over and wboit, with opacity shadow maps, with
  falloff and with a spot cone;
- the fit's cached fragments give the uncached render, in every cache the mode reaches;
- the scene key's errors, and that the other modes ignore it;
- float64 central differences vs jacfwd vs grad in density and softness.

GL tests skip with the reason when no OpenGL context can be made, except under CI=true.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from test_gradients import as_float64, check_frame_gradient, prepare_float32

import jsmoke
from jsmoke import _fragcache
from jsmoke._compare import (
    ACCUMULATION,
    FINAL_FRAME,
    MESH_SHADING,
    REVEALAGE,
    SMOKE_LAYER,
    TRANSMITTANCE,
    jax_buffers,
)
from jsmoke._render import render_params
from jsmoke._scene import SceneError
from jsmoke._shadow import shadow_point
from jsmoke._splat import patches

SCENES = Path(__file__).resolve().parent / "scenes"
SMALL = ["render.width=48", "render.height=48"]
BLEND = ["render.shadow_mode=blend"]
# the light's spot cone (MODEL.md 8.2), a factor evaluated where the falloff is
CONE = ["light.spot_cutoff_deg=18", "light.spot_beam_deg=8"]


def blend(beta):
    return BLEND + [f"render.shadow_blend={beta}"]


def load(path, ov):
    return jsmoke.load_scene(SCENES / path, SMALL + ov)


# --- the two ends ------------------------------------------------------------------------------

ENDS = {
    "additive": ("gl_box_sphere.toml", []),
    "additive_uncached": ("gl_box_sphere.toml", ["render.fragment_cache_mb=0"]),
    "over": ("over_box_sphere.toml", []),
    "opacity": ("opacity_box_sphere.toml", []),
}


@pytest.mark.parametrize("name", list(ENDS))
def test_beta_zero_is_pixel_and_one_is_center(name):
    path, ov = ENDS[name]
    pixel = jax_buffers(load(path, ov + ["render.shadow_mode=pixel"]))
    zero = jax_buffers(load(path, ov + blend(0.0)))
    for buf in ("frames", "smoke"):
        # the same taps, the same sums: equal to float32 rounding (two programs, which the
        # compiler may fuse and associate differently)
        np.testing.assert_allclose(zero[buf], pixel[buf], rtol=1e-5, atol=1e-6, err_msg=buf)
    center = jax_buffers(load(path, ov + ["render.shadow_mode=center"]))
    one = jax_buffers(load(path, ov + blend(1.0)))
    assert np.abs(pixel["smoke"] - center["smoke"]).max() > 0.02   # the modes differ
    for buf in ("frames", "smoke"):
        # the same taps at c, once a particle against once a fragment: sums associated
        # differently, nothing else
        np.testing.assert_allclose(one[buf], center[buf], rtol=1e-5, atol=2e-6)


# --- one fragment by hand ----------------------------------------------------------------------

def numpy_lit(light, smap, bias, softness, x):
    """lit(x) [N] at world points x [N, 3], float64, from section 4's formula: project into
    the light, 4 texels around (s, t) (centres at (i + 0.5)/S, clamped), bilinear weights,
    sigma((z_i + bias - z) / softness); 1 outside the frustum."""
    g = lambda k: np.asarray(getattr(light, k), np.float64)
    d = x - g("eye")
    z = d @ g("forward")
    t, a = float(light.tan_half_fov), float(light.aspect)
    s_ = 0.5 * ((d @ g("right")) / (z * t * a) + 1.0)
    t_ = 0.5 * ((d @ g("up")) / (z * t) + 1.0)
    size = smap.shape[0]
    u, v = s_ * size - 0.5, t_ * size - 0.5
    i0, j0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - i0, v - j0
    c = lambda i: np.clip(i, 0, size - 1)
    lit = np.zeros(len(x))
    for di, dj, w in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)),
                      (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
        zi = smap[c(j0 + dj), c(i0 + di)].astype(np.float64)
        lit += w / (1.0 + np.exp(-(zi + bias - z) / softness))
    inside = (z > float(light.near)) & (z < float(light.far)) & (s_ >= 0) & (s_ <= 1) \
        & (t_ >= 0) & (t_ <= 1)
    return np.where(inside, lit, 1.0)


def test_fragment_lit_by_hand():
    beta = 0.3
    scene = load("gl_box_sphere.toml", blend(beta) + ["params.softness=0.2"])
    prep = jsmoke.prepare(scene)
    cfg, fr = prep.cfg, prep.frame(0)
    assert cfg.cached and cfg.shadow_blend == beta
    sm = fr.smoke
    # the code's per-fragment lit, from the fragments the cache is built of (patch order)
    idx, cov, w4, m4, part, outside = _fragcache._fragments(
        fr.view, fr.light_view, fr.shadow_map, cfg.bias, cfg.width, cfg.height, cfg.buckets,
        sm.pos, sm.radius, sm.fade, fr.mesh.depth, cfg.soft_fade_distance, "blend",
        beta=beta)
    s = scene.params.softness
    sig = 1.0 / (1.0 + np.exp(-np.asarray(m4, np.float64) / s))
    cov = np.asarray(cov, np.float64)
    live = cov > 0
    code = (np.sum(np.asarray(w4) * sig, -1) + np.asarray(outside))[live] / cov[live]
    # each fragment's w (the billboard geometry, not under test) and its particle's c
    world = np.concatenate([
        np.asarray(patches(fr.view, cfg.width, cfg.height, b, sm.pos[o:o + n],
                           sm.radius[o:o + n]).world).reshape(-1, 3)
        for (b, n), o in zip(cfg.buckets, np.cumsum([0] + [n for _, n in cfg.buckets]))],
        0).astype(np.float64)[live]
    c = np.asarray(sm.pos, np.float64)[np.asarray(part)][live]
    smap = np.asarray(fr.shadow_map)
    hand = lambda x: numpy_lit(fr.light_view, smap, cfg.bias, s, x)
    want = hand((1 - beta) * world + beta * c)
    np.testing.assert_allclose(code, want, atol=2e-5)
    # the check tells w_beta from w, from c and from the mirrored mix (1 - beta) c + beta w
    for other in (world, c, (1 - beta) * c + beta * world):
        assert np.abs(hand(other) - want).max() > 0.05


def test_shadow_point_formula():
    w = jnp.asarray([[[[1.0, 2.0, 3.0]]]])
    c = jnp.asarray([[5.0, -2.0, 0.0]])
    assert shadow_point(w, c, "pixel") is w
    np.testing.assert_allclose(shadow_point(w, c, "blend", 0.25)[0, 0, 0], [2.0, 1.0, 2.25])
    with pytest.raises(ValueError, match="beta"):
        shadow_point(w, c, "blend")


# --- parity with GL ----------------------------------------------------------------------------

PARITY = {
    "additive": ("gl_box_sphere.toml", []),
    "additive_uncached": ("gl_box_sphere.toml", ["render.fragment_cache_mb=0"]),
    "over": ("over_box_sphere.toml", []),
    "opacity": ("opacity_box_sphere.toml", []),
    "over_opacity": ("opacity_box_sphere.toml", ["smoke.blend=over"]),
    "wboit": ("over_box_sphere.toml", ["smoke.blend=wboit"]),
    "additive_falloff": ("gl_box_sphere.toml", ["light.falloff=inverse_square"]),
    "over_cone": ("over_box_sphere.toml", CONE),
    "smoke_only_falloff": ("gl_smoke_only.toml", ["light.falloff=inverse_square"]),
}


@pytest.mark.gl
@pytest.mark.parametrize("name", list(PARITY))
def test_parity_per_buffer(gl, name):
    path, ov = PARITY[name]
    scene = load(path, ov + blend(0.3))
    prep = jsmoke.prepare(scene)
    cached = prep.cfg.cached or prep.frames.smoke.opacity is not None
    assert cached == ("uncached" not in name and name != "smoke_only_falloff")
    res = gl.render_scene(scene, mesh=prep.mesh)
    jx = jax_buffers(scene, prep)
    for other in ("pixel", "center"):       # the mode shows: the parity checks its lookup
        off = jax_buffers(load(path, ov + [f"render.shadow_mode={other}"]))
        assert np.abs(off["smoke"] - jx["smoke"]).max() > 2e-3, other
    bars = [("smoke", SMOKE_LAYER)]
    if prep.cfg.has_mesh:
        bars += [("mesh", MESH_SHADING), ("frames", FINAL_FRAME)]
    else:
        bars += [("frames", SMOKE_LAYER)]
    if prep.cfg.blend == "over":
        bars.append(("transmittance", TRANSMITTANCE))
    if prep.cfg.blend == "wboit":
        bars.append(("revealage", REVEALAGE))
    for k in range(prep.count):
        for buf, bar in bars:
            missed = bar.failures(getattr(res, buf)[k], jx[buf][k])
            assert not missed, f"{name} {buf} {k}: {missed}"
        if prep.cfg.blend == "wboit":
            share = ACCUMULATION.share(res.accumulation[k], jx["accumulation"][k])
            assert share >= ACCUMULATION.fraction, (name, k, share)


@pytest.mark.gl
def test_gl_beta_one_is_center(gl):
    # splat.frag at w_beta = c per fragment, splat.vert at c per particle: the same taps
    one = load("gl_box_sphere.toml", blend(1.0))
    center = load("gl_box_sphere.toml", ["render.shadow_mode=center"])
    a, b = gl.render_scene(one).smoke, gl.render_scene(center).smoke
    assert not SMOKE_LAYER.failures(a[0], b[0])


# --- the fit's caches --------------------------------------------------------------------------

CACHES = {
    "additive": ("gl_box_sphere.toml", []),
    "over": ("over_box_sphere.toml", []),
    "wboit": ("over_box_sphere.toml", ["smoke.blend=wboit"]),
    "opacity": ("opacity_box_sphere.toml", []),
    "additive_falloff": ("gl_box_sphere.toml", ["light.falloff=inverse_square"]),
    "additive_cone": ("gl_box_sphere.toml", CONE),
}


@pytest.mark.parametrize("name", list(CACHES))
def test_cached_is_uncached(name):
    path, ov = CACHES[name]
    scene = load(path, ov + blend(0.3))
    cached = jsmoke.prepare(scene)
    plain = jsmoke.prepare(load(path, ov + blend(0.3) + ["render.fragment_cache_mb=0"]))
    assert cached.cfg.cached or cached.frames.smoke.opacity is not None
    assert not plain.cfg.cached and plain.frames.smoke.opacity is None
    p = scene.param_values()
    a, b = render_params(cached, p), render_params(plain, p)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-6)
    pixel = jsmoke.prepare(load(path, ov + ["render.shadow_mode=pixel"]))
    assert np.abs(render_params(pixel, p) - a).max() > 2e-3     # blend's taps were cached


# --- the scene key -----------------------------------------------------------------------------

@pytest.mark.parametrize("value, says", [("1.5", "must be <= 1.0, got 1.5"),
                                         ('"x"', "expected a number, got 'x'"),
                                         ("-0.1", "must be >= 0")])
def test_key_errors(value, says):
    with pytest.raises(SceneError) as e:
        load("gl_box_sphere.toml", BLEND + [f"render.shadow_blend={value}"])
    msg = str(e.value)
    assert "render.shadow_blend" in msg and says in msg and "\n" not in msg


def test_key_default_and_ignored_by_other_modes():
    scene = load("gl_box_sphere.toml", BLEND)
    assert scene.render.shadow_blend == 0.5
    assert jsmoke.prepare(scene).cfg.shadow_blend == 0.5
    for mode in ("pixel", "center"):
        a = jsmoke.prepare(load("gl_box_sphere.toml", [f"render.shadow_mode={mode}"]))
        b = jsmoke.prepare(load("gl_box_sphere.toml", [f"render.shadow_mode={mode}",
                                                       "render.shadow_blend=0.9"]))
        assert a.cfg == b.cfg and a.cfg.shadow_blend is None     # no recompile, no effect
        p = scene.param_values()
        assert np.array_equal(render_params(a, p), render_params(b, p))


# --- gradients ---------------------------------------------------------------------------------

GRAD_SCENE = SCENES / "fit_softness.toml"
GRAD_SMALL = ["render.width=32", "render.height=32", "smoke.per_slot=12",
              "render.splat_bound=16", "light.shadow_map_size=32"] + blend(0.3)
GRAD_CASES = {
    "additive": [],
    "additive_uncached": ["render.fragment_cache_mb=0"],
    "over": ["smoke.blend=over", "params.density=0.2"],
}


@pytest.mark.parametrize("case", list(GRAD_CASES))
def test_gradient_density_softness(x64, case):
    scene = jsmoke.load_scene(GRAD_SCENE, GRAD_SMALL + GRAD_CASES[case])
    prep = prepare_float32(scene)
    assert prep.cfg.cached == ("uncached" not in case)
    assert prep.cfg.shadow_mode == "blend"
    fr, cfg = as_float64(prep.frame(0)), prep.cfg
    check_frame_gradient(scene, fr, cfg, ("density", "softness"), 5)
