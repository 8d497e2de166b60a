"""Scene files: TOML, read with the standard library, validated key by key; the same
tables from Python through `Scene.from_dict`.

A scene is static (hashable dataclasses of Python scalars and tuples, and `MeshArrays` for
a mesh given as arrays); the fitted parameters are a separate pytree (`jsmoke.Params`).
Every problem with a file or a dict is a `SceneError` whose message is one line naming the
file (or the dict's name) and the key.
"""

from __future__ import annotations

import hashlib
import math
import os
import tomllib
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ._params import PARAM_NAMES, value_problem

#: The bundled scenes and meshes: package data (`jsmoke.data`, the repository's data/), so
#: that they are there after a non-editable install too.
try:
    DATA_DIR = Path(str(resources.files("jsmoke.data")))
except ModuleNotFoundError:   # a source checkout put on sys.path without installing it
    DATA_DIR = Path(__file__).resolve().parent.parent / "data"
DEFAULT_SCENE = DATA_DIR / "scenes" / "default.toml"

PRIMITIVES = ("box", "sphere", "plane", "capsule", "cylinder", "torus")
FALLOFFS = ("none", "inverse_square")


class SceneError(ValueError):
    """A scene file (or an override) that cannot be used; the message is one line."""


# --- value kinds -----------------------------------------------------------------------

def _num(v, where, *, positive=False, nonneg=False, integer=False, at_most=None):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SceneError(f"{where}: expected a number, got {_show(v)}")
    if integer and not isinstance(v, int):
        raise SceneError(f"{where}: expected an integer, got {_show(v)}")
    if not math.isfinite(v):
        raise SceneError(f"{where}: must be finite, got {v}")
    if positive and not v > 0:
        raise SceneError(f"{where}: must be > 0, got {v}")
    if nonneg and not v >= 0:
        raise SceneError(f"{where}: must be >= 0, got {v}")
    if at_most is not None and not v <= at_most:
        raise SceneError(f"{where}: must be <= {at_most}, got {v}")
    return int(v) if integer else float(v)


def _vec(v, where, n, **kw):
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise SceneError(f"{where}: expected a list of {n} numbers, got {_show(v)}")
    return tuple(_num(x, where, **kw) for x in v)


def _show(v):
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


# Each key: (kind, default). kind is a callable (value, where) -> parsed value.
F = lambda **kw: (lambda v, w: _num(v, w, **kw))
Int = lambda **kw: (lambda v, w: _num(v, w, integer=True, **kw))
V3 = lambda **kw: (lambda v, w: _vec(v, w, 3, **kw))
I2 = lambda **kw: (lambda v, w: _vec(v, w, 2, integer=True, **kw))


def B(v, w):
    if not isinstance(v, bool):
        raise SceneError(f"{w}: expected true or false, got {_show(v)}")
    return v


def S(*choices):
    def parse(v, w):
        if not isinstance(v, str):
            raise SceneError(f"{w}: expected a string, got {_show(v)}")
        if choices and v not in choices:
            raise SceneError(f"{w}: expected one of {', '.join(choices)}; got {v!r}")
        return v
    parse.choices = choices     # what the README's scene table must name (a test checks)
    return parse


@dataclass(frozen=True)
class RenderSettings:
    width: int = 256
    height: int = 256
    background: tuple = (0.02, 0.02, 0.03)
    splat_bound: int | str = "auto"   # "auto": from the particles' largest footprint
    shadow_mode: str = "pixel"   # pixel (at w) | center (at c) | blend (at w_beta, MODEL.md 4)
    shadow_blend: float = 0.5    # beta of shadow_mode = blend; ignored by the other modes
    soft_weight: str = "centred"  # centred (the thesis's sigmoid) | one_sided (MODEL.md 8.5)
    scao_mode: str = "flat"
    frames: int = 1
    dt: float = 1.0 / 30.0
    warmup_steps: int = 0
    seed: int = 0
    steps_per_frame: int = 1
    fragment_cache_mb: float | str = "auto"
    exposure: float = 0.0        # stops: written images are scaled by 2**exposure
    tonemap: str = "clip"        # clip | reinhard | aces, for written 8-bit images only


