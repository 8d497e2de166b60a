"""A physically based reference of a jsmoke scene, rendered by Mitsuba 3 (`volpath`).

The scene is exported as jsmoke loads it, so that the reference and the model see the same
things: the meshes in world space from jsmoke's own loading (per-corner normals, one shape
per [[mesh]]), diffuse BSDFs with the scene's albedos, the same camera, a point light on the
same path (Mitsuba's `spot` where the scene's light has a spot cone), a constant environment
for the ambient terms, and the smoke as a heterogeneous medium voxelised from jsmoke's own
particles of each frame. docs/MODEL.md section 9 gives
each correspondence and what cannot be matched; `export` lists the latter for the scene at
hand (`Export.notes`), and the reference's metadata keeps them.

Mitsuba is an optional dependency (`pip install -e '.[mitsuba]'`); its LLVM variant needs the
system's libLLVM (`apt-get install libllvm19`; `DRJIT_LIBLLVM_PATH` names it when it is not
where Dr.Jit looks). Either missing is a one-line `ReferenceError`.
"""

from __future__ import annotations

import glob
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._scene import Scene, SceneError

VARIANT = "llvm_ad_rgb"
#: volpath's longest path by default, for the CLI's --max-depth and the API alike (MODEL.md
#: 9; the committed references were made with it): 2 is single scattering.
MAX_DEPTH = 16

#: The 3D kernel whose line integral is the billboard kernel: for k3(r) = (1 - r^2)^(3/2)
#: on the unit ball, the integral along a line at distance q from the centre is
#: (3 pi / 8) (1 - q^2)^2 = (3 pi / 8) kappa(q). With sigma_t = density f k3(|x-p|/r) C / r
#: and C = 8 / (3 pi), a particle's optical depth through any line at billboard coordinate q
#: is density f kappa(q): jsmoke's tau (without the soft-particle fade, which the medium
#: gets from the surfaces that cut it).
KERNEL_NORM = 8.0 / (3.0 * math.pi)

#: Voxels per smallest particle radius, and the most voxels a grid may have (memory).
VOXELS_PER_RADIUS = 2.5
MAX_VOXELS = 12_000_000


class ReferenceError(RuntimeError):
    """Mitsuba or its LLVM back end is missing, or the scene cannot be exported; one line."""


# --- Mitsuba, loaded on demand -----------------------------------------------------------------

_LLVM_GLOBS = ("/usr/lib/x86_64-linux-gnu/libLLVM*.so*", "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
               "/usr/lib/llvm-*/lib/libLLVM*.so*", "/usr/local/lib/libLLVM*.so*")


def _llvm_candidates() -> list[str]:
    """libLLVM shared objects on this machine, newest version first (Dr.Jit needs >= 16:
    older ones fail to select some vector instructions)."""
    found = sorted({p for g in _LLVM_GLOBS for p in glob.glob(g)})

    def version(p):
        digits = "".join(c if c.isdigit() else " " for c in os.path.basename(p)).split()
        return int(digits[0]) if digits else 0
    return sorted((p for p in found if version(p) >= 16), key=version, reverse=True)


_MI = None


def mitsuba():
    """The `mitsuba` module with the LLVM RGB variant set, or a one-line ReferenceError."""
    global _MI
    if _MI is not None:
        return _MI
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        cands = _llvm_candidates()
        if cands:
            os.environ["DRJIT_LIBLLVM_PATH"] = cands[0]
    try:
        import mitsuba as mi
    except ImportError:
        raise ReferenceError("Mitsuba 3 is not installed: pip install -e '.[mitsuba]'") from None
    try:
        mi.set_variant(VARIANT)
        mi.Float([0.0])   # the LLVM back end starts on first use
    except Exception as e:     # Dr.Jit raises ImportError/RuntimeError without libLLVM
        where = os.environ.get("DRJIT_LIBLLVM_PATH")
        raise ReferenceError(
            f"Mitsuba's LLVM back end did not start ({str(e).splitlines()[0][:120]}): install "
            "the system's libLLVM (e.g. apt-get install libllvm19) and set DRJIT_LIBLLVM_PATH "
            "to it" + (f" (now {where})" if where else "")) from None
    _MI = mi
    return mi


