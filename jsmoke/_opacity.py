"""Opacity shadow maps, `[smoke] shadows = "opacity"` (MODEL.md 8.4; Kim & Neumann 2001):
the smoke shadows itself and the meshes.

From the light every particle is a billboard facing the light, with the camera splat's
kernel kappa and life fade f. K layers at linear light depths d_k = d_0 + k Delta (k =
1..K) hold, per texel of an S x S map,

    O_k = sum_p kappa_p f_p w_pk,   w_pk = sat((d_k - (z_p - r_p)) / (2 r_p)),

the share of particle p in front of d_k (each particle spread evenly over its depth extent
[z_p - r_p, z_p + r_p]). Uniform maps (`opacity_maps = "uniform"`): one d_0 and d_K for
every texel, bounding the live particles' depth extents (`_setup.opacity_depths`). Deep
maps (`"deep"`, Yuksel & Keyser 2008): each texel's d_0 its own nearest smoke, Delta the
thickest texel's extent over K (`extents`, `_setup.deep_opacity_depths`). At a point x of
light depth z, O(x) interpolates each of the 4 texels around x linearly in depth between its
O_0 = 0, O_1, .., O_K (0 in front of its d_0, O_K behind d_K), then bilinearly over the 4
(the shadow map's texel centres and edge clamp, `_shadow.texel_coords`); 0 outside the
light's frustum. The smoke lets through S(x) = exp(-density O(x)).

Nothing of O depends on a fitted parameter: the layers, O at every mesh pixel and O at
every smoke fragment are computed once per frame (`prepare`); a solver step evaluates
exp(-density O) and one sum (`smoke_layer`), whose custom JVP forms the derivative images in
the same pass.
"""

from __future__ import annotations

from dataclasses import replace
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _fragcache, _oit_weight, _over
from ._buckets import assign_buckets, bucketed
from ._camera import dot3, lead
from ._falloff import falloff, lit_and_falloff, target_of
from ._setup import deep_opacity_depths, opacity_depths
from ._shadow import (
    one_sided_margin,
    per_fragment,
    shadow_point,
    shadow_taps,
    soft_step_and_slope,
    splat_weight,
    tap_sum,
    texel_coords,
)
from ._splat import accumulate, auto_bound, coverage, footprint_px_jit, patches, splat_sum
from ._stored_jit import stored_jit


class OpacityMaps(NamedTuple):
    """layers [K, S, S] O_1..O_K (kappa f units, summed), row 0 at t = 0 (as the shadow
    map); d0 [S, S] each texel's d_0, the light depth of its O_0 = 0 (one value everywhere
    for opacity_maps = "uniform"; the texel's nearest smoke for "deep"), and step []
    Delta (scene units)."""
    layers: jax.Array
    d0: jax.Array
    step: jax.Array


# --- the layers, from the light ----------------------------------------------------------------

def _topdown(a_t, size: int):
    """A map [S, S] in t order (row 0 at t = 0) as the light view's flat pixel order of
    `_splat.patches` (rows top-down), with one more entry for its index S*S (off the map)."""
    return jnp.concatenate([a_t[::-1].reshape(-1), jnp.zeros((1,), a_t.dtype)])


def layers(light, size: int, count: int, buckets: tuple, pos, radius, fade, d0, step):
    """O_k [K, S, S] for k = 1..K of particles pos [M, 3], radius [M], fade [M], sorted into
    the light view's footprint classes `buckets`, the layers at d0 [S, S] (t order) + k
    step. A texel's billboard coordinate is where its centre ray meets the light-facing
    billboard's plane (`_splat.patches` in the light's view, whose rows run top-down:
    flipped to t order at the end)."""
    k = jnp.arange(1, count + 1, dtype=pos.dtype) * step                    # [K]
    start_px = _topdown(d0, size)
    total = jnp.zeros((size, size, count), pos.dtype)
    start = 0
    for bound, cap in buckets:
        sl = slice(start, start + cap)
        pt = patches(light, size, size, bound, pos[sl], radius[sl])
        r = radius[sl]
        d = start_px[pt.index][..., None] + k[None, None, None, :]            # [n, B, B, K]
        front = (pt.depth - r)[:, None, None, None]
        w = jnp.clip((d - front) / (2.0 * r)[:, None, None, None], 0.0, 1.0)
        val = (pt.kernel * fade[sl][:, None, None])[..., None] * w
        total = total + accumulate(val, pt.index, size, size)
        start += cap
    return jnp.transpose(total[::-1], (2, 0, 1))