@dataclass(frozen=True)
class CameraSettings:
    eye: tuple = (0.0, 1.5, 6.0)
    target: tuple = (0.0, 1.0, 0.0)
    up: tuple = (0.0, 1.0, 0.0)
    fov_deg: float = 45.0
    near: float = 0.1
    far: float = 50.0


@dataclass(frozen=True)
class Orbit:
    center: tuple = (0.0, 0.0, 0.0)
    radius: float = 3.0
    height: float = 3.0
    angular_speed: float = 0.5


@dataclass(frozen=True)
class LightSettings:
    position: tuple = (3.0, 4.0, 3.0)
    target: tuple = (0.0, 0.5, 0.0)
    up: tuple = (0.0, 1.0, 0.0)
    intensity: tuple = (1.0, 1.0, 1.0)
    fov_deg: float = 60.0
    near: float = 0.5
    far: float = 30.0
    shadow_map_size: int = 256
    bias: float = 0.08   # scene units; smaller biases leave acne on slanted floors (README)
    orbit: Orbit | None = None
    falloff: str = "none"   # none (the thesis: constant I_L) | inverse_square (MODEL.md 8.2)
    # a spot cone (MODEL.md 8.2), degrees from the axis position -> target: dark beyond the
    # cutoff, full inside the beam, linear in angle between; None: no cone (the thesis)
    spot_cutoff_deg: float | None = None
    spot_beam_deg: float | None = None   # None: 0.75 * spot_cutoff_deg (Mitsuba's default)

    @property
    def forms_factor(self) -> bool:
        """Whether the lit term carries a geometric factor F (MODEL.md 8.2): inverse-square
        falloff, a spot cone, or both. Every back end decides "F on" by this alone."""
        return self.falloff != "none" or self.spot_cutoff_deg is not None

    def spot_angles(self) -> tuple | None:
        """(cutoff, beam) of the spot cone in degrees, the beam defaulted as Mitsuba's spot
        defaults it (3/4 of the cutoff); None without a cone."""
        if self.spot_cutoff_deg is None:
            return None
        beam = self.spot_beam_deg if self.spot_beam_deg is not None \
            else 0.75 * self.spot_cutoff_deg
        return (float(self.spot_cutoff_deg), float(beam))


