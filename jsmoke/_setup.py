"""The host inputs both back ends share: who draws what, when and from where.

Everything here is computed on the host from the scene alone: the step of each frame, the
light's path and views, the cameras, the particles' emitter slots, phases and host-drawn
noise, and the tolerances both back ends apply to the same geometry. The JAX pipeline
(`_prepare`) and the GL reference (`jsmoke.gl`) both call these functions, so that they
differ only in how they rasterise and round, never in what they are asked to draw.
"""

from __future__ import annotations

import math

import numpy as np

from ._camera import View, make_view
from ._scene import RenderSettings, Scene, SceneError, SmokeSettings

#: Zero-area threshold of a face, relative to the squared bounding-box diagonal of its
#: mesh part: far below any face a modeller would keep, far above float64 round-off on
#: the cross product of two edges. SCAO gives such faces x = 0 in both back ends.
AREA_EPS = 1e-12


def bbox_diagonal(vertices) -> float:
    """Length of the axis-aligned bounding box's diagonal (scene units); 0 for no vertices."""
    v = np.asarray(vertices, np.float64)
    if len(v) == 0:
        return 0.0
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))


def area_tolerance(vertices) -> float:
    """The area (scene units^2) below which a face of this vertex set counts as degenerate."""
    return AREA_EPS * bbox_diagonal(vertices) ** 2


# --- time -----------------------------------------------------------------------------------

def frame_steps(render: RenderSettings, frames: int | None = None) -> np.ndarray:
    """The step index n at which each frame is drawn: warmup + f * steps_per_frame."""
    frames = render.frames if frames is None else frames
    return render.warmup_steps + np.arange(frames) * render.steps_per_frame


# --- the light and the cameras --------------------------------------------------------------

def light_position(scene: Scene, step: int) -> np.ndarray:
    """The light at step n (world): fixed, or on the thesis's circle p_L(t) = c + r(cos wt,
    0, sin wt) + h up with t = n dt."""
    li = scene.light
    if li.orbit is None:
        return np.asarray(li.position, np.float64)
    o = li.orbit
    w = o.angular_speed * step * scene.render.dt
    return np.asarray(o.center) + o.radius * np.array([math.cos(w), 0.0, math.sin(w)]) \
        + o.height * np.array([0.0, 1.0, 0.0])


def light_view(scene: Scene, position) -> View:
    """The shadow map's view from `position` towards the light's target (square)."""
    li = scene.light
    try:
        return make_view(position, li.target, li.up, li.fov_deg, 1.0, li.near, li.far)
    except ValueError as e:
        raise SceneError(f"{scene.path}: light: {e}") from None


def camera_view(scene: Scene, index: int = 0) -> View:
    """Camera `index` of the scene (0: [camera], then the [[view]]s), at the render's aspect."""
    cam = scene.cameras[index]
    r = scene.render
    return make_view(cam.eye, cam.target, cam.up, cam.fov_deg, r.width / r.height, cam.near,
                     cam.far)


# --- the particles' host inputs -------------------------------------------------------------

def slot_positions(smoke: SmokeSettings) -> np.ndarray:
    """(nx*nz, 3) emitter slots (world), row-major over (nx, nz), centred on smoke.center."""
    nx, nz = smoke.grid
    ix, iz = np.meshgrid(np.arange(nx), np.arange(nz), indexing="ij")
    off_x = (ix.ravel() - (nx - 1) / 2.0) * smoke.spacing
    off_z = (iz.ravel() - (nz - 1) / 2.0) * smoke.spacing
    c = np.asarray(smoke.center, np.float64)
    return np.stack([c[0] + off_x, np.full(off_x.shape, c[1]), c[2] + off_z], 1)


def particle_slots(smoke: SmokeSettings) -> np.ndarray:
    """(N, 3) the emitter slot of each particle: particle i belongs to slot i div m."""
    return np.repeat(slot_positions(smoke), smoke.per_slot, axis=0)