layers_jit = stored_jit(layers, static_argnames=("size", "count", "buckets"))


def extents(light, size: int, buckets: tuple, pos, radius, fade):
    """(front, back) [S, S] in t order for opacity_maps = "deep": the least z_p - r_p and
    the largest z_p + r_p over the particles that cover each texel (kappa f > 0 there);
    the light's far plane and 0 where none does. z_p - r_p and z_p + r_p in float32, as
    GL's pass forms them."""
    hw = size * size
    front = jnp.full(hw, light.far, pos.dtype)
    back = jnp.zeros(hw, pos.dtype)
    start = 0
    for bound, cap in buckets:
        sl = slice(start, start + cap)
        pt = patches(light, size, size, bound, pos[sl], radius[sl])
        r = radius[sl][:, None, None]
        on = (pt.kernel * fade[sl][:, None, None]) > 0
        idx = jnp.where(on, pt.index, hw).reshape(-1)
        z = jnp.broadcast_to(pt.depth[:, None, None], on.shape)
        front = front.at[idx].min((z - r).reshape(-1), mode="drop")
        back = back.at[idx].max((z + r).reshape(-1), mode="drop")
        start += cap
    flip = lambda a: a.reshape(size, size)[::-1]
    return flip(front), flip(back)


extents_jit = stored_jit(extents, static_argnames=("size", "buckets"))


def depths_in_step(light, size: int, count: int, deep: bool, buckets: tuple, pos, radius,
                   fade):
    """(d0 [S, S], step []) of one frame's layers, on the device, for the frame loop (whose
    particles never visit the host): what prepare's host stage gives (`opacity_maps`:
    `_setup.opacity_depths` in float64, or `deep_opacity_depths` of `extents`), here in
    float32, so equal to within float32 rounding. pos, radius, fade sorted into the light's
    footprint classes `buckets` (padding slots have fade 0)."""
    if deep:
        front, back = extents(light, size, buckets, pos, radius, fade)
        covered = back > 0
        thick = jnp.max(jnp.where(covered, back - front, 0.0))
        return front, jnp.where(jnp.any(covered), thick / count, 1.0)
    # products and sums on a GPU, not a matrix product (which XLA may round to TF32 there,
    # and which fuses with nothing: `_camera.dot3`)
    z = dot3(pos - light.eye[None], light.forward)
    live = (fade > 0) & (z > light.near) & (z < light.far)
    d0 = jnp.min(jnp.where(live, z - radius, jnp.inf))
    dk = jnp.max(jnp.where(live, z + radius, -jnp.inf))
    any_live = jnp.any(live)
    step = jnp.where(any_live, (dk - d0) / count, 1.0)
    return jnp.full((size, size), jnp.where(any_live, d0, 0.0), pos.dtype), step


def opacity_at(light, maps: OpacityMaps, points):
    """O(x) at world points (..., 3): at each of the 4 texels around x, linear in depth
    between that texel's layers around x's light depth (O_0 = 0 at its d_0, O_K beyond
    d_K), then bilinear over the 4; 0 outside the light's frustum. Units of kappa f."""
    count, size = maps.layers.shape[0], maps.layers.shape[1]
    i0, j0, fu, fv, z, inside = texel_coords(light, size, points)
    ci = lambda i: jnp.clip(i, 0, size - 1)
    ia, ib, ja, jb = ci(i0), ci(i0 + 1), ci(j0), ci(j0 + 1)
    weights = (((1 - fu) * (1 - fv), ia, ja), (fu * (1 - fv), ib, ja), ((1 - fu) * fv, ia, jb),
               (fu * fv, ib, jb))
    padded = jnp.concatenate([jnp.zeros((1, size, size), maps.layers.dtype), maps.layers])
    o = jnp.zeros_like(z)
    for b, i, j in weights:
        u = jnp.clip((z - maps.d0[j, i]) / maps.step, 0.0, float(count))
        k0 = jnp.minimum(jnp.floor(u), count - 1.0)
        frac = u - k0
        k = k0.astype(jnp.int32)
        o = o + b * ((1.0 - frac) * padded[k, j, i] + frac * padded[k + 1, j, i])
    return jnp.where(inside, o, 0.0)