@dataclass(frozen=True, eq=False)
class MeshArrays:
    """A triangle mesh given as arrays rather than a file: vertices [V, 3] (float64, the
    mesh's own units before `scale`/`rotate_deg`/`translate`) and faces [F, 3] (int64
    vertex indices, CCW seen from outside), held as bytes so that the scene stays static
    and hashable. Equal and hashed by content (a SHA-256 of both arrays). Build it with
    `MeshArrays.make`, which checks the arrays."""
    vertex_bytes: bytes
    face_bytes: bytes
    num_vertices: int
    num_faces: int
    digest: str = field(init=False)

    def __post_init__(self):
        if (len(self.vertex_bytes) != 24 * self.num_vertices
                or len(self.face_bytes) != 24 * self.num_faces):
            raise ValueError("MeshArrays: byte lengths do not match the vertex / face counts")
        h = hashlib.sha256(f"{self.num_vertices},{self.num_faces};".encode())
        h.update(self.vertex_bytes)
        h.update(self.face_bytes)
        object.__setattr__(self, "digest", h.hexdigest())

    @classmethod
    def make(cls, vertices, faces, where: str = "mesh") -> MeshArrays:
        """From array-likes (numpy, lists, anything `np.asarray` takes). Raises a one-line
        SceneError naming `where` for what a mesh file would be refused for (not a
        triangle mesh, no faces, non-finite vertices) and for indices out of range."""
        v = _as_array(vertices, f"{where}.vertices", "a [V, 3] array of numbers")
        f = _as_array(faces, f"{where}.faces", "an [F, 3] array of vertex indices")
        if f.size == 0:
            raise SceneError(f"{where}.faces: not a triangle mesh: no faces")
        if v.size == 0:
            raise SceneError(f"{where}.vertices: not a triangle mesh: no vertices")
        if v.dtype.kind not in "iuf":
            raise SceneError(f"{where}.vertices: expected numbers, got dtype {v.dtype}")
        if v.ndim != 2 or v.shape[1] != 3:
            raise SceneError(f"{where}.vertices: expected a [V, 3] array, got shape "
                             f"{tuple(v.shape)}")
        if f.dtype.kind not in "iu":
            raise SceneError(f"{where}.faces: expected integer vertex indices, got dtype "
                             f"{f.dtype}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise SceneError(f"{where}.faces: not a triangle mesh: expected [F, 3] vertex "
                             f"indices, got shape {tuple(f.shape)}")
        v = np.ascontiguousarray(v, np.float64)
        # the message a mesh file with NaN vertices gets (see _mesh.load_meshes)
        if not np.all(np.isfinite(v)):
            raise SceneError(f"{where}.vertices: mesh has non-finite vertices")
        lo, hi = int(f.min()), int(f.max())
        if lo < 0 or hi >= len(v):
            bad = lo if lo < 0 else hi
            raise SceneError(f"{where}.faces: vertex index {bad} out of range for "
                             f"{len(v)} vertices")
        f = np.ascontiguousarray(f, np.int64)
        return cls(v.tobytes(), f.tobytes(), len(v), len(f))

    @property
    def vertices(self) -> np.ndarray:
        """[V, 3] float64, read-only."""
        return np.frombuffer(self.vertex_bytes, np.float64).reshape(self.num_vertices, 3)

    @property
    def faces(self) -> np.ndarray:
        """[F, 3] int64, read-only."""
        return np.frombuffer(self.face_bytes, np.int64).reshape(self.num_faces, 3)

    def __eq__(self, other):
        if not isinstance(other, MeshArrays):
            return NotImplemented
        return (self.digest == other.digest and self.vertex_bytes == other.vertex_bytes
                and self.face_bytes == other.face_bytes)

    def __hash__(self):
        return hash(self.digest)

    def __repr__(self):
        return (f"MeshArrays({self.num_vertices} vertices, {self.num_faces} faces, "
                f"sha256 {self.digest[:12]})")


def _table(obj) -> dict:
    """A settings dataclass as its scene-file table (None fields left out: their default)."""
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if v is None:
            continue
        if isinstance(v, MeshArrays):
            out["vertices"], out["faces"] = v.vertices.copy(), v.faces.copy()
        elif isinstance(v, Orbit):
            out[f.name] = _table(v)
        else:
            out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def _plain(v):
    """A from_dict input in a file's types: numpy scalars and arrays, tuples and paths as
    the numbers, lists and strings TOML gives. A mesh's geometry is left as it is (numpy
    checks it whole, and a list of a million vertices is not worth making)."""
    if isinstance(v, dict):
        return {k: (x if k in _GEOMETRY else _plain(x)) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, os.PathLike):
        return os.fspath(v)
    return v


def _as_array(v, where, what):
    try:
        return np.asarray(v)
    except (ValueError, TypeError):   # ragged lists, objects numpy cannot take
        raise SceneError(f"{where}: expected {what}, got {_show(v)}") from None


def _trimesh_arrays(v, where):
    import trimesh  # only a scene that passes one needs it here

    if not isinstance(v, trimesh.Trimesh):
        hint = (" (concatenate it: trimesh.util.concatenate(scene.dump()))"
                if isinstance(v, trimesh.Scene) else "")
        raise SceneError(f"{where}: expected a trimesh.Trimesh, got "
                         f"{type(v).__name__}{hint}")
    return MeshArrays.make(v.vertices, v.faces, where)