# --- the medium ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Grid:
    """sigma_t [Z, Y, X] (1/scene unit) at voxel centres on the box [lo, lo + shape * voxel]
    (world; voxel [3], the size per axis x, y, z)."""
    sigma_t: np.ndarray
    lo: np.ndarray
    voxel: np.ndarray

    @property
    def hi(self) -> np.ndarray:
        return self.lo + np.asarray(self.sigma_t.shape[::-1]) * self.voxel


@dataclass(frozen=True)
class Box:
    """The medium's box (world): the smoke's bounds grown to hold every mesh part that
    reaches into them (`parts`: their indices in `SceneMesh.parts`)."""
    lo: np.ndarray
    hi: np.ndarray
    parts: tuple


def _overlaps(lo, hi, plo, phi) -> bool:
    return bool(np.all(plo <= hi) and np.all(phi >= lo))


def _inside(x, lo, hi) -> bool:
    x = np.asarray(x, np.float64)
    return bool(np.all(x > lo) and np.all(x < hi))


def medium_box(pos, radius, mesh, margin: float = 1e-3) -> Box:
    """The smallest box holding the particles (p +- r) and, repeatedly, each mesh part whose
    bounds meet the box, grown by `margin` of its diagonal (so that no surface lies on the
    box's faces)."""
    pos = np.asarray(pos, np.float64)
    radius = np.asarray(radius, np.float64)
    lo = (pos - radius[:, None]).min(0)
    hi = (pos + radius[:, None]).max(0)
    parts = set()
    if mesh is not None:
        bounds = [(mesh.triangles[p.start:p.stop].reshape(-1, 3).min(0).astype(np.float64),
                   mesh.triangles[p.start:p.stop].reshape(-1, 3).max(0).astype(np.float64))
                  for p in mesh.parts]
        grew = True
        while grew:
            grew = False
            for i, (plo, phi) in enumerate(bounds):
                if i not in parts and _overlaps(lo, hi, plo, phi):
                    parts.add(i)
                    lo, hi = np.minimum(lo, plo), np.maximum(hi, phi)
                    grew = True
    pad = margin * float(np.linalg.norm(hi - lo)) + 1e-6
    return Box(lo - pad, hi + pad, tuple(sorted(parts)))


def voxelise(pos, radius, fade, density: float, box: Box | None = None,
             voxel: float | None = None) -> Grid:
    """The smoke of one frame as an extinction grid over `box` (default: the particles'
    bounds): sigma_t(x) = sum_i density f_i k3(|x - p_i| / r_i) KERNEL_NORM / r_i at voxel
    centres (pos [N, 3], radius [N], fade [N]). The voxel size defaults to the smallest live
    radius / VOXELS_PER_RADIUS, larger where the grid would exceed MAX_VOXELS."""
    pos = np.asarray(pos, np.float64)
    radius = np.asarray(radius, np.float64)
    fade = np.asarray(fade, np.float64)
    if box is None:
        box = medium_box(pos, radius, None)
    lo, hi = box.lo, box.hi
    live = (fade > 0) & (radius > 0)
    if voxel is None:
        voxel = float(radius[live].min()) / VOXELS_PER_RADIUS if live.any() else \
            float(np.max(hi - lo))
        voxel = max(voxel, (float(np.prod(hi - lo)) / MAX_VOXELS) ** (1 / 3))
    n = np.maximum(np.ceil((hi - lo) / voxel).astype(int), 2)
    size = (hi - lo) / n     # the box exactly, voxels of about `voxel` per axis
    grid = np.zeros(n[::-1], np.float64)
    if density > 0:
        centres = [lo[k] + (np.arange(n[k]) + 0.5) * size[k] for k in range(3)]
        for p, r, f in zip(pos[live], radius[live], fade[live]):
            i0 = np.clip(np.floor((p - r - lo) / size).astype(int), 0, n)
            i1 = np.clip(np.ceil((p + r - lo) / size).astype(int) + 1, 0, n)
            dx, dy, dz = ((centres[k][i0[k]:i1[k]] - p[k]) / r for k in range(3))
            d2 = dz[:, None, None] ** 2 + dy[None, :, None] ** 2 + dx[None, None, :] ** 2
            grid[i0[2]:i1[2], i0[1]:i1[1], i0[0]:i1[0]] += \
                (density * f * KERNEL_NORM / r) * np.maximum(1.0 - d2, 0.0) ** 1.5
    return Grid(grid.astype(np.float32), np.asarray(lo, np.float64), size)