def light_buckets(scene, smoke, light_views: list):
    """(buckets, classes [F, N]): the particles' footprint classes in the light's view (its
    own splat bound, "auto" over all frames), as the camera's are (`_buckets`)."""
    size = scene.smoke.opacity_map_size
    fps = np.stack([np.asarray(footprint_px_jit(light_views[f], size, smoke[0][f],
                                                smoke[1][f])) for f in range(len(light_views))])
    return assign_buckets(fps, auto_bound(fps))


def opacity_maps(scene, smoke, light_views: list, cfg):
    """prepare's stage: (one OpacityMaps per frame, or Nones when the scene does not ask
    for them; cfg with the light's footprint classes)."""
    n = len(light_views)
    if not cfg.has_opacity:
        return [None] * n, cfg
    buckets, classes = light_buckets(scene, smoke, light_views)
    cfg = replace(cfg, opacity_buckets=buckets)
    out = []
    for f in range(n):
        lv = light_views[f]
        pos, rad, fade, _ = bucketed(*(a[f] for a in smoke), classes[f], buckets, lv.eye)
        size = cfg.opacity_size
        if cfg.opacity_deep:     # layers from each texel's nearest smoke
            front, back = extents_jit(lv, size, buckets, pos, rad, fade)
            d0, step = deep_opacity_depths(front, back, cfg.opacity_layers)
        else:
            d0, step = opacity_depths(lv, np.asarray(smoke[0][f]), np.asarray(smoke[1][f]),
                                      np.asarray(smoke[2][f]), cfg.opacity_layers)
            d0 = np.full((size, size), d0, np.float32)
        d0, step = jnp.asarray(d0, jnp.float32), jnp.asarray(step, jnp.float32)
        out.append(OpacityMaps(layers_jit(lv, cfg.opacity_size, cfg.opacity_layers, buckets,
                                          pos, rad, fade, d0, step), d0, step))
    return out, cfg


# --- the meshes --------------------------------------------------------------------------------

def _mesh_opacity(frags, triangles, light, maps):
    hit = frags.face >= 0
    f = jnp.where(hit, frags.face, 0)
    x = jnp.sum(triangles[f] * frags.bary[..., :, None], -2)     # as `mesh_layer` forms it
    return jnp.where(hit, opacity_at(light, maps, x), 0.0)


_mesh_opacity_jit = stored_jit(_mesh_opacity)


def mesh_opacity(layer, frags, triangles, light, maps):
    """The mesh layer (split with `mesh_layer(..., split_direct=True)`) with `opacity` [H, W]
    = O at each pixel's world point (0 off the mesh): `mesh_color` multiplies the direct
    term by exp(-density O)."""
    return layer._replace(opacity=_mesh_opacity_jit(frags, triangles, light, maps))


# --- the smoke's fragments ---------------------------------------------------------------------

class OpacityFragments(NamedTuple):
    """C live smoke fragments of one frame seen from one camera (padded to a static
    capacity with index = H*W, cov 0), sorted by pixel and, for blend = over, front to back.

    index [C] int32 flat pixel; cov [C] kappa f phi; opacity [C] O at the fragment's
    shadow point (w in shadow_mode pixel, the particle centre in center, w_beta in blend:
    `_shadow.shadow_point`); front [C] P_f,
    the coverage in front of f at its pixel (blend = over; else None); with a shadow
    caster taps [C, 4] bilinear weights b_i, margin [C, 4] z_i + bias - z (scene units),
    inside [C] bool (lit = 1 outside the light's frustum), else None; falloff [C] F at the
    shadow point with `[light] falloff` on (MODEL.md 8.2), else None. With the one-sided soft
    weight (8.5) margin holds min(m, 0) and taps 2 b_i. depth_weight [C]: blend = wboit's
    g(z_p) of the fragment's particle (MODEL.md 8.6), else None."""
    index: jax.Array
    cov: jax.Array
    opacity: jax.Array
    front: jax.Array | None = None
    taps: jax.Array | None = None
    margin: jax.Array | None = None
    inside: jax.Array | None = None
    falloff: jax.Array | None = None
    depth_weight: jax.Array | None = None