@dataclass(frozen=True)
class MeshSettings:
    path: str | None = None          # resolved, absolute
    primitive: str | None = None
    arrays: MeshArrays | None = None  # `vertices` + `faces`, or `trimesh`
    scale: tuple = (1.0, 1.0, 1.0)
    translate: tuple = (0.0, 0.0, 0.0)
    rotate_deg: tuple = (0.0, 0.0, 0.0)
    albedo: tuple = (0.7, 0.7, 0.7)
    specular: float = 0.0
    shininess: float = 32.0
    scao: bool = True
    rim: tuple | None = None
    subdivisions: int = 3
    crease_deg: float = 30.0
    casts_shadow: bool = True
    name: str = ""


@dataclass(frozen=True)
class SmokeSettings:
    grid: tuple = (4, 4)
    spacing: float = 0.1
    center: tuple = (0.0, 0.0, 0.0)
    per_slot: int = 64
    lifetime: float = 3.0
    rise_speed: float = 0.6
    buoyancy: float = 0.2
    drag: float = 0.5
    jitter: float = 0.25
    spawn_jitter: float = 0.05
    radius: float = 0.08
    growth: float = 0.12
    fade_in: float = 0.3
    fade_out: float = 1.0
    albedo: tuple = (0.8, 0.8, 0.82)
    soft_fade_distance: float = 0.3
    blend: str = "additive"      # additive (thesis) | over (absorbing, MODEL.md 8.1) | wboit (8.6)
    shadows: str = "none"        # none | opacity (the smoke shadows itself, MODEL.md 8.4)
    opacity_layers: int = 8      # K, 1..32
    opacity_map_size: int = 128  # texels, square
    opacity_maps: str = "uniform"  # uniform (Kim & Neumann) | deep (Yuksel & Keyser, MODEL.md 8.4)
    # the surfaces' light scattered by the smoke (MODEL.md 8.7): the width of its blur, a
    # fraction of the image's height; 0 (off) draws nothing of it
    bounce: float = 0.0

    @property
    def count(self) -> int:
        return self.grid[0] * self.grid[1] * self.per_slot


@dataclass(frozen=True)
class ParamSettings:
    density: float = 0.08
    softness: float = 0.05
    smoke_ambient: float = 0.25
    scao_ambient: float = 0.3
    scao_gain: float = 2.0
    scao_ridge: float = 0.5
    lit_gain: float = 1.0
    bounce_gain: float = 0.3


