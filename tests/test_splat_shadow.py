"""Billboard splatting, soft particles and the shadow-map lookups (MODEL.md section 4)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jsmoke._camera import make_view
from jsmoke._shadow import hard_lit, shadow_taps, soft_lit
from jsmoke._splat import (
    KERNEL_INTEGRAL,
    FootprintError,
    accumulate,
    check_footprint,
    coverage,
    footprint_px,
    patches,
    required_bound,
    soft_particle,
)

W, H = 96, 80
VIEW = make_view((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), (0, 1, 0), 40.0, W / H, 0.1, 50.0)


def splat_one(center, radius, bound=64, depth=None):
    pos = jnp.asarray([center], jnp.float32)
    rad = jnp.asarray([radius], jnp.float32)
    pt = patches(VIEW, W, H, bound, pos, rad)
    depth = jnp.full((H, W), 50.0) if depth is None else depth
    cov = coverage(pt, jnp.ones(1), depth, 0.3)
    return accumulate(cov, pt.index, W, H), pt


@pytest.mark.parametrize("center", [(0.0, 0.0, 0.0), (0.31, -0.17, 1.2), (-0.5, 0.4, -2.0)])
def test_one_billboard_sums_to_kernel_integral(center):
    r = 0.35
    img, pt = splat_one(center, r)
    z = 5.0 - center[2]
    f = H / (2 * np.tan(np.radians(20.0)))
    expect = KERNEL_INTEGRAL * (r * f / z) ** 2       # pixels covered, weighted by kappa
    assert float(img.sum()) == pytest.approx(expect, rel=2e-3)
    assert float(img.max()) <= 1.0 + 1e-6
    # the peak is at the projected centre
    i, j = np.unravel_index(np.argmax(np.asarray(img)), img.shape)
    cx = (center[0] / (z * np.tan(np.radians(20.0)) * W / H) + 1) / 2 * W
    cy = (1 - center[1] / (z * np.tan(np.radians(20.0)))) / 2 * H
    assert abs(j + 0.5 - cx) <= 1.0 and abs(i + 0.5 - cy) <= 1.0


def test_kernel_value_at_pixel_centre():
    # a pixel-centre ray through the billboard plane at q gives kappa(q) exactly
    img, pt = splat_one((0.0, 0.0, 0.0), 0.5, bound=64)
    k = np.asarray(pt.kernel[0])
    assert k.max() <= 1.0 and k.min() >= 0.0
    assert np.all(np.asarray(pt.index)[0][k > 0] < W * H)
    # kappa(q) = (1 - |q|^2)^2 worked out per pixel: the ray through pixel (i, j)'s centre
    # meets the billboard's plane (view depth 5) at x = 5 tan(fov/2) aspect (2 (j + .5) / W - 1)
    t = np.tan(np.radians(20.0))
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    x, y = 5.0 * t * W / H * (2 * jj / W - 1), 5.0 * t * (1 - 2 * ii / H)
    np.testing.assert_allclose(np.asarray(img), np.maximum(1 - (x * x + y * y) / 0.25, 0) ** 2,
                               atol=2e-6)


def test_footprint_bound_error_names_the_bound():
    pos = jnp.asarray([[0.0, 0.0, 4.0]])      # 1 unit from the eye: large
    rad = jnp.asarray([0.4])
    fp = float(footprint_px(VIEW, H, pos, rad)[0])
    f = H / (2 * np.tan(np.radians(20.0)))
    assert fp == pytest.approx(2 * 0.4 * f / 1.0, rel=1e-5)
    with pytest.raises(FootprintError, match=f"at least {required_bound(fp)}"):
        check_footprint(VIEW, H, 32, pos, rad)
    check_footprint(VIEW, H, required_bound(fp), pos, rad)   # just enough: no error
    # the bound is really enough: nothing of the sprite is lost
    img, _ = splat_one((0.0, 0.0, 4.0), 0.4, bound=required_bound(fp))
    assert float(img.sum()) == pytest.approx(KERNEL_INTEGRAL * (0.4 * f) ** 2, rel=2e-3)


def test_particles_behind_camera_or_near_plane_are_not_drawn():
    for z in (5.0, 5.05, 7.0):       # on the eye, inside near, behind
        img, _ = splat_one((0.0, 0.0, z), 0.2)
        assert float(img.sum()) == 0.0
    assert float(footprint_px(VIEW, H, jnp.asarray([[0, 0, 7.0]]), jnp.asarray([0.2]))[0]) == 0


def test_soft_particle_curve():
    x = jnp.asarray([-1.0, 0.0, 0.25, 0.5, 0.75, 1.0, 2.0])
    c = np.asarray(soft_particle(x * 0.4, 0.0, 0.4))
    np.testing.assert_allclose(c, [0, 0, 0.125, 0.5, 0.875, 1, 1], atol=1e-6)


def test_fragment_behind_opaque_contributes_nothing():
    depth = jnp.full((H, W), 4.0)   # an opaque wall at view depth 4 in front of the particle
    img, _ = splat_one((0.0, 0.0, 0.0), 0.3, depth=depth)
    assert float(img.sum()) == 0.0
    depth = jnp.full((H, W), 5.15)  # the wall 0.15 behind the particle: half-way up the fade
    img2, _ = splat_one((0.0, 0.0, 0.0), 0.3, depth=depth)
    full, _ = splat_one((0.0, 0.0, 0.0), 0.3)
    assert float(img2.sum()) == pytest.approx(0.5 * float(full.sum()), rel=1e-4)


LIGHT = make_view((0.0, 5.0, 0.0), (0.0, 0.0, 0.0), (0, 0, -1), 60.0, 1.0, 0.5, 20.0)


def flat_map(depth, size=16):
    return jnp.full((size, size), depth, jnp.float32)


def test_soft_weight_is_half_at_occluder_depth():
    # margin 0 is a symmetric point (any centred sigmoid gives 0.5); it catches a bias of
    # the wrong sign (z_map - bias); unequal margins: test_formulas' soft_lit tests
    # points at linear light depth exactly z_map + bias
    pts = jnp.asarray([[0.1, 5.0 - 3.0 - 0.02, -0.2], [0.0, 5.0 - 3.0 - 0.02, 0.0]])
    taps = shadow_taps(LIGHT, flat_map(3.0), pts)
    np.testing.assert_allclose(np.asarray(taps.z), 3.02, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(soft_lit(taps, 0.02, 0.05)), 0.5, atol=1e-5)


def test_soft_weight_tends_to_hard_test():
    y = np.linspace(-1.0, 1.0, 41).astype(np.float32)
    y = y[np.abs(y) > 0.01]
    pts = jnp.asarray(np.stack([0.2 * np.ones_like(y), 5.0 - 3.0 + y, 0.1 * np.ones_like(y)], 1))
    taps = shadow_taps(LIGHT, flat_map(3.0), pts)
    hard = np.asarray(hard_lit(taps, 0.0))
    np.testing.assert_array_equal(hard, (np.asarray(taps.z) <= 3.0).astype(np.float32))
    errs = [np.abs(np.asarray(soft_lit(taps, 0.0, s)) - hard).max() for s in (0.1, 0.01, 0.001)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-4


def test_outside_light_frustum_is_lit():
    pts = jnp.asarray([[30.0, 0.0, 0.0], [0.0, 6.0, 0.0], [0.0, -30.0, 0.0]])
    taps = shadow_taps(LIGHT, flat_map(1.0), pts)
    np.testing.assert_array_equal(np.asarray(soft_lit(taps, 0.0, 0.05)), 1.0)
    np.testing.assert_array_equal(np.asarray(hard_lit(taps, 0.0)), 1.0)


def test_bilinear_taps_weights_and_clamp():
    m = np.zeros((4, 4), np.float32)
    m[:, 2:] = 10.0        # columns s >= 0.5 hold 10, the rest 0
    pts = jnp.asarray([[0.0, 0.0, 0.0]])   # straight below the light: s = t = 0.5
    taps = shadow_taps(LIGHT, jnp.asarray(m), pts)
    np.testing.assert_allclose(np.asarray(taps.weights).sum(-1), 1.0, rtol=1e-6)
    # halfway between texel centres 1 and 2: equal weights on 0 and 10
    np.testing.assert_allclose(np.sort(np.asarray(taps.depths)[0]), [0, 0, 10, 10])
    np.testing.assert_allclose(np.asarray(taps.weights)[0], 0.25, atol=1e-5)
    # (equal weights check little: the off-centre taps are test_formulas'.) The clamp: near
    # either edge of the map the taps past it take the edge column, so a point's four depths
    # are all 0 or all 10; without the clamp index -1 would wrap to the 10 column
    edge = shadow_taps(LIGHT, jnp.asarray(m), jnp.asarray([[2.7, 0.0, 0.0], [-2.7, 0.0, 0.0]]))
    d = np.asarray(edge.depths)
    assert np.all(np.asarray(edge.inside))
    assert sorted(d[:, 0]) == [0.0, 10.0] and np.all(d == d[:, :1])