def build(view, light, shadow_map, maps, bias, width, height, buckets, pos, radius, fade,
          order, depth, fade_distance, mode, blend, capacity, target=None,
          one_sided=False, beta=None) -> OpacityFragments:
    """Every live fragment of one frame (see OpacityFragments), `capacity` slots. target:
    the light's target [3] when falloff is on; one_sided: the one-sided soft weight; beta:
    `render.shadow_blend` in blend mode (O, the taps and F at w_beta)."""
    idx, cov, part, opac, b4, m4, ins, fall = [], [], [], [], [], [], [], []
    start = 0
    for bound, cap in buckets:
        sl = slice(start, start + cap)
        pt = patches(view, width, height, bound, pos[sl], radius[sl])
        c = coverage(pt, fade[sl], depth, fade_distance)
        at = shadow_point(pt.world, pos[sl], mode, beta) if per_fragment(mode) else pos[sl]
        wide = (lambda a: a) if per_fragment(mode) else \
            (lambda a: jnp.broadcast_to(a.reshape(a.shape[:1] + (1, 1) + a.shape[1:]),
                                        c.shape + a.shape[1:]))
        idx.append(pt.index.reshape(-1))
        cov.append(c.reshape(-1))
        part.append(jnp.broadcast_to(jnp.arange(start, start + cap, dtype=jnp.int32)
                                     [:, None, None], c.shape).reshape(-1))
        opac.append(wide(opacity_at(light, maps, at)).reshape(-1))
        if target is not None:
            fall.append(wide(falloff(at, light.eye, target)).reshape(-1))
        if shadow_map is not None:
            t = shadow_taps(light, shadow_map, at)
            b4.append(wide(t.weights).reshape(-1, 4))
            m4.append(wide(t.depths + bias - t.z[..., None]).reshape(-1, 4))
            ins.append(wide(t.inside).reshape(-1))
        start += cap
    cat = lambda xs: jnp.concatenate(xs) if xs else None
    idx, cov, part, opac, b4, m4, ins, fall = map(cat, (idx, cov, part, opac, b4, m4, ins,
                                                        fall))
    if one_sided and m4 is not None:
        m4, gain = one_sided_margin(m4)
        b4 = gain * b4
    hw = width * height
    live = cov > 0
    key = jnp.where(live, idx, hw)
    if blend == "over":
        rank = _over.depth_rank(view, pos, order)
        perm = jnp.lexsort((rank[part], key))[:capacity]
    else:
        perm = jnp.argsort(key, stable=True)[:capacity]
    keep = live[perm]
    index = jnp.where(keep, idx[perm], hw)
    c = jnp.where(keep, cov[perm], 0.0)
    front = _over.exclusive_run_sums(c, index) if blend == "over" else None
    dw = None
    if blend == "wboit":
        dw = jnp.where(keep, _oit_weight.particle_depth_weight(view, pos)[part[perm]], 0.0)
    out = OpacityFragments(index, c, jnp.where(keep, opac[perm], 0.0), front,
                           falloff=None if fall is None else jnp.where(keep, fall[perm], 0.0),
                           depth_weight=dw)
    if shadow_map is not None:
        out = out._replace(taps=jnp.where(keep[:, None], b4[perm], 0.0),
                           margin=jnp.where(keep[:, None], m4[perm], 0.0),
                           inside=keep & ins[perm])
    return out


build_jit = stored_jit(build, static_argnames=("width", "height", "buckets", "mode", "blend",
                       "capacity", "one_sided", "beta"), keep=True)