@dataclass(frozen=True)
class Scene:
    path: str
    render: RenderSettings = field(default_factory=RenderSettings)
    camera: CameraSettings = field(default_factory=CameraSettings)
    light: LightSettings = field(default_factory=LightSettings)
    meshes: tuple = ()
    smoke: SmokeSettings | None = field(default_factory=SmokeSettings)
    params: ParamSettings = field(default_factory=ParamSettings)
    init: tuple = ()                  # (name, value) pairs: a fit's start, if the scene gives one
    views: tuple = ()                 # extra CameraSettings for multi-view

    @property
    def cameras(self) -> tuple:
        return (self.camera,) + self.views

    def color(self):
        """How written 8-bit images encode the frame (`_color.ColorSettings`): the render's
        exposure and tone map, sRGB-encoded. Raw (.npy) and EXR output stay linear."""
        from ._color import ColorSettings
        return ColorSettings(exposure=self.render.exposure, tonemap=self.render.tonemap)

    def param_values(self) -> dict[str, float]:
        """The scene's `[params]` as {name: value} over PARAM_NAMES."""
        return {k: float(getattr(self.params, k)) for k in PARAM_NAMES}

    @classmethod
    def from_dict(cls, data: dict, base: str | os.PathLike | None = None,
                  name: str = "<dict>") -> Scene:
        """A scene from a dict with a scene file's sections: `render`, `camera`, `light`,
        `params`, `init` (dicts), `mesh`, `view` (lists of dicts), `smoke` (a dict, or
        False for none). The same keys, defaults and checks as a TOML file; errors are the
        same one-line SceneErrors, naming `name` (the scene's `path`) and the key.

        `base` resolves relative mesh paths (default: the current folder). Beyond a file's
        values, numpy scalars and arrays, tuples and `os.PathLike` paths are taken where
        numbers, lists and strings go.

        A `mesh` entry's geometry is exactly one of `path` (a file trimesh reads),
        `primitive`, `vertices` ([V, 3] numbers) with `faces` ([F, 3] vertex indices, CCW
        seen from outside), or `trimesh` (a `trimesh.Trimesh`); the other keys (`scale`,
        `rotate_deg`, `translate`, `albedo`, ...) apply to all. Arrays are copied into the
        scene (`MeshArrays`), which stays hashable, and are loaded exactly as a file's
        vertices and faces are. `vertices` + `faces` work in a TOML file too, as inline
        lists, for small meshes; `trimesh` does not (a file holds no such object)."""
        if not isinstance(data, dict):
            raise SceneError(f"{name}: expected a dict of sections, got {_show(data)}")
        base = Path(base) if base is not None else Path.cwd()
        return parse_scene(_plain(data), name, base=base)

    def to_dict(self) -> dict:
        """The scene as `from_dict` takes it, every key given: `Scene.from_dict(s.to_dict(),
        name=s.path) == s`. Mesh paths are absolute; array meshes come back as `vertices`
        and `faces` (numpy arrays)."""
        out = {k: _table(getattr(self, k)) for k in ("render", "camera", "light", "params")}
        out["mesh"] = [_table(m) for m in self.meshes]
        out["smoke"] = _table(self.smoke) if self.smoke is not None else False
        if self.init:
            out["init"] = dict(self.init)
        if self.views:
            out["view"] = [_table(v) for v in self.views]
        return out


_KINDS: dict[type, dict[str, Any]] = {
    RenderSettings: dict(
        width=Int(positive=True), height=Int(positive=True), background=V3(nonneg=True),
        splat_bound=lambda v, w: v if v == "auto" else _num(v, w, positive=True, integer=True),
        shadow_mode=S("pixel", "center", "blend"), shadow_blend=F(nonneg=True, at_most=1.0),
        soft_weight=S("centred", "one_sided"),
        scao_mode=S("flat", "smooth"), frames=Int(positive=True), dt=F(positive=True),
        warmup_steps=Int(nonneg=True), seed=Int(nonneg=True), steps_per_frame=Int(positive=True),
        fragment_cache_mb=lambda v, w: v if v == "auto" else _num(v, w, nonneg=True),
        exposure=F(), tonemap=S("clip", "reinhard", "aces")),
    CameraSettings: dict(eye=V3(), target=V3(), up=V3(), fov_deg=F(positive=True),
                         near=F(positive=True), far=F(positive=True)),
    Orbit: dict(center=V3(), radius=F(nonneg=True), height=F(), angular_speed=F()),
    LightSettings: dict(
        position=V3(), target=V3(), up=V3(), intensity=V3(nonneg=True), fov_deg=F(positive=True),
        near=F(positive=True), far=F(positive=True), shadow_map_size=Int(positive=True),
        bias=F(nonneg=True), orbit=None, falloff=S(*FALLOFFS),
        # their ranges together with each other in _validate
        spot_cutoff_deg=F(positive=True), spot_beam_deg=F(positive=True)),
    MeshSettings: dict(
        # vertices, faces, trimesh: checked together in _section (they become `arrays`)
        path=S(), primitive=S(*PRIMITIVES), vertices=None, faces=None, trimesh=None,
        scale=None, translate=V3(), rotate_deg=V3(),
        albedo=V3(nonneg=True), specular=F(nonneg=True), shininess=F(positive=True), scao=B,
        rim=V3(nonneg=True), subdivisions=Int(nonneg=True), crease_deg=F(nonneg=True),
        casts_shadow=B, name=S()),
    SmokeSettings: dict(
        grid=I2(positive=True), spacing=F(nonneg=True), center=V3(), per_slot=Int(positive=True),
        lifetime=F(positive=True), rise_speed=F(), buoyancy=F(), drag=F(nonneg=True),
        jitter=F(nonneg=True), spawn_jitter=F(nonneg=True), radius=F(positive=True),
        growth=F(), fade_in=F(positive=True), fade_out=F(positive=True), albedo=V3(nonneg=True),
        soft_fade_distance=F(positive=True), blend=S("additive", "over", "wboit"),
        shadows=S("none", "opacity"), opacity_layers=Int(positive=True, at_most=32),
        opacity_map_size=Int(positive=True), opacity_maps=S("uniform", "deep"),
        bounce=F(nonneg=True, at_most=1.0)),
    # the parameters' own rule (_params.value_problem), so that a value the fit or Params
    # would refuse is refused here, with the file and key, before anything is prepared
    ParamSettings: {k: (lambda name: lambda v, w: _param(name, v, w))(k) for k in PARAM_NAMES},
}