# --- the export ---------------------------------------------------------------------------------

@dataclass
class Export:
    """One frame of the scene as a Mitsuba scene dict, and what it could not match."""
    scene: dict
    notes: list = field(default_factory=list)
    grid: Grid | None = None
    light_intensity: tuple = ()


def _rgb(v):
    return {"type": "rgb", "value": [float(x) for x in v]}


def scene_notes(scene: Scene, mesh, max_depth: int = MAX_DEPTH) -> list[str]:
    """What the physically based export cannot match for this scene, one short line each
    (max_depth: volpath's longest path; 2 is single scattering, no interreflection)."""
    notes = []
    if mesh is not None:
        if np.any(mesh.specular > 0):
            notes.append("specular highlights are not exported (diffuse BSDFs only)")
        if mesh.has_rim:
            notes.append("the rim highlight is not exported")
        notes.append("ambient: a constant environment of radiance scao_ambient, occluded by "
                     "the meshes (true ambient occlusion, not SCAO)")
    if scene.smoke is not None and mesh is not None and \
            scene.params.smoke_ambient != scene.params.scao_ambient:
        notes.append(f"the smoke's ambient is the same environment (scao_ambient "
                     f"{scene.params.scao_ambient:g}), not smoke_ambient "
                     f"{scene.params.smoke_ambient:g}")
    if getattr(scene.light, "falloff", "none") == "none":
        # Mitsuba's point and spot lights both fall off as 1/d^2, with no switch to turn it off
        kind = "spot" if scene.light.spot_angles() is not None else "point"
        notes.append(f"the {kind} light falls off as 1/d^2 (jsmoke's light.falloff = \"none\" "
                     "is constant); irradiance matches at the light's target")
    if any(float(c) != 0.0 for c in scene.render.background):
        notes.append("the background (no mesh) is black, not render.background")
    if scene.smoke is not None:
        bounces = "multiple scattering" if max_depth > 2 else \
            "single scattering only (max depth 2)" if max_depth == 2 else \
            "no scattering (max depth 1)"
        notes.append("smoke: single-scattering albedo smoke.albedo, isotropic phase, "
                     f"{bounces}; no soft-particle fade (surfaces cut the medium)")
    return notes