# ... and its one-shot twin, for a prepare whose fragments are kept (`_fragcache.build_once`):
# the default scene's ladder at 128^2 on a 2-core CPU, its two opacity rungs' builds compile
# in 2.9-3.1 s instead of 4.6-4.9 s and run ~0.35 s instead of ~0.23 s (a later run reads
# the fragments back)
build_once_jit = build_jit.one_shot_twin()


def build_kwargs(cfg) -> dict:
    """The keyword arguments of `build` the scene's other rungs set: falloff's target and
    the one-sided soft weight."""
    return dict(capacity=cfg.opacity_capacity, target=target_of(cfg),
                one_sided=cfg.soft_weight == "one_sided", beta=cfg.shadow_blend)

def bytes_per_fragment(blend: str, shadow: bool, falloff: bool = False) -> int:
    """index, cov, opacity; + front for over (the depth weight for wboit); + 4 taps, 4
    margins, inside with a shadow; + F with the light's factor."""
    return (12 + (4 if blend in ("over", "wboit") else 0) + (33 if shadow else 0)
            + (4 if falloff else 0))


def build_args(fr, cfg) -> tuple:
    """The positional arguments of `build` for one prepared item (a FrameData)."""
    sm = fr.smoke
    return (fr.view, fr.light_view, fr.shadow_map, fr.opacity, cfg.bias, cfg.width,
            cfg.height, cfg.buckets, sm.pos, sm.radius, sm.fade, sm.order,
            _over.scene_depth(fr, cfg, jnp.float32), cfg.soft_fade_distance,
            cfg.shadow_mode, cfg.blend)