def _param(name, v, where):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SceneError(f"{where}: expected a number, got {_show(v)}")
    problem = value_problem(name, v)
    if problem is not None:
        raise SceneError(f"{where}: {problem}")
    return float(v)


def _scale(v, w):
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        s = _num(v, w, positive=True)
        return (s, s, s)
    return _vec(v, w, 3, positive=True)


def _section(cls, table, where):
    if not isinstance(table, dict):
        raise SceneError(f"{where}: expected a table, got {_show(table)}")
    kinds = _KINDS[cls]
    out = {}
    for key, value in table.items():
        w = f"{where}.{key}"
        if key not in kinds:
            raise SceneError(f"{w}: unknown key (known: {', '.join(kinds)})")
        if cls is LightSettings and key == "orbit":
            out[key] = _section(Orbit, value, w)
        elif cls is MeshSettings and key == "scale":
            out[key] = _scale(value, w)
        elif cls is MeshSettings and key in _GEOMETRY:
            pass  # below, once all keys are known
        else:
            out[key] = kinds[key](value, w)
    if cls is MeshSettings:
        given = [k for k in _SOURCES if k in table]
        if "faces" in table and "vertices" not in table and given:
            given.append("faces")   # e.g. path + faces: a conflict, not a missing key
        if len(given) > 1:
            raise SceneError(f"{where}: give exactly one of path or primitive or vertices + "
                             f"faces or trimesh; got {' and '.join(given)}")
        if "vertices" in table or "faces" in table:
            missing = "faces" if "vertices" in table else "vertices"
            if missing not in table:
                raise SceneError(f"{where}.{missing}: missing (vertices and faces go together)")
            out["arrays"] = MeshArrays.make(table["vertices"], table["faces"], where)
        elif "trimesh" in table:
            out["arrays"] = _trimesh_arrays(table["trimesh"], f"{where}.trimesh")
    return cls(**out)


# the keys that give a [[mesh]]'s geometry (one source each), and those that become `arrays`
_SOURCES = ("path", "primitive", "vertices", "trimesh")
_GEOMETRY = ("vertices", "faces", "trimesh")


def _check(cond, msg):
    if not cond:
        raise SceneError(msg)


