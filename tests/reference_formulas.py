"""An independent float64 reference for the formulas of docs/MODEL.md.

Written from MODEL.md alone, in plain numpy/math: it imports nothing of jsmoke, so that
`test_formulas.py` and `test_formulas_gl.py` compare jsmoke's two back ends with values that
were not computed by the code under test. Each function names the formula it implements and
says how it gets there; scalar loops are used where a vectorised form would look like the
library's (the point is a second derivation, not speed).
"""

from __future__ import annotations

import math

import numpy as np

UP = np.array([0.0, 1.0, 0.0])


def sat(x):
    """sat(x) = clamp(x, 0, 1) (MODEL.md notation)."""
    return np.clip(x, 0.0, 1.0)


def sigmoid(x):
    """σ(x) = 1 / (1 + e^-x) (MODEL.md notation), for scalars or arrays."""
    return 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))


def normalize(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# --- §1 cameras: a look-at pinhole, OpenGL conventions -----------------------------------

def look_at(eye, target, up=(0.0, 1.0, 0.0)):
    """(right, up, forward) of gluLookAt: forward f = (target - eye)/|.|, right = f x up
    normalised, true up = right x f. Right-handed, y up (MODEL.md §1)."""
    f = normalize(np.subtract(target, eye))
    r = normalize(np.cross(f, up))
    return r, np.cross(r, f), f


def pixel_ray(eye, target, up, fov_deg, width, height, row, col):
    """Direction d of the ray through the centre of pixel (row, col), scaled so that
    d . forward = 1 (then eye + z d is at view depth z). MODEL.md §1: pixels are sampled at
    their centres (col + 0.5, row + 0.5), row 0 the top row, so the normalised device
    coordinates are ndc_x = 2 (col + 0.5)/W - 1 and ndc_y = 1 - 2 (row + 0.5)/H; the image
    plane at depth 1 spans tan(fov/2) * aspect across and tan(fov/2) up."""
    r, u, f = look_at(eye, target, up)
    t = math.tan(math.radians(fov_deg) / 2.0)
    nx = 2.0 * (col + 0.5) / width - 1.0
    ny = 1.0 - 2.0 * (row + 0.5) / height
    return f + nx * t * (width / height) * r + ny * t * u


def ray_plane(eye, d, point, normal):
    """Ray eye + s d against the plane through `point` with `normal`: (s, hit point)."""
    s = float(np.dot(np.subtract(point, eye), normal) / np.dot(d, normal))
    return s, np.asarray(eye, np.float64) + s * np.asarray(d, np.float64)


def ray_triangle(eye, d, v0, v1, v2):
    """Möller–Trumbore: the ray eye + s d against triangle (v0, v1, v2). Returns (s, bary)
    with bary = (1 - b1 - b2, b1, b2) the weights of v0, v1, v2 of the hit point, or None
    when the ray misses (a barycentric < 0). Cramer's rule on eye + s d = v0 + b1 e1 + b2 e2."""
    v0, v1, v2 = (np.asarray(v, np.float64) for v in (v0, v1, v2))
    e1, e2 = v1 - v0, v2 - v0
    pvec = np.cross(d, e2)
    det = float(np.dot(e1, pvec))
    tvec = np.asarray(eye, np.float64) - v0
    b1 = float(np.dot(tvec, pvec)) / det
    qvec = np.cross(tvec, e1)
    b2 = float(np.dot(d, qvec)) / det
    s = float(np.dot(e2, qvec)) / det
    if b1 < 0 or b2 < 0 or b1 + b2 > 1:
        return None
    return s, np.array([1.0 - b1 - b2, b1, b2])


# --- §2 particle update ----------------------------------------------------------------

def life_steps(lifetime, dt):
    """L = round(T / dt) steps of life (MODEL.md §2)."""
    return int(round(lifetime / dt))


def phase(i, per_slot, L):
    """k_i = floor(L (i mod m) / m): staggered phases within a slot (MODEL.md §2)."""
    return (L * (i % per_slot)) // per_slot


def age(k, n, L, dt):
    """a = ((k_i + n) mod L) dt, the age after step n (MODEL.md §2)."""
    return ((k + n) % L) * dt


def is_reset(k, n, L):
    """Step n resets particle i when (k_i + n) mod L == 0 (MODEL.md §2)."""
    return (k + n) % L == 0


def slot_positions(center, spacing, nx, nz):
    """Emitter slots on a grid of nx x nz, row-major over (x, z) (slot index ix * nz + iz),
    spacing apart, the grid centred on `center` (MODEL.md §2: slots "in row-major order
    over the grid, centred on the emitter's centre")."""
    out = []
    for ix in range(nx):
        for iz in range(nz):
            out.append([center[0] + (ix - (nx - 1) / 2.0) * spacing, center[1],
                        center[2] + (iz - (nz - 1) / 2.0) * spacing])
    return np.array(out)


def initial_particles(slots, per_slot, rise_speed, L, dt):
    """Step 0 (MODEL.md §2): particle i at slot i div m, p = slot + u a_i up with
    a_i = k_i dt its age, v = u up. Returns (pos [N, 3], vel [N, 3], phases [N])."""
    n = len(slots) * per_slot
    k = np.array([phase(i, per_slot, L) for i in range(n)])
    pos = np.array([slots[i // per_slot] + rise_speed * (k[i] * dt) * UP for i in range(n)])
    vel = np.tile(rise_speed * UP, (n, 1))
    return pos, vel, k


def particle_step(pos, vel, xi, dt, rise_speed, buoyancy, drag, jitter, spawn_jitter,
                  slot_of=None, reset=None):
    """One step (MODEL.md §2), per particle:

        v' = v + (b up - k (v - u up)) dt + j sqrt(dt) xi
        p' = p + v' dt
        on a reset step: p' = slot + j0 (xi_x, 0, xi_z), v' = u up

    The drag pulls v towards the rise velocity u up: with b = j = 0 the excess v - u up
    decays by (1 - k dt) a step. pos, vel, xi [N, 3]; slot_of [N, 3] each particle's slot;
    reset [N] bool."""
    out_p, out_v = [], []
    for i in range(len(pos)):
        v = np.asarray(vel[i], np.float64)
        x = np.asarray(xi[i], np.float64)
        if reset is not None and reset[i]:
            out_p.append(np.asarray(slot_of[i], np.float64)
                         + spawn_jitter * np.array([x[0], 0.0, x[2]]))
            out_v.append(rise_speed * UP)
            continue
        accel = buoyancy * UP - drag * (v - rise_speed * UP)
        v_new = v + accel * dt + jitter * math.sqrt(dt) * x
        out_v.append(v_new)
        out_p.append(np.asarray(pos[i], np.float64) + v_new * dt)
    return np.array(out_p), np.array(out_v)


def radius_and_fade(a, r0, growth, lifetime, fade_in, fade_out):
    """r = r0 + g a; f(a) = sat(a / tau_in) sat((T - a) / tau_out) (MODEL.md §2)."""
    a = np.asarray(a, np.float64)
    return r0 + growth * a, sat(a / fade_in) * sat((lifetime - a) / fade_out)


# --- §4 billboards, kernel, soft particles ---------------------------------------------

def kernel(q):
    """κ(q) = max(0, 1 - |q|^2)^2 at billboard coordinate q = (x, y) (MODEL.md §4)."""
    q = np.asarray(q, np.float64)
    return max(0.0, 1.0 - float(q @ q)) ** 2


def footprint_px(radius, view_depth, height, fov_deg):
    """Footprint diameter 2 r f / z in pixels, f = H / (2 tan(fov/2)) pixels per unit of
    lateral/depth: a length l at view depth z spans l f / z pixels, and the billboard is
    2 r across."""
    return 2.0 * radius * height / (2.0 * math.tan(math.radians(fov_deg) / 2.0)) / view_depth


def billboard_hit(eye, d, centre, radius, right, up, forward):
    """Where the pixel-centre ray eye + s d meets the billboard's plane (through the
    particle centre, spanned by the camera's right and up, so its normal is forward), and
    the billboard coordinate there: q = ((w - p).R, (w - p).U) / r (MODEL.md §4, corners
    p ± r (R x + U y)). Returns (w, q, z_f) with z_f the fragment's view depth."""
    s, w = ray_plane(eye, d, centre, forward)
    rel = w - np.asarray(centre, np.float64)
    q = np.array([rel @ right, rel @ up]) / radius
    return w, q, float((w - eye) @ forward)


def soft_particle(x, p=2.0):
    """Lorach's contrast curve C(x, p) = 0.5 (2 sat(x))^p for x <= 0.5, else
    1 - 0.5 (2 sat(1 - x))^p (MODEL.md §4); x = (z_s - z_f) / delta."""
    if x <= 0.5:
        return 0.5 * (2.0 * float(sat(x))) ** p
    return 1.0 - 0.5 * (2.0 * float(sat(1.0 - x))) ** p


# --- §1/§4 shadow map lookups ------------------------------------------------------------

def light_coords(point, eye, target, up, fov_deg, aspect=1.0):
    """Project a world point into the light (MODEL.md §1, §4): linear light depth z along
    the light's axis, and texture coordinates s = (ndc_x + 1)/2, t = (ndc_y + 1)/2 with
    ndc = (x / (z tan(fov/2) aspect), y / (z tan(fov/2))). t = 0 is the bottom of the
    light's image, which is row 0 of the map (GL texture order)."""
    r, u, f = look_at(eye, target, up)
    d = np.asarray(point, np.float64) - np.asarray(eye, np.float64)
    x, y, z = d @ r, d @ u, d @ f
    t_half = math.tan(math.radians(fov_deg) / 2.0)
    s = 0.5 * (x / (z * t_half * aspect) + 1.0)
    t = 0.5 * (y / (z * t_half) + 1.0)
    return s, t, z


def point_at(s, t, z, eye, target, up, fov_deg, aspect=1.0):
    """The inverse of `light_coords`: the world point at texture coords (s, t) and linear
    light depth z."""
    r, u, f = look_at(eye, target, up)
    t_half = math.tan(math.radians(fov_deg) / 2.0)
    return (np.asarray(eye, np.float64)
            + z * (f + (2 * s - 1) * t_half * aspect * r + (2 * t - 1) * t_half * u))


def bilinear_taps(s, t, size):
    """The 4 texels around (s, t) of an S x S map and their bilinear weights (MODEL.md §4):
    texel centres at (i + 0.5)/S, so the continuous texel coordinate is u = s S - 0.5; the
    lower texel i0 = floor(u), fraction fu = u - i0 (likewise v, j0, fv along t). Taps in the
    order (i0, j0), (i0+1, j0), (i0, j0+1), (i0+1, j0+1), each index clamped to [0, S-1]
    ("lookups clamp to the edge"), weights (1-fu)(1-fv), fu(1-fv), (1-fu)fv, fu fv.

    Returns (cols [4], rows [4], weights [4], (i0, j0, fu, fv))."""
    u = s * size - 0.5
    v = t * size - 0.5
    i0, j0 = math.floor(u), math.floor(v)
    fu, fv = u - i0, v - j0

    def clamp(i):
        return min(max(i, 0), size - 1)

    cols = [clamp(i0), clamp(i0 + 1), clamp(i0), clamp(i0 + 1)]
    rows = [clamp(j0), clamp(j0), clamp(j0 + 1), clamp(j0 + 1)]
    w = [(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv]
    return np.array(cols), np.array(rows), np.array(w), (i0, j0, fu, fv)


def soft_lit(depths, weights, z, bias, softness):
    """lit = Σ_i b_i σ((z_i + bias - z) / softness) (MODEL.md §4, external shadow)."""
    return float(sum(b * sigmoid((zi + bias - z) / softness) for b, zi in zip(weights, depths)))


def hard_lit(depths, weights, z, bias):
    """2x2 PCF of the hard test z <= z_i + bias (MODEL.md §3, mesh shadow factor s)."""
    return float(sum(b * (1.0 if z <= zi + bias else 0.0) for b, zi in zip(weights, depths)))


def lookup(shadow_map, point, light, bias, softness=None):
    """The shadow factor at a world point: hard PCF (softness None) or the soft weight.
    light: dict(eye, target, up, fov_deg, near, far). 1 outside the light's frustum."""
    s, t, z = light_coords(point, light["eye"], light["target"], light["up"], light["fov_deg"])
    if not (light["near"] < z < light["far"] and 0 <= s <= 1 and 0 <= t <= 1):
        return 1.0
    cols, rows, w, _ = bilinear_taps(s, t, shadow_map.shape[0])
    depths = shadow_map[rows, cols]
    if softness is None:
        return hard_lit(depths, w, z, bias)
    return soft_lit(depths, w, z, bias, softness)


# --- §3 mesh shading ---------------------------------------------------------------------

def blinn_phong(x, normal, eye, light_pos, light_intensity, albedo, ks, shininess, rim,
                shadow, k_a, ao, use_ndl_for_spec=False):
    """C_mesh = ρ (k_a ao + I_L s max(N.L, 0)) + ks I_L s max(N.H, 0)^n
                + C_rim sat(0.7 - N.V)^4                                  (MODEL.md §3)
    with L = normalize(p_L - x), V = normalize(eye - x), H = normalize(L + V), N the
    (normalised) interpolated normal, A_amb ao = k_a ao_f (§3.1).

    use_ndl_for_spec=True gives the wrong formula (N.L in the specular lobe): tests use it to
    show that their point can tell the two apart."""
    x = np.asarray(x, np.float64)
    n = normalize(normal)
    L = normalize(np.asarray(light_pos, np.float64) - x)
    V = normalize(np.asarray(eye, np.float64) - x)
    H = normalize(L + V)
    ndl = max(float(n @ L), 0.0)
    ndh = max(float(n @ H), 0.0)
    lobe = ndl if use_ndl_for_spec else ndh
    i_l = np.asarray(light_intensity, np.float64)
    rho = np.asarray(albedo, np.float64)
    rim_term = np.asarray(rim, np.float64) * float(sat(0.7 - float(n @ V))) ** 4
    return rho * (k_a * ao + i_l * shadow * ndl) + ks * i_l * shadow * lobe ** shininess + rim_term


# --- §7.3 crease normals -----------------------------------------------------------------

def crease_corner_normals(vertices, faces, crease_deg):
    """Per-corner normals (MODEL.md §7.3): at corner (f, k), the area-weighted mean of the
    unit normals of the faces around vertex faces[f][k] whose normal lies within crease_deg
    of face f's own normal, normalised. Area weighting = summing the unnormalised cross
    products e1 x e2 (|e1 x e2| = 2 area). A plain loop over faces and corners."""
    v = np.asarray(vertices, np.float64)
    cross = [np.cross(v[b] - v[a], v[c] - v[a]) for a, b, c in faces]
    unit = [c / np.linalg.norm(c) for c in cross]
    cos_limit = math.cos(math.radians(crease_deg))
    out = np.zeros((len(faces), 3, 3))
    for f, face in enumerate(faces):
        for k, vert in enumerate(face):
            acc = np.zeros(3)
            for g, other in enumerate(faces):
                if vert in other and float(unit[g] @ unit[f]) >= cos_limit:
                    acc += cross[g]
            out[f, k] = acc / np.linalg.norm(acc)
    return out


# --- §3.1 SCAO ---------------------------------------------------------------------------

def adjacency(faces):
    """GL_TRIANGLES_ADJACENCY rows [v0, o01, v1, o12, v2, o20] (MODEL.md §3.1): o_ab the
    vertex, not on edge (a, b), of the face across it; the face's own third vertex at a
    boundary. Manifold meshes only (one neighbour per edge): a plain search."""
    rows = []
    for f, (a, b, c) in enumerate(faces):
        row = []
        for p, q, third in ((a, b, c), (b, c, a), (c, a, b)):
            o = third
            for g, other in enumerate(faces):
                if g != f and p in other and q in other:
                    o = [w for w in other if w not in (p, q)][0]
            row += [p, o]
        rows.append(row)
    return np.array(rows)


def bend_angle(n_f, n_k, t):
    """β = atan2(dot(cross(n_f, n_k), t), dot(n_f, n_k)), > 0 ridge, < 0 valley (§3.1)."""
    return math.atan2(float(np.cross(n_f, n_k) @ t), float(n_f @ n_k))


def face_curvature(vertices, faces):
    """H_f = Σ_k ℓ_k β_k / (4 A_f) over the three edges a -> b of face f (MODEL.md §3.1),
    n_k = normalize(cross(a - b, o - b)) the neighbour's normal, o from `adjacency`; β = 0
    at a boundary edge (o is f's own third vertex: MODEL.md §7.1)."""
    v = np.asarray(vertices, np.float64)
    adj = adjacency(faces)
    out = []
    for f, (a, b, c) in enumerate(faces):
        cr = np.cross(v[b] - v[a], v[c] - v[a])
        area = 0.5 * np.linalg.norm(cr)
        n_f = cr / (2 * area)
        total = 0.0
        for k, (p, q, third) in enumerate(((a, b, c), (b, c, a), (c, a, b))):
            o = adj[f][2 * k + 1]
            if o == third:
                continue
            edge = v[q] - v[p]
            ell = np.linalg.norm(edge)
            n_k = normalize(np.cross(v[p] - v[q], v[o] - v[q]))
            total += ell * bend_angle(n_f, n_k, edge / ell)
        out.append(total / (4.0 * area))
    return np.array(out)


def scao_scale(vertices):
    """λ = 2% of the bounding-box diagonal (MODEL.md §3.1)."""
    v = np.asarray(vertices, np.float64)
    return 0.02 * float(np.linalg.norm(v.max(0) - v.min(0)))


def ambient_occlusion(x, k_c, k_r):
    """ao = (1 + k_r max(x, 0)) / (1 + k_c max(-x, 0)) (MODEL.md §3.1)."""
    return (1.0 + k_r * max(x, 0.0)) / (1.0 + k_c * max(-x, 0.0))


def vertex_average(values, vertices, faces):
    """`smooth` mode (MODEL.md §3.1): a per-face value averaged to each vertex, weighted by
    the areas of the faces around it."""
    v = np.asarray(vertices, np.float64)
    num, den = np.zeros(len(v)), np.zeros(len(v))
    for f, (a, b, c) in enumerate(faces):
        area = 0.5 * np.linalg.norm(np.cross(v[b] - v[a], v[c] - v[a]))
        for w in (a, b, c):
            num[w] += area * values[f]
            den[w] += area
    return num / den


# --- §4 alpha-additive compositing -------------------------------------------------------

def composite(background, fragments):
    """C = C_background_or_mesh + Σ α c over every fragment (SRC_ALPHA, ONE; MODEL.md §4),
    with α = density κ(q) f(a) φ and c = ρ_s ⊙ (A_s + I_L lit). fragments: an iterable of
    dicts with keys density, kappa, fade, phi, albedo, ambient, intensity, lit."""
    c = np.asarray(background, np.float64).copy()
    for fr in fragments:
        alpha = fr["density"] * fr["kappa"] * fr["fade"] * fr["phi"]
        light = fr["ambient"] + np.asarray(fr["intensity"]) * fr["lit"]
        colour = np.asarray(fr["albedo"]) * light
        c = c + alpha * colour
    return c


# --- §8.6 weighted blended order-independent transparency -------------------------------

def wboit_depth_weight(z):
    """McGuire & Bavoil (2013), eq. 8, as printed: the weight is alpha times
    max(1e-2, min(3e3, 10 / (1e-5 + (|z|/10)^3 + (|z|/200)^6))), z the view depth."""
    return max(1e-2, min(3e3, 10.0 / (1e-5 + (abs(z) / 10.0) ** 3 + (abs(z) / 200.0) ** 6)))


def composite_wboit(behind, fragments, eps=1e-12):
    """MODEL.md 8.6 for one pixel, a loop over its fragments (z, tau, colour) in any order:
    a = 1 - e^-tau, w = a g(z), accum += c a w, A += a w, R *= 1 - a; the pixel is
    accum / max(A, eps) (1 - R) + R behind. Returns (C, accum [3], A, R)."""
    accum = np.zeros(3)
    total = 0.0
    reveal = 1.0
    for z, tau, colour in fragments:
        a = 1.0 - math.exp(-tau)
        w = a * wboit_depth_weight(z)
        accum = accum + np.asarray(colour, np.float64) * a * w
        total += a * w
        reveal *= 1.0 - a
    c = accum / max(total, eps) * (1.0 - reveal) + reveal * np.asarray(behind, np.float64)
    return c, accum, total, reveal