def export(scene: Scene, frame: int = 0, view: int = 0, max_depth: int = MAX_DEPTH,
           mesh=None, smoke=None) -> Export:
    """Frame `frame` seen from camera `view` as a Mitsuba scene dict (`mitsuba().load_dict`).

    mesh: the scene's `SceneMesh` (loaded here when None); smoke: `simulate_smoke`'s (pos,
    radius, fade) stacks for at least frame + 1 frames (simulated here when None)."""
    from ._mesh import load_meshes
    from ._prepare import simulate_smoke
    from ._setup import frame_steps, light_position
    mi = mitsuba()
    r = scene.render
    if mesh is None:
        mesh = load_meshes(scene.meshes, r.scao_mode, scene.path)
    step = int(frame_steps(r, frame + 1)[frame])
    p_light = light_position(scene, step)
    d0 = float(np.linalg.norm(np.asarray(scene.light.target) - p_light))
    if d0 <= 0:
        raise SceneError(f"{scene.path}: light: position equals its target")
    # jsmoke's direct term is rho I_L max(N.L, 0) at the target; a diffuse BSDF under a point
    # light of intensity I gives (rho / pi) I cos / d^2: I = pi I_L d0^2
    intensity = tuple(math.pi * d0 * d0 * float(c) for c in scene.light.intensity)

    medium = None
    grid = None
    box = None
    if scene.smoke is not None:
        if smoke is None:
            smoke = simulate_smoke(scene, frame + 1)
        pos, rad, fade = (np.asarray(a[frame]) for a in smoke)
        box = medium_box(pos, rad, mesh)
        grid = voxelise(pos, rad, fade, scene.params.density, box=box)
        to_world = mi.ScalarTransform4f().translate(grid.lo.tolist()) @ \
            mi.ScalarTransform4f().scale((grid.hi - grid.lo).tolist())
        medium = mi.load_dict({
            "type": "heterogeneous",
            "albedo": {"type": "constvolume", "value": _rgb(scene.smoke.albedo)},
            "sigma_t": {"type": "gridvolume", "to_world": to_world, "filter_type": "trilinear",
                        "grid": mi.VolumeGrid(grid.sigma_t[..., None])},
            "scale": 1.0,
            "phase": {"type": "isotropic"},
        })
    cam = scene.cameras[view]
    sensor = {
        "type": "perspective", "fov": float(cam.fov_deg), "fov_axis": "y",
        "near_clip": float(cam.near), "far_clip": float(cam.far),
        "to_world": mi.ScalarTransform4f().look_at(origin=[float(x) for x in cam.eye],
                                                   target=[float(x) for x in cam.target],
                                                   up=[float(x) for x in cam.up]),
        "film": {"type": "hdrfilm", "width": r.width, "height": r.height,
                 "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        "sampler": {"type": "independent"},
    }
    light = light_dict(mi, scene.light, p_light, intensity)
    d = {"type": "scene",
         "integrator": {"type": "volpath", "max_depth": int(max_depth), "hide_emitters": True},
         "sensor": sensor, "light": light,
         "ambient": {"type": "constant", "radiance": _rgb([scene.params.scao_ambient] * 3)}}
    inside = []
    if medium is not None:
        # The medium fills a box (null surface, the grid's bounds) that holds the smoke and
        # every mesh that reaches into it, so that each path segment inside it, from the
        # camera, a light or a surface, is tracked through the smoke; Mitsuba mis-tracks a
        # medium outside its grid's bounds, so nothing outside the box carries it.
        lo, hi = grid.lo, grid.hi
        d["smoke_box"] = {
            "type": "cube", "bsdf": {"type": "null"}, "interior": medium,
            "to_world": mi.ScalarTransform4f().translate(((lo + hi) / 2).tolist()) @
            mi.ScalarTransform4f().scale(((hi - lo) / 2).tolist())}
        if _inside(cam.eye, lo, hi):
            sensor["medium"] = medium
        if _inside(p_light, lo, hi):
            light["medium"] = medium
        inside = box.parts
    if mesh is not None:
        for i, part in enumerate(mesh.parts):
            d[f"mesh{i}"] = _mitsuba_mesh(mi, mesh, part, i, medium if i in inside else None)
    return Export(d, scene_notes(scene, mesh, max_depth), grid, intensity)


def light_dict(mi, light, p_light, intensity) -> dict:
    """The Mitsuba emitter of jsmoke's light at p_light [3] (this frame's position) with
    radiant intensity `intensity` (RGB, W/sr at the axis): a `point` light, or with a spot
    cone a `spot` light looking from p_light at the light's target, whose profile (1 in the
    beam, linear in angle to 0 at the cutoff, both in degrees) is jsmoke's cone(x). The
    target lies on the axis, where the profile is 1, so the intensity is the point light's."""
    angles = light.spot_angles()
    if angles is None:
        return {"type": "point", "position": [float(c) for c in p_light],
                "intensity": _rgb(intensity)}
    axis = np.asarray(light.target, np.float64) - np.asarray(p_light, np.float64)
    # the cone is round: `up` only fixes the frame's roll; any vector off the axis serves
    up = np.asarray(light.up, np.float64)
    if np.linalg.norm(np.cross(axis, up)) <= 1e-6 * np.linalg.norm(axis) * np.linalg.norm(up):
        up = np.eye(3)[int(np.argmin(np.abs(axis)))]
    to_world = mi.ScalarTransform4f().look_at(origin=[float(c) for c in p_light],
                                              target=[float(c) for c in light.target],
                                              up=up.tolist())
    return {"type": "spot", "to_world": to_world, "intensity": _rgb(intensity),
            "cutoff_angle": angles[0], "beam_width": angles[1]}


def _mitsuba_mesh(mi, mesh, part, index: int, medium):
    """One [[mesh]] as a Mitsuba mesh: unwelded corners with jsmoke's per-corner normals."""
    nf = part.stop - part.start
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": "diffuse",
                                  "reflectance": _rgb(mesh.albedo[part.start])})
    if medium is not None:
        props["exterior"] = medium
    m = mi.Mesh(part.settings.name or f"mesh{index}", 3 * nf, nf, props=props,
                has_vertex_normals=True)
    p = mi.traverse(m)
    p["vertex_positions"] = mi.Float(
        np.ascontiguousarray(mesh.triangles[part.start:part.stop], np.float32).ravel())
    p["vertex_normals"] = mi.Float(
        np.ascontiguousarray(mesh.normals[part.start:part.stop], np.float32).ravel())
    p["faces"] = mi.UInt32(np.arange(3 * nf, dtype=np.uint32))
    p.update()
    return m