def parse_scene(data: dict, path: str | Path = "<scene>", base: Path | None = None) -> Scene:
    """Validate a parsed TOML document into a Scene. `base` resolves mesh paths."""
    path = str(path)
    base = Path(base) if base is not None else Path(path).resolve().parent
    known = ("render", "camera", "light", "mesh", "smoke", "params", "init", "view")
    for key in data:
        if key not in known:
            raise SceneError(f"{path}: [{key}]: unknown section (known: {', '.join(known)})")
    kw: dict[str, Any] = {}
    if isinstance(data.get("light"), list):
        raise SceneError(f"{path}: light: one light is supported: a [light] table, not "
                         f"{len(data['light'])} [[light]] entries")
    for key, cls in (("render", RenderSettings), ("camera", CameraSettings),
                     ("light", LightSettings), ("params", ParamSettings)):
        if key in data:
            kw[key] = _section(cls, data[key], f"{path}: {key}")
    if "smoke" in data:
        s = data["smoke"]
        if s is False:
            kw["smoke"] = None
        else:
            kw["smoke"] = _section(SmokeSettings, s, f"{path}: smoke")
    meshes = data.get("mesh", [])
    _check(isinstance(meshes, list), f"{path}: mesh: expected [[mesh]] tables")
    ms = []
    for i, m in enumerate(meshes):
        w = f"{path}: mesh[{i}]"
        ms_i = _section(MeshSettings, m, w)
        _check(ms_i.path is not None or ms_i.primitive is not None or ms_i.arrays is not None,
               f"{w}: give exactly one of path or primitive or vertices + faces or trimesh")
        if ms_i.path is not None:
            p = (base / ms_i.path).resolve()
            _check(p.is_file(), f"{w}.path: mesh file not found: {p}")
            ms_i = replace(ms_i, path=str(p))
        if not ms_i.name:
            ms_i = replace(ms_i, name=ms_i.primitive or (Path(ms_i.path).stem if ms_i.path
                                                         else f"mesh{i}"))
        ms.append(ms_i)
    kw["meshes"] = tuple(ms)
    if "init" in data:
        init = data["init"]
        _check(isinstance(init, dict), f"{path}: init: expected a table")
        pairs = []
        for k, v in init.items():
            _check(k in PARAM_NAMES, f"{path}: init.{k}: unknown parameter "
                   f"(known: {', '.join(PARAM_NAMES)})")
            pairs.append((k, _param(k, v, f"{path}: init.{k}")))
        kw["init"] = tuple(pairs)
    if "view" in data:
        views = data["view"]
        _check(isinstance(views, list), f"{path}: view: expected [[view]] tables")
        kw["views"] = tuple(_section(CameraSettings, v, f"{path}: view[{i}]")
                            for i, v in enumerate(views))
    scene = Scene(path=path, **kw)
    _validate(scene)
    return scene


def _validate(scene: Scene):
    p = scene.path
    for i, cam in enumerate(scene.cameras):
        w = f"{p}: camera" if i == 0 else f"{p}: view[{i - 1}]"
        _check(cam.far > cam.near, f"{w}.far: must exceed near ({cam.near})")
        _check(cam.fov_deg < 179.0, f"{w}.fov_deg: must be < 179")
        _check(_norm(_sub(cam.target, cam.eye)) > 0, f"{w}.target: equals eye")
        _check(_norm(_cross(_sub(cam.target, cam.eye), cam.up)) > 1e-9,
               f"{w}.up: parallel to the viewing direction")
    li = scene.light
    _check(li.far > li.near, f"{p}: light.far: must exceed near ({li.near})")
    _check(li.fov_deg < 179.0, f"{p}: light.fov_deg: must be < 179")
    if li.spot_cutoff_deg is not None:
        # Mitsuba's spot takes any cutoff short of the whole sphere
        _check(li.spot_cutoff_deg < 180.0,
               f"{p}: light.spot_cutoff_deg: must be < 180, got {li.spot_cutoff_deg}")
        _check(li.spot_beam_deg is None or li.spot_beam_deg <= li.spot_cutoff_deg,
               f"{p}: light.spot_beam_deg: must be <= spot_cutoff_deg "
               f"({li.spot_cutoff_deg}), got {li.spot_beam_deg}")
        # the cone's axis is target - position (an orbit moves the position, not checked)
        _check(li.orbit is not None or _norm(_sub(li.target, li.position)) > 0,
               f"{p}: light.target: equals position (the spot cone has no axis)")
    else:
        _check(li.spot_beam_deg is None,
               f"{p}: light.spot_beam_deg: needs spot_cutoff_deg (the cone's cutoff angle)")
    r = scene.render
    _check(r.width * r.height <= 8192 * 8192, f"{p}: render.width: image too large")
    if scene.smoke is not None:
        lt = scene.smoke.lifetime / r.dt
        _check(round(lt) >= 1, f"{p}: smoke.lifetime: shorter than one step of dt={r.dt}")
        # the surfaces' light scattered by the smoke is seen at the smoke's opacity 1 - T,
        # which the additive and wboit blends do not form as such (MODEL.md 8.7)
        _check(scene.smoke.bounce == 0 or scene.smoke.blend == "over",
               f"{p}: smoke.bounce: needs smoke.blend = \"over\", got \"{scene.smoke.blend}\"")
    _check(scene.smoke is not None or scene.meshes, f"{p}: scene has neither smoke nor mesh")


