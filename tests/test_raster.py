"""Rasteriser against analytic depths and a brute-force reference (every triangle against
every pixel centre, float64 numpy)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jsmoke._camera import look_at_basis, make_view, to_view_space
from jsmoke._raster import (
    RasterTarget,
    host_tile_counts,
    rasterize,
    rasterize_jit,
    rasterize_many,
    rasterize_many_once_jit,
    shadow_map,
    tile_budget,
    tile_capacity,
    tile_counts,
)

# Tolerances, one per buffer.
DEPTH_RTOL = 1e-5  # analytic planes: float32 ray-plane depth
REF_DEPTH_ATOL = 1e-4  # against the float64 reference where the faces agree
REF_BARY_ATOL = 1e-3  # barycentrics of small far triangles are less well conditioned
FACE_AGREE = 0.995  # fraction of pixels whose face id matches (edges may go either way)


def _rays64(view, width, height, bottom_up=False):
    """pixel_rays / texel_rays in float64 numpy, (H, W, 3)."""
    f, r, u = (np.asarray(x, np.float64) for x in (view.forward, view.right, view.up))
    t, a = float(view.tan_half_fov), float(view.aspect)
    j = (np.arange(width) + 0.5) / width * 2.0 - 1.0
    i = (np.arange(height) + 0.5) / height * 2.0 - 1.0
    i = i if bottom_up else -i
    return (f + j[None, :, None] * (t * a) * r + i[:, None, None] * t * u)


def _reference(view, tris, width, height, bottom_up=False):
    """(face, bary, depth, covered) by Moller-Trumbore on every (pixel, triangle) pair.
    covered: (H*W, F) bool, the pixel centre hits the triangle within [near, far]."""
    tris = np.asarray(tris, np.float64)
    eye = np.asarray(view.eye, np.float64)
    near, far = float(view.near), float(view.far)
    d = _rays64(view, width, height, bottom_up).reshape(-1, 3)
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    p = np.cross(d[:, None, :], e2[None])
    det = np.einsum("fk,pfk->pf", e1, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        tv = eye[None] - v0
        u = np.einsum("fk,pfk->pf", tv, p) * inv
        q = np.cross(tv, e1)
        v = (d @ q.T) * inv
        t = (e2 * q).sum(-1)[None] * inv
        hit = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= near) & (t <= far)
    tt = np.where(hit, t, np.inf)
    face = np.argmin(tt, axis=1)  # first minimum: lowest index on ties
    pix = np.arange(d.shape[0])
    any_hit = hit.any(axis=1)
    depth = np.where(any_hit, tt[pix, face], far)
    bary = np.stack([1 - u[pix, face] - v[pix, face], u[pix, face], v[pix, face]], -1)
    bary = np.where(any_hit[:, None], bary, 0.0)
    face = np.where(any_hit, face, -1)
    shape = (height, width)
    return face.reshape(shape), bary.reshape(shape + (3,)), depth.reshape(shape), hit


def _quad(centre, ex, ey):
    """Two triangles spanning centre +- ex +- ey, (2, 3, 3)."""
    c, ex, ey = (np.asarray(x, np.float64) for x in (centre, ex, ey))
    p = [c - ex - ey, c + ex - ey, c + ex + ey, c - ex + ey]
    return np.array([[p[0], p[1], p[2]], [p[0], p[2], p[3]]], np.float32)


_shadow_map = jax.jit(shadow_map, static_argnames=("size", "max_per_tile", "tile"))

# The small scenes share one compiled program: 4 triangles, 48 x 32 (or 32 x 32 shadow
# maps), max_per_tile 8.
W, H, FEW = 48, 32, 8


def _few(view, tris):
    tris = jnp.asarray(tris, jnp.float32)
    assert tris.shape == (4, 3, 3)
    return rasterize_jit(view, tris, W, H, max_per_tile=FEW)


def _raster(view, tris, width, height, tile=16):
    tris = jnp.asarray(tris, jnp.float32)
    k = tile_capacity(view, tris, width, height, tile=tile)
    return rasterize_jit(view, tris, width, height, max_per_tile=k, tile=tile)


@pytest.fixture(scope="module")
def scene():
    """Icosphere and box seen from above at an angle; 61 x 45 so tiles are padded."""
    s = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    b = trimesh.creation.box(extents=(1.2, 0.8, 1.6))
    b.apply_translation((1.3, -0.2, 0.4))
    m = trimesh.util.concatenate([s, b])
    tris = np.asarray(m.vertices[m.faces], np.float32)
    view = make_view([1.8, 1.1, 2.8], [0.4, 0.0, 0.0], [0, 1, 0], 45.0, 61 / 45, 0.1, 20.0)
    w, h = 61, 45
    return view, tris, w, h, _raster(view, tris, w, h)


# A quad behind the camera of the small camera scenes, to make up 4 triangles.
_AWAY = _quad([0, 0, 1e3], [1, 0, 0], [0, 1, 0])


def test_perpendicular_plane_depth_and_ties():
    """A plane facing the camera at depth 5, given twice: every pixel has depth 5 and goes
    to the first copy (equal depth: the lowest face index). The quad's diagonal passes
    exactly through pixel centres, at snapped coordinates whose edge functions are
    products of ~2^40: the tie rule, in exact integers, gives each to one of its two
    triangles (float32 edge functions are rounding noise there and left holes)."""
    view = make_view([0, 0, 5], [0, 0, 0], [0, 1, 0], 60.0, W / H, 0.1, 50.0)
    quad = _quad([0, 0, 0], [100, 0, 0], [0, 100, 0])
    fr = _few(view, np.concatenate([quad, quad]))
    face = np.asarray(fr.face)
    assert ((face == 0) | (face == 1)).all()
    np.testing.assert_allclose(np.asarray(fr.depth), 5.0, rtol=DEPTH_RTOL)
    np.testing.assert_allclose(np.asarray(fr.bary).sum(-1), 1.0, rtol=1e-6)


def test_tilted_plane_matches_ray_plane_depth():
    view = make_view([0, 5, 5], [0, 0, 0], [0, 1, 0], 40.0, W / H, 0.1, 100.0)
    n = np.array([0.1, 1.0, 0.15])
    n /= np.linalg.norm(n)
    ex = np.cross(n, [0, 0, 1.0])
    ex /= np.linalg.norm(ex)
    ey = np.cross(n, ex)
    fr = _few(view, np.concatenate([_quad([0, 0, 0], 50 * ex, 50 * ey), _AWAY]))
    d = _rays64(view, W, H)
    eye = np.asarray(view.eye, np.float64)
    z = -(eye @ n) / (d @ n)  # plane through the origin: n . (eye + z d) = 0
    assert (np.asarray(fr.face) >= 0).all()
    np.testing.assert_allclose(np.asarray(fr.depth), z, rtol=DEPTH_RTOL)


LIGHT = dict(eye=[0, 10, 0], target=[0, 0, 0], up=[0, 0, -1])
DIST = 6.0  # the light's occluder planes are this far along its axis


def _light_view(aspect=1.0):
    return make_view(LIGHT["eye"], LIGHT["target"], LIGHT["up"], 60.0, aspect, 1.0, 30.0)


def _light_quad(light, half_r, half_u, up_offset=0.0):
    r, u, f = look_at_basis(LIGHT["eye"], LIGHT["target"], LIGHT["up"])
    centre = np.asarray(light.eye, np.float64) + DIST * f + up_offset * u
    return _quad(centre, half_r * r, half_u * u)


def test_shadow_map_is_linear_light_depth():
    light = _light_view()
    big = jnp.asarray(_light_quad(light, 50, 50))
    assert tile_capacity(light, big, 32, 32, bottom_up=True) == FEW
    sm = np.asarray(_shadow_map(light, big, 32, max_per_tile=FEW))
    np.testing.assert_allclose(sm, DIST, rtol=DEPTH_RTOL)

    # a 1 x 1 quad spans tan = 0.5 / DIST of the tan(30 deg) half field: the texels whose
    # centres lie inside it hold DIST, all others `far`.
    sm = np.asarray(_shadow_map(light, jnp.asarray(_light_quad(light, 0.5, 0.5)), 32,
                                max_per_tile=FEW))
    c = (np.arange(32) + 0.5) / 32 * 2 - 1
    half = 0.5 / DIST / np.tan(np.radians(30))
    inside = (np.abs(c)[:, None] < half) & (np.abs(c)[None, :] < half)
    assert inside.sum() > 0
    np.testing.assert_allclose(sm[inside], DIST, rtol=DEPTH_RTOL)
    assert (sm[~inside] == np.float32(light.far)).all()


def test_orientation_up_half():
    """Row 0 is the bottom of a shadow map (t = 0) and the top of a camera image."""
    light = _light_view()
    quad = _light_quad(light, 3.0, 1.5, up_offset=2.0)  # only in the +up half
    sm = np.asarray(_shadow_map(light, jnp.asarray(quad), 32, max_per_tile=FEW))
    filled = sm < np.float32(light.far)
    assert filled[16:].any() and not filled[:16].any()

    camera = _light_view(aspect=W / H)  # the same pose as a camera
    filled = np.asarray(_few(camera, np.concatenate([quad, _AWAY])).face) >= 0
    assert filled[: H // 2].any() and not filled[H // 2:].any()

    # Tilted, its depth growing with height: coverage (snapped window coordinates) and the
    # depth (the texel's ray) must come from the same rows, as the float64 reference has
    # them; a ray table flipped upside down would give each covered texel its mirror's depth.
    r, u, f = look_at_basis(LIGHT["eye"], LIGHT["target"], LIGHT["up"])
    tilted = _quad(np.asarray(light.eye, np.float64) + DIST * f + 2.0 * u, 3.0 * r,
                   1.5 * u + 1.0 * f)
    sm = np.asarray(_shadow_map(light, jnp.asarray(tilted), 32, max_per_tile=FEW))
    _, _, depth, hit = _reference(light, tilted, 32, 32, bottom_up=True)
    covered = hit.any(axis=1).reshape(32, 32)
    assert covered.sum() > 50 and np.ptp(depth[covered]) > 0.5
    np.testing.assert_allclose(sm[covered], depth[covered], atol=REF_DEPTH_ATOL * DIST)


def test_matches_brute_force(scene):
    view, tris, w, h, fr = scene
    rf, rb, rd, _ = _reference(view, tris, w, h)
    face = np.asarray(fr.face)
    assert (face >= 0).mean() > 0.3  # the scene is in view
    agree = face == rf
    assert agree.mean() >= FACE_AGREE, agree.mean()
    both = agree & (rf >= 0)
    np.testing.assert_allclose(np.asarray(fr.depth)[both], rd[both], atol=REF_DEPTH_ATOL)
    np.testing.assert_allclose(np.asarray(fr.bary)[both], rb[both], atol=REF_BARY_ATOL)
    hitb = np.asarray(fr.bary)[face >= 0]
    np.testing.assert_allclose(hitb.sum(-1), 1.0, rtol=1e-5)
    assert (hitb >= 0).all()
    assert (np.asarray(fr.bary)[face < 0] == 0).all()
    assert (np.asarray(fr.depth)[face < 0] == np.float32(view.far)).all()


def test_deterministic(scene):
    view, tris, w, h, a = scene
    b = _raster(view, tris, w, h)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_other_tile_size_same_image(scene):
    view, tris, w, h, a = scene
    b = _raster(view, tris, w, h, tile=8)
    np.testing.assert_array_equal(np.asarray(a.face), np.asarray(b.face))
    np.testing.assert_array_equal(np.asarray(a.depth), np.asarray(b.depth))


def test_shared_edges_and_vertices_leave_no_holes():
    """A plane cut into a grid whose vertices sit on pixel centres (so every edge runs
    through centres), diagonals chosen at random, faces shuffled. (Edge functions of
    eye-relative cross products, without a tolerance, leave ~15 holes here.)"""
    depth = 5.0
    offset = np.array([0.37, 0.11, 0.0])
    view = make_view(offset + [0, 0, depth], offset, [0, 1, 0], 60.0, W / H, 0.1, 50.0)
    px = 2 * depth * np.tan(np.radians(30)) / H  # one pixel at the plane
    rng = np.random.default_rng(3)
    xs = (np.arange(-W // 2 - 2, W // 2 + 3) + 0.5) * px
    ys = (np.arange(-H // 2 - 2, H // 2 + 3) + 0.5) * px
    gx, gy = np.meshgrid(xs, ys)
    p = offset + np.stack([gx, gy, np.zeros_like(gx)], -1)
    a, b, c, d = p[:-1, :-1], p[:-1, 1:], p[1:, 1:], p[1:, :-1]
    flip = rng.random(a.shape[:2])[..., None, None] < 0.5
    t1 = np.where(flip, np.stack([a, b, c], 2), np.stack([a, b, d], 2))
    t2 = np.where(flip, np.stack([a, c, d], 2), np.stack([b, c, d], 2))
    tris = np.concatenate([t1.reshape(-1, 3, 3), t2.reshape(-1, 3, 3)]).astype(np.float32)
    tris = tris[rng.permutation(len(tris))]
    fr = _raster(view, tris, W, H)
    assert (np.asarray(fr.face) >= 0).all()
    np.testing.assert_allclose(np.asarray(fr.depth), depth, rtol=DEPTH_RTOL)


def test_near_plane_and_behind_camera():
    """A ground quad running from behind the camera to far in front, a triangle straddling
    the near plane with one vertex behind the eye, and one wholly behind it."""
    near = 0.5
    view = make_view([0, 0, 0], [0, 0, -1], [0, 1, 0], 70.0, W / H, near, 30.0)
    ground = _quad([0, -1, 0], [20, 0, 0], [0, 0, 20])
    straddle = np.array([[[-0.3, -0.2, 1.0], [0.4, -0.3, -0.7], [0.1, 0.4, -0.2]]], np.float32)
    behind = np.array([[[-1, -1, 2.0], [1, -1, 2.0], [0, 1, 2.0]]], np.float32)
    tris = np.concatenate([ground, straddle, behind])
    fr = _few(view, tris)
    depth, face = np.asarray(fr.depth), np.asarray(fr.face)
    assert np.isfinite(depth).all() and np.isfinite(np.asarray(fr.bary)).all()
    assert (depth >= near).all() and (depth <= np.float32(view.far)).all()
    assert (face != 3).all()  # behind the eye
    assert (face == 2).any()  # the straddling triangle shows where it is beyond near
    rf, _, rd, _ = _reference(view, tris, W, H)
    assert (face == rf).mean() >= FACE_AGREE
    both = (face == rf) & (rf >= 0)
    np.testing.assert_allclose(depth[both], rd[both], rtol=DEPTH_RTOL, atol=1e-6)


def test_tile_capacity_bounds_true_overlap(scene):
    """tile_capacity >= the most triangles that really cover a pixel centre of one tile
    (the scene fixture, rasterised with exactly that capacity, matches the brute force)."""
    view, tris, w, h, _ = scene
    t = 16
    _, _, _, covered = _reference(view, tris, w, h)  # (H*W, F)
    cov = covered.reshape(h, w, -1)
    true_max = max(int(cov[y:y + t, x:x + t].any(axis=(0, 1)).sum())
                   for y in range(0, h, t) for x in range(0, w, t))
    k = tile_capacity(view, jnp.asarray(tris), w, h, tile=t)
    assert k % 8 == 0 and true_max <= k <= -(-tris.shape[0] // 8) * 8


@pytest.mark.parametrize("tile, chunk", [(8, 32), (16, 4)])   # the GPU's and the CPU's layout
def test_tile_budgets_give_the_uniform_image(scene, tile, chunk):
    """A budget sized for several views at once (the envelope of their counts), with or
    without pair slots, scanned uniformly or in groups of tiles (fullest first, a trip count
    a group; a group size that does not divide the tiles pads the last group), and either
    scan chunk reproduce the uniform-capacity raster bit for bit."""
    view, tris, w, h, _ = scene
    other = make_view([-1.5, 2.0, 2.5], [0.4, 0.0, 0.0], [0, 1, 0], 50.0, w / h, 0.1, 20.0)
    t = jnp.asarray(tris)
    counts = [tile_counts(v, t, w, h, tile=tile) for v in (view, other)]
    budgets = [tile_budget(*counts, pairs=pr, group=g)
               for pr, g in ((True, None), (False, None), (True, 16), (False, 3), (True, 1))]
    cap = max(tile_capacity(v, t, w, h, tile=tile) for v in (view, other))
    assert all(b.capacity == cap for b in budgets)
    assert budgets[0].pairs >= int(np.maximum(*counts).sum())
    assert budgets[1].pairs is None
    # the counts are uneven (what the grouped scan is for), and some group's fullest tile
    # is not a multiple of the chunk (its last step is a partial one)
    assert counts[0].max() >= 2 * counts[0].mean()
    assert (counts[0][counts[0] > 0] % chunk != 0).any()
    for v in (view, other):
        a = _raster(v, tris, w, h, tile=tile)
        for budget in budgets:
            b = rasterize_jit(v, t, w, h, max_per_tile=budget, tile=tile, chunk=chunk)
            for x, y in zip(a, b):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("tile, chunk, group", [(16, 4, 16), (16, 4, 5), (8, 32, None)])
def test_several_images_at_once_are_each_ones_raster(scene, tile, chunk, group):
    """`rasterize_many`: a camera image, a shadow-map-like square bottom-up image of another
    size, a third view of a subset of the triangles and a fourth whose clip planes cut the
    meshes, binned by one sort and scanned by one loop, each with the faces of its own
    `rasterize` (indexing its own triangles) and its depths and barycentrics to float
    rounding (two programs: 1 ulp of depth seen at a few pixels); with the grouped scan (a
    group size that divides no image's tiles) and without."""
    view, tris, w, h, _ = scene
    light = make_view([-2.0, 4.0, 3.0], [0.2, 0.0, 0.1], [0, 1, 0], 60.0, 1.0, 0.5, 20.0)
    other = make_view([-1.5, 2.0, 2.5], [0.4, 0.0, 0.0], [0, 1, 0], 50.0, 1.5, 0.1, 20.0)
    # clip planes of its own that cut the meshes: from inside the box, near through its
    # front, far short of its back wall (each image's tiles test their own near and far)
    inside = make_view([1.3, -0.2, 1.0], [0.0, 0.0, -2.0], [0, 1, 0], 80.0, 1.0, 0.3, 1.0)
    t = jnp.asarray(tris)
    images = [(view, t, w, h, False), (light, t, 40, 40, True), (other, t[::3], 36, 24, False),
              (inside, t, 32, 32, False)]
    counts = [tile_counts(*im[:4], bottom_up=im[4], tile=tile) for im in images]
    targets = [RasterTarget(iw, ih, up, tile_budget(c, pairs=group is not None, group=group))
               for (_, _, iw, ih, up), c in zip(images, counts)]
    # the images need different capacities (each is binned with its own, scanned to the
    # largest)
    assert len({b.budget.capacity for b in targets}) > 1
    # both at the one-shot stages' compile level (programs of two levels round apart)
    got = rasterize_many_once_jit(tuple(im[0] for im in images), tuple(im[1] for im in images),
                                  targets=tuple(targets), tile=tile, chunk=chunk)
    for (v, tt, iw, ih, up), tg, g in zip(images, targets, got):
        one = rasterize_jit(v, tt, iw, ih, max_per_tile=tg.budget, bottom_up=up, tile=tile,
                            chunk=chunk)
        assert np.asarray(g.face).max() >= 0 and np.asarray(g.face).max() < tt.shape[0]
        if v is inside:      # the far plane cuts: the back wall's pixels are empty
            hit = np.asarray(g.face) >= 0
            assert hit.any() and (~hit).any() and np.asarray(g.depth)[hit].max() <= 1.0
        np.testing.assert_array_equal(np.asarray(g.face), np.asarray(one.face))
        np.testing.assert_allclose(np.asarray(g.depth), np.asarray(one.depth), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(g.bary), np.asarray(one.bary), rtol=0, atol=1e-6)


def test_host_counts_and_the_programs_check_of_a_budget(scene):
    """`host_tile_counts` (NumPy, no program) is at least the counted `tile_counts`, rank
    by rank, for a camera, a bottom-up map and a view whose near plane cuts the meshes; a
    budget made from it holds (`check`) and gives the counted budget's images bit for
    bit (the same program but for its budget); a budget too small in capacity or pairs is
    reported, not drawn silently."""
    view, tris, w, h, _ = scene
    light = make_view([-2.0, 4.0, 3.0], [0.2, 0.0, 0.1], [0, 1, 0], 60.0, 1.0, 0.5, 20.0)
    inside = make_view([1.3, -0.2, 1.0], [0.0, 0.0, -2.0], [0, 1, 0], 80.0, w / h, 0.3, 20.0)
    t = jnp.asarray(tris)
    images = [(view, t, w, h, False), (light, t, 40, 40, True), (inside, t, w, h, False)]
    counted = [tile_counts(*im[:4], bottom_up=im[4], tile=16) for im in images]
    hosted = [host_tile_counts(v, np.asarray(tt), iw, ih, bottom_up=up, tile=16)
              for v, tt, iw, ih, up in images]
    for c, e in zip(counted, hosted):
        assert e.shape == c.shape and np.all(e >= c)
    # the near plane cuts triangles in the third view (the clipped boxes are exercised)
    z = np.asarray(to_view_space(inside, t)[2])
    assert ((z < 0.3).any(axis=1) & (z > 0.3).any(axis=1)).any()
    many = lambda budgets: rasterize_many_once_jit(
        tuple(im[0] for im in images), tuple(im[1] for im in images),
        targets=tuple(RasterTarget(iw, ih, up, b) for (_, _, iw, ih, up), b in
                      zip(images, budgets)), tile=16, chunk=4, check=True)
    exact, held = many([tile_budget(c, pairs=True, group=16) for c in counted])
    assert bool(held)
    est, held = many([tile_budget(c, pairs=True, group=16) for c in hosted])
    assert bool(held)
    for a, b in zip(exact, est):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # the images share the largest capacity: all of them too small
    assert counted[0][0] > 8
    assert not bool(many([tile_budget(c, pairs=True, group=16)._replace(capacity=8)
                          for c in counted])[1])
    # ... and too few binning slots for all the images' pairs
    assert sum(int(c.sum()) for c in counted) > 3 * 64
    assert not bool(many([tile_budget(c, pairs=True, group=16)._replace(pairs=64)
                          for c in counted])[1])


def test_bad_arguments_of_several_images(scene):
    view, tris, w, h, _ = scene
    t = jnp.asarray(tris)
    a, b = (RasterTarget(w, h, False, tile_budget(tile_counts(view, t, w, h), group=g))
            for g in (16, None))
    with pytest.raises(ValueError, match="group differently"):
        rasterize_many((view, view), (t, t), (a, b))
    with pytest.raises(ValueError, match="one each"):
        rasterize_many((view,), (t, t), (a, a))


def test_bad_arguments():
    view = make_view([0, 0, 5], [0, 0, 0], [0, 1, 0], 60.0, 1.0, 0.1, 50.0)
    with pytest.raises(ValueError, match="F == 0"):
        rasterize(view, jnp.zeros((0, 3, 3)), 16, 16, max_per_tile=8)
    with pytest.raises(ValueError, match="square"):
        rasterize(view, jnp.zeros((1, 3, 3)), 16, 8, max_per_tile=8, bottom_up=True)
    with pytest.raises(ValueError, match="tile must be <= 32"):
        rasterize(view, jnp.ones((1, 3, 3)), 16, 16, max_per_tile=8, tile=64)


# --- GL's coverage rule: sub-pixel snapping and the tie rule ---------------------------------
# A 16 x 16 image whose window coordinates are exact: a 90-degree camera at the origin
# looking down -z, triangles on the plane z = -1, so window x = 8 (x + 1), y = 8 (y + 1)
# (y up; image row r is window row 15 - r). Pixel (column i, window row j) has its centre
# at (i + 1/2, j + 1/2).
RULE_VIEW = make_view([0, 0, 0], [0, 0, -1], [0, 1, 0], 90.0, 1.0, 0.1, 10.0)
RULE_SIZE = 16


def _world(win):
    """Window coordinates (..., 2) -> world points on z = -1, float32 (exact: dyadic)."""
    win = np.asarray(win, np.float64)
    return np.concatenate([win / 8.0 - 1.0, -np.ones(win.shape[:-1] + (1,))], -1).astype(np.float32)


def _jax_cover(win_tris):
    """(T, 16, 16) bool, window rows bottom-up: which pixels each triangle (T, 3, 2) covers,
    each rasterised alone."""
    out = []
    for t in np.asarray(win_tris, np.float64):
        f = rasterize_jit(RULE_VIEW, jnp.asarray(_world(t)[None]), RULE_SIZE, RULE_SIZE,
                          max_per_tile=8)
        out.append(np.asarray(f.face)[::-1] == 0)
    return np.stack(out)


def test_edge_rule_left_and_bottom_edges_own_their_centres():
    """GL's tie rule as llvmpipe applies it (window y up): a centre exactly on a left edge
    (triangle to its right) or a bottom edge (triangle above it) is covered, on a right or
    top edge it is not, in either winding. Hand-counted: the triangle (4.5, 3.5),
    (12.5, 3.5), (4.5, 11.5) covers columns 4..11-j+3 of window rows j = 3..10, the one
    mirrored onto its right and top edges columns 11-(11-j)..10 of rows 5..11."""
    lower = [(4.5, 3.5), (12.5, 3.5), (4.5, 11.5)]
    upper = [(11.5, 12.5), (3.5, 12.5), (11.5, 4.5)]
    c = _jax_cover([lower, lower[::-1], upper, upper[::-1]])
    want_lower = np.zeros((16, 16), bool)
    for j in range(3, 11):
        want_lower[j, 4:12 - (j - 3)] = True      # hypotenuse (a right edge) excluded
    want_upper = np.zeros((16, 16), bool)
    for j in range(5, 12):
        want_upper[j, 4 + (11 - j):11] = True     # hypotenuse (a left edge) included
    for got, want in zip(c, [want_lower, want_lower, want_upper, want_upper]):
        np.testing.assert_array_equal(got, want)


def test_vertices_snap_to_a_256th_of_a_pixel_half_to_even():
    """A right edge d px past column 11's centres: GL snaps it onto them (not covered) for
    d <= 1/512 (1/512 is half a step and rounds to the even multiple, the centre), and
    past them for d = 5/2048 (covered). Without snapping every d > 0 would cover them."""
    for k, covered in ((1, False), (2, False), (4, False), (5, True), (8, True)):
        d = k / 2048
        c = _jax_cover([[(11.5 + d, 12.5), (3.5, 12.5), (11.5 + d, 4.5)]])[0]
        assert (c[5:12, 11] == covered).all(), (k, c[5:12, 11])


@pytest.mark.gl
def test_coverage_matches_gl_bit_for_bit(gl):
    """Random triangles with vertices on a 1/512 px grid (so that edges pass through pixel
    centres and vertices sit half-way between snapping steps) and both windings: the JAX
    rasteriser covers exactly the pixels llvmpipe does."""
    import moderngl

    rng = np.random.default_rng(7)
    tris = rng.integers(0, 16 * 512, size=(40, 3, 2)) / 512.0
    # also triangles with an axis-aligned edge through a row or column of centres
    base = rng.integers(2, 14, size=(20, 1, 2)) + 0.5
    span = rng.integers(-8, 9, size=(20, 2, 2)) * np.array([[1, 0], [0, 1]])  # (dx, 0), (0, dy)
    axis = np.concatenate([base, base + span[:, :1], base + span[:, 1:]], 1)
    # inside the viewport: llvmpipe clips triangles at its edges, and a clipped edge's new
    # end is snapped where the unclipped one is not (see _raster._snapped_edges)
    axis = axis[((axis >= 0) & (axis <= 16)).all(axis=(1, 2))]
    assert len(axis) >= 8
    tris = np.concatenate([tris, axis])
    ctx = gl.ctx
    prog = ctx.program(
        vertex_shader="#version 330\nin vec2 p;\n"
                      "void main() { gl_Position = vec4(p / 8.0 - 1.0, 0.0, 1.0); }",
        fragment_shader="#version 330\nout vec4 o; void main() { o = vec4(1.0); }")
    fbo = ctx.simple_framebuffer((RULE_SIZE, RULE_SIZE), components=4)
    try:
        got = _jax_cover(tris)
        for t, jx in zip(tris, got):
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 0.0)
            vbo = ctx.buffer(np.asarray(t, np.float32).tobytes())
            vao = ctx.vertex_array(prog, [(vbo, "2f", "p")])
            vao.render(moderngl.TRIANGLES)
            ref = np.frombuffer(fbo.read(components=1), np.uint8).reshape(16, 16) > 0
            vao.release()
            vbo.release()
            np.testing.assert_array_equal(jx, ref, err_msg=f"triangle {t.tolist()}")
    finally:
        fbo.release()
        prog.release()


def test_first_of_keys_is_the_left_search_on_either_backend(monkeypatch):
    """The binnings' per-tile offsets (`first_of_keys`): numpy's left searchsorted of 0..n
    in sorted keys with repeats, gaps and keys equal to n (the unused slots), by the loop a
    CPU compiles and by the unrolled search, no loop in its program, a GPU does (chosen by
    the backend at trace time)."""
    from jsmoke._raster import first_of_keys
    rng = np.random.default_rng(3)
    keys = np.sort(np.concatenate([rng.integers(0, 40, 300), rng.integers(45, 48, 20),
                                   np.full(7, 50)])).astype(np.int32)   # 50: unused slots
    want = np.searchsorted(keys, np.arange(51), side="left")
    for backend in ("cpu", "gpu"):
        monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
        got = np.asarray(first_of_keys(jnp.asarray(keys), 50))
        assert got.dtype == np.int32 and got.shape == (51,)
        np.testing.assert_array_equal(got, want)
        program = jax.jit(lambda k: first_of_keys(k, 50)).lower(jnp.asarray(keys)).as_text()
        assert ("stablehlo.while" in program) == (backend == "cpu")