def with_opacity_fragments(items: list, cfg, budget_mb):
    """prepare's stage for shadows = opacity (in place of the fragment caches of the other
    rungs): the live-fragment capacity (cfg.opacity_capacity) and, when every item's
    fragments fit the budget (MB or "auto", as `render.fragment_cache_mb`), each item's
    OpacityFragments; over the budget `smoke_layer` builds them at every call (the same
    values). Returns (items, cfg)."""
    if not cfg.has_smoke:
        return items, cfg

    counts = [_live_count(fr, cfg) for fr in items]
    capacity = max(-(-max(counts) // 1024) * 1024, 1024)
    cfg = replace(cfg, opacity_capacity=capacity)
    nbytes = capacity * bytes_per_fragment(cfg.blend, cfg.has_shadow,
                                           target_of(cfg) is not None)
    if len(items) * nbytes / 2**20 > _fragcache.budget_mb(budget_mb):
        return items, cfg
    build = build_once_jit if _fragcache.build_once(len(items), nbytes) else build_jit
    out = [fr._replace(smoke=fr.smoke._replace(
        opacity=build(*build_args(fr, cfg), **build_kwargs(cfg)))) for fr in items]
    return out, cfg


def _live_count(fr, cfg) -> int:
    """Live fragments (coverage > 0) of one item."""
    sm = fr.smoke
    return int(_live_jit(fr.view, cfg.width, cfg.height, cfg.buckets, sm.pos, sm.radius,
                         sm.fade, _over.scene_depth(fr, cfg, jnp.float32),
                         cfg.soft_fade_distance))


def _live(view, width, height, buckets, pos, radius, fade, depth, fade_distance):
    n = jnp.zeros((), jnp.int32)
    start = 0
    for bound, cap in buckets:
        sl = slice(start, start + cap)
        pt = patches(view, width, height, bound, pos[sl], radius[sl])
        n = n + jnp.sum(coverage(pt, fade[sl], depth, fade_distance) > 0)
        start += cap
    return n


_live_jit = stored_jit(_live, static_argnames=("width", "height", "buckets"))


# --- what a solver step evaluates --------------------------------------------------------------

def _fragments_of(frame, cfg) -> OpacityFragments:
    frags = frame.smoke.opacity
    if frags is None:       # over the budget: built here, every call (same values)
        frags = build(*build_args(frame, cfg), **build_kwargs(cfg))
    return frags


def _shadowed(frags, density, softness):
    """Per fragment the lit term's factor F lit S [C], S = exp(-density O), and its
    derivatives in density (-O F lit S) and in softness (F S d lit / d softness)."""
    s = jnp.exp(-density * frags.opacity)
    val, dval_s = s, jnp.zeros_like(s)
    if frags.taps is not None:
        sig, dsig = soft_step_and_slope(frags.margin, softness)
        val = val * jnp.where(frags.inside, tap_sum(frags.taps * sig), 1.0)
        dval_s = s * jnp.where(frags.inside, tap_sum(frags.taps * dsig), 0.0)
    if frags.falloff is not None:
        val, dval_s = val * frags.falloff, dval_s * frags.falloff
    return val, -frags.opacity * val, dval_s


def _scatter(values, index, width, height):
    """Fragments [C, k], sorted by pixel, summed into [H, W, k]; index H*W is dropped."""
    out = jnp.zeros((width * height, values.shape[1]), values.dtype)
    return out.at[index].add(values, mode="drop", indices_are_sorted=True).reshape(
        height, width, values.shape[1])


def _lit_terms(frags, density, softness, blend):
    """Per fragment the lit sum's term v [C] (F lit S T_f alpha_f for over, F lit S kappa f
    phi for additive) and its derivatives in density and softness."""
    val, dval_d, dval_s = _shadowed(frags, density, softness)
    if blend != "over":
        return val * frags.cov, dval_d * frags.cov, dval_s * frags.cov
    t = jnp.exp(-density * frags.front)
    a = -jnp.expm1(-density * frags.cov)
    # d (T a) / d density = T (cov (1 - a) - P a), as `_over._weights`
    dta = t * (frags.cov * (1.0 - a) - frags.front * a)
    return val * t * a, dval_d * t * a + val * dta, dval_s * t * a


# The sums below have custom JVPs, as the other rungs' (`_over._lit_sum`, `_wboit._sums`):
# only density and softness reach them (the fragments are constants of the frame), so every
# tangent a jacfwd pushes comes from one pass that sums the derivative images beside the
# value. Plain autodiff pushed each tangent through the scatter of its own, and XLA:CPU ran
# the batched tangents 8x slower than one.

@partial(jax.custom_jvp, nondiff_argnums=(3, 4, 5))
def _lit_sum(density, softness, frags, width, height, blend):
    v, _, _ = _lit_terms(frags, density, softness, blend)
    return _scatter(v[:, None], frags.index, width, height)[..., 0]


@_lit_sum.defjvp
def _lit_sum_jvp(width, height, blend, primals, tangents):
    density, softness, frags = primals
    out = _scatter(jnp.stack(_lit_terms(frags, density, softness, blend), -1), frags.index,
                   width, height)
    return out[..., 0], out[..., 1] * tangents[0] + out[..., 2] * tangents[1]


def _wboit_terms(frags, density, softness):
    """Per fragment a_f w_f, a_f w_f F lit S and the derivatives: [C, 5] = (w, w v, dw/d
    density, d (w v) / d density, d (w v) / d softness)."""
    a = -jnp.expm1(-density * frags.cov)
    w = a * a * frags.depth_weight
    dw = 2.0 * a * frags.cov * (1.0 - a) * frags.depth_weight   # da/d density = cov (1 - a)
    v, dv_d, dv_s = _shadowed(frags, density, softness)
    return jnp.stack([w, w * v, dw, dw * v + w * dv_d, w * dv_s], -1)


@partial(jax.custom_jvp, nondiff_argnums=(3, 4))
def _wboit_sums(density, softness, frags, width, height):
    return _scatter(_wboit_terms(frags, density, softness)[:, :2], frags.index, width, height)


@_wboit_sums.defjvp
def _wboit_sums_jvp(width, height, primals, tangents):
    density, softness, frags = primals
    out = _scatter(_wboit_terms(frags, density, softness), frags.index, width, height)
    dd, ds = tangents[0], tangents[1]
    return out[..., :2], jnp.stack([out[..., 2] * dd, out[..., 3] * dd + out[..., 4] * ds], -1)


def wboit_sums(params, frame, cfg):
    """blend = wboit's (A, L) [H, W] (`_wboit.sums`) with the smoke's own shadow: sum_f a_f
    w_f and sum_f a_f w_f F_f lit_f S_f. Differentiable in density and softness (custom
    JVP)."""
    out = _wboit_sums(params.density, params.softness, _fragments_of(frame, cfg), cfg.width,
                      cfg.height)
    return out[..., 0], out[..., 1]


def direct_lit_at(params, light, shadow_map, maps, cfg):
    """F lit S at world points x [..., 3] -> [...], S = exp(-density O) from the frame's
    opacity maps (`OpacityMaps`), lit the external shadow's soft weight (1 without a
    shadow map) and F the light's factor: what the additive rung's lit sum weighs each
    fragment's coverage with, at its shadow point."""
    lit_f = lit_and_falloff(light, shadow_map, cfg.bias, params.softness,
                            cfg.soft_weight == "one_sided", target_of(cfg))
    return lambda x: jnp.exp(-params.density * opacity_at(light, maps, x)) * lit_f(x)


def _direct_lit_sum(params, frame, cfg):
    """The additive lit sum sum kappa f phi F lit S [H, W] splatted straight from the
    particles, for a frame whose fragments are not stored (prepare over the fragment
    budget; the frame loop forms it beside the coverage, `SmokeFrame.lit_sum`). The additive
    sum needs no order, so the fragments are neither built nor sorted: per fragment the same
    factors as `build` and `_shadowed` (S at the shadow point, the taps' soft weight, F),
    summed by `splat_sum`. Differentiated by autodiff."""
    sm = frame.smoke
    at_points = direct_lit_at(params, frame.light_view, frame.shadow_map, frame.opacity, cfg)
    weight = splat_weight(at_points, sm.pos, cfg.shadow_mode, cfg.shadow_blend)
    return splat_sum(frame.view, cfg.width, cfg.height, cfg.buckets, sm.pos, sm.radius,
                     sm.fade, _over.scene_depth(frame, cfg, jnp.float32),
                     cfg.soft_fade_distance, weight, cfg.layout.splat_chunk_pixels)


def smoke_layer(params, frame, cfg):
    """The smoke layer [H, W, 3] with the smoke's own shadow: the lit term of every fragment
    times S = exp(-density O). Additive: density rho_s (A_s sum kappa f phi + g I_L sum
    kappa f phi F lit S); over: rho_s (A_s (1 - T) + g I_L sum_f T_f alpha_f F_f lit_f S_f)
    (g the lit gain, F the falloff, 1 when off). wboit's is `_wboit.smoke_layer` (which
    calls `wboit_sums`; `_render.smoke_layer` dispatches to it first)."""
    if cfg.blend == "wboit":
        raise ValueError("blend = wboit: the smoke layer is _wboit.smoke_layer")
    sm = frame.smoke
    if cfg.blend == "additive" and sm.lit_sum is not None:
        lit_sum = sm.lit_sum    # formed with the coverage, at these parameters (`_loop`)
    elif cfg.blend == "additive" and sm.opacity is None:
        lit_sum = _direct_lit_sum(params, frame, cfg)
    elif cfg.blend == "over" and sm.lit_sum is not None:
        lit_sum = sm.lit_sum    # drawn with the coverage, at these parameters (`_loop`)
    elif cfg.blend == "over" and sm.opacity is None and cfg.layout.over_order == "scan":
        # nothing stored: drawn in depth order, F lit S at each fragment (`_over`)
        lit_sum = _over.frame_scan_lit_sum(params, frame, cfg, lit_at=direct_lit_at(
            params, frame.light_view, frame.shadow_map, frame.opacity, cfg))
    else:
        lit_sum = _lit_sum(params.density, params.softness, _fragments_of(frame, cfg),
                           cfg.width, cfg.height, cfg.blend)
    albedo = lead(jnp.asarray(cfg.smoke_albedo, lit_sum.dtype), 3)
    li = lead(params.lit_gain * frame.light_intensity, 3)
    if cfg.blend == "over":
        opacity = -jnp.expm1(-params.density * sm.coverage_sum)        # 1 - T
        return albedo * (params.smoke_ambient * opacity[..., None] + li * lit_sum[..., None])
    light = params.smoke_ambient * sm.coverage_sum[..., None] + li * lit_sum[..., None]
    return params.density * albedo * light