def _sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _norm(a):
    return math.sqrt(sum(x * x for x in a))


def load_scene(path: str | Path | None = None, overrides: list[str] | tuple = ()) -> Scene:
    """Read a TOML scene (the bundled default when `path` is None) and apply `--set`
    style overrides `section.key=value` (value in TOML syntax, e.g. `render.width=128`,
    `light.intensity=[1,1,1]`, `render.shadow_mode="center"`; a bare word is a string)."""
    path = Path(path) if path is not None else DEFAULT_SCENE
    if not path.is_file():
        raise SceneError(f"{path}: scene file not found")
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: malformed TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(f"{path}: cannot read: {e}") from None
    for ov in overrides:
        apply_override(data, ov, path)
    return parse_scene(data, path)


def read_params_file(path: str | Path) -> dict[str, float]:
    """The `[params]` table of a TOML file (what `jsmoke fit --save-params` writes; any
    scene file works too), checked by the parameters' rule: {name: value}."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: parameter file not found")
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: malformed TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(f"{path}: cannot read: {e}") from None
    if "params" not in data:
        raise SceneError(f"{path}: no [params] table")
    table = _section(ParamSettings, data["params"], f"{path}: params")
    return {k: getattr(table, k) for k in data["params"]}


def with_params(scene: Scene, values: dict) -> Scene:
    """The scene with `[params]` replaced, key by key, by `values` (already checked)."""
    return replace(scene, params=replace(scene.params, **values))


def params_toml(values: dict) -> str:
    """A `[params]` table for `read_params_file` (floats written exactly: repr round-trips)."""
    lines = ["[params]"] + [f"{k} = {float(v)!r}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def apply_override(data: dict, override: str, path="<scene>"):
    """Apply one `section.key=value` override to a parsed TOML dict, in place."""
    if "=" not in override:
        raise SceneError(f"--set {override}: expected section.key=value")
    lhs, rhs = override.split("=", 1)
    keys = lhs.strip().split(".")
    if len(keys) < 2 or not all(keys):
        raise SceneError(f"--set {override}: expected section.key=value")
    try:
        value = tomllib.loads(f"v = {rhs.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = rhs.strip()  # a bare word, e.g. shadow_mode=center
    if isinstance(value, float) and not math.isfinite(value):
        raise SceneError(f"--set {override}: value must be finite")
    node = data
    for k in keys[:-1]:
        # `mesh.0.albedo` addresses the first [[mesh]]
        if isinstance(node, list):
            try:
                node = node[int(k)]
            except (ValueError, IndexError):
                raise SceneError(f"--set {override}: no entry {k!r} in {path}") from None
        else:
            node = node.setdefault(k, {})
        if not isinstance(node, (dict, list)):
            raise SceneError(f"--set {override}: {k} is not a table")
    if isinstance(node, list):
        raise SceneError(f"--set {override}: address a [[table]] entry by index, e.g. mesh.0.key")
    node[keys[-1]] = value