# --- rendering ----------------------------------------------------------------------------------

@dataclass
class Reference:
    """target [F, H, W, 3] linear RGB (the mean of the batches), noise [F, H, W, 3] its
    per-pixel standard error (std over the batches / sqrt(batches)), and how it was made."""
    target: np.ndarray
    noise: np.ndarray
    meta: dict


def render(scene: Scene, frames: int = 1, spp: int = 256, seed: int = 0, batches: int = 8,
           view: int = 0, max_depth: int = MAX_DEPTH, progress=None) -> Reference:
    """Render each frame `batches` times with spp // batches samples and independent seeds;
    the target is their mean, the noise estimate their standard error (batches - 1 degrees
    of freedom per pixel and channel)."""
    from ._mesh import load_meshes
    from ._prepare import simulate_smoke
    if batches < 2:
        raise ReferenceError(f"batches must be >= 2 for a noise estimate, got {batches}")
    if spp < batches:
        raise ReferenceError(f"spp must be >= batches ({batches}), got {spp}")
    mi = mitsuba()
    per = spp // batches
    mesh = load_meshes(scene.meshes, scene.render.scao_mode, scene.path)
    smoke = simulate_smoke(scene, frames) if scene.smoke is not None else None
    targets, noises, seconds, notes, voxels = [], [], [], None, []
    for f in range(frames):
        ex = export(scene, f, view, max_depth, mesh=mesh, smoke=smoke)
        notes = ex.notes
        if ex.grid is not None:
            voxels.append([float(v) for v in ex.grid.voxel])
        t0 = time.perf_counter()
        mscene = mi.load_dict(ex.scene)
        imgs = []
        for b in range(batches):
            img = mi.render(mscene, spp=per, seed=int(seed) * batches * frames + f * batches + b)
            imgs.append(np.asarray(img, np.float64)[..., :3])
            if progress is not None:
                progress(f, b)
        seconds.append(time.perf_counter() - t0)
        stack = np.stack(imgs)
        targets.append(stack.mean(0))
        noises.append(stack.std(0, ddof=1) / math.sqrt(batches))
    target = np.stack(targets).astype(np.float32)
    noise = np.stack(noises).astype(np.float32)
    meta = {
        "renderer": f"mitsuba {mi.__version__} {VARIANT} volpath (max_depth {max_depth})",
        "scene": Path(scene.path).name, "frames": frames, "view": view, "width": scene.render.width,
        "height": scene.render.height, "spp": per * batches, "batches": batches,
        "seed": int(seed), "seconds": [round(s, 3) for s in seconds],
        "noise_rms": float(np.sqrt(np.mean(noise.astype(np.float64) ** 2))),
        "params": dict(scene.param_values()),
        "kernel_norm": KERNEL_NORM, "voxel": voxels, "notes": notes or [],
    }
    return Reference(target, noise, meta)