def life_steps(smoke: SmokeSettings, dt: float) -> int:
    """L = round(T / dt), at least 1: a particle's life in steps."""
    return max(int(round(smoke.lifetime / dt)), 1)


def phases(smoke: SmokeSettings, dt: float) -> np.ndarray:
    """(N,) int32 step phase k_i = floor(L (i mod m) / m): staggered so that the system
    starts near steady state (MODEL.md section 2)."""
    m = smoke.per_slot
    i = np.arange(smoke.count)
    return ((life_steps(smoke, dt) * (i % m)) // m).astype(np.int32)


def draw_noise(smoke: SmokeSettings, render: RenderSettings,
               frames: int | None = None) -> np.ndarray:
    """Host-drawn standard normals for steps 1..n_last, (n_last, N, 3) float32; row n-1
    drives step n. Seeded from render.seed, so every run and both back ends agree."""
    n_last = int(frame_steps(render, frames)[-1])
    rng = np.random.default_rng(render.seed)
    return rng.standard_normal((n_last, smoke.count, 3), dtype=np.float32)


# --- opacity shadow maps (MODEL.md 8.4) -------------------------------------------------------

def particle_radius_fade(smoke: SmokeSettings, dt: float, step: int):
    """(radius [N], fade [N]) float32 at step n, from the integer age counter (MODEL.md 2),
    in the order the particle pass's vertex shader forms them: for a back end that holds
    the positions but not the ages on the host."""
    a = ((phases(smoke, dt) + int(step)) % life_steps(smoke, dt)).astype(np.float32) \
        * np.float32(dt)
    f32 = np.float32
    r = f32(smoke.radius) + f32(smoke.growth) * a
    f = np.clip(a / f32(smoke.fade_in), 0, 1) * np.clip((f32(smoke.lifetime) - a)
                                                          / f32(smoke.fade_out), 0, 1)
    return r.astype(np.float32), f.astype(np.float32)


def opacity_depths(light: View, pos, radius, fade, layers: int) -> tuple[float, float]:
    """(d_0, Delta) of the opacity layers d_k = d_0 + k Delta, k = 1..K: d_0 the least
    z_p - r_p and d_K the largest z_p + r_p over the live particles (fade > 0, light depth
    z_p inside (near, far)), z_p in float64 from the given (float32) positions; rounded to
    float32, the values both back ends then use. (0, 1) when no particle is live (every
    layer is then empty)."""
    eye, fwd = (np.asarray(v, np.float64) for v in (light.eye, light.forward))
    z = (np.asarray(pos, np.float64) - eye) @ fwd
    r = np.asarray(radius, np.float64)
    live = (np.asarray(fade) > 0) & (z > float(light.near)) & (z < float(light.far))
    if not live.any():
        return 0.0, 1.0
    d0 = float(np.min((z - r)[live]))
    dk = float(np.max((z + r)[live]))
    return float(np.float32(d0)), float(np.float32((dk - d0) / int(layers)))


def deep_opacity_depths(front, back, layers: int) -> tuple[np.ndarray, float]:
    """`[smoke] opacity_maps = "deep"` (MODEL.md 8.4; Yuksel & Keyser 2008): (d_0 [S, S],
    Delta) of layers d_k(i, j) = d_0(i, j) + k Delta that start at each texel's nearest
    smoke. front [S, S]: the least z_p - r_p of the particles covering a texel (the light's
    far plane where none does); back [S, S]: the largest z_p + r_p (0 where none), both
    float32 as a back end's pass formed them. Delta = the thickest texel's extent / K, in
    float64 rounded to float32, so that every texel's smoke lies within its K layers; 1 when
    no texel is covered."""
    front = np.asarray(front, np.float32)
    back = np.asarray(back, np.float64)
    covered = back > 0
    if not covered.any():
        return front, 1.0
    thick = float(np.max(back[covered] - np.asarray(front, np.float64)[covered]))
    return front, float(np.float32(thick / int(layers)))
