"""Placed mesh geometry kept between runs, so that a second run neither imports trimesh
nor rebuilds its meshes.

What `_mesh.load_meshes` gets from trimesh for one `[[mesh]]` (the file read or the
primitive built, placed by scale, rotation and translation, inverted for a mirroring
scale, coincident vertices merged), and what it computes from that (the faces' adjacency,
SCAO's curvature), depends on that entry's geometry alone. Importing trimesh (with
scipy.spatial) is about half a second of a warm `jsmoke render`, building the meshes a few
tenths more. So the result (`ARRAYS`: merged vertices, faces, adjacency, SCAO's x) is
written once to `<compile cache>/jsmoke-meshes/<code>/<key>.npz` and read back from there;
`<code>` is a digest of jsmoke's source (the loading code), and the newest 3 such folders
are kept, as the stored executables' are (`_cache.versioned_folder`).

The key is a SHA-256 of everything else the result depends on: trimesh's and numpy's
versions, the entry's primitive and subdivisions, the bytes of its file (and its suffix,
which picks trimesh's reader; only formats that hold all their geometry, `SELF_CONTAINED`:
a .gltf may name buffers beside it) or of its arrays (dtype and shape with them), its scale,
rotation and translation, whether it has SCAO and the scene's `scao_mode`. The other mesh
keys (albedo, crease angle, materials) act after it. Where JAX's compilation cache is off
(`JSMOKE_CACHE_DIR=off`, `_cache.chosen_dir`) nothing is kept. A kept file that cannot be
read back (empty, truncated, another format) is deleted, and the mesh built again and
rewritten; only a mesh that loaded without error is kept, so every error of a malformed
mesh is raised as before (a mesh file that cannot be read gets no key, and its loader's
one-line error). A file replaced while one run reads it twice (for the key, then for
trimesh) can be kept under the older bytes' key: its next change rebuilds it.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
from pathlib import Path

import numpy as np

FOLDER = "jsmoke-meshes"

_stats = {"read": 0, "built": 0}


def stats() -> dict:
    """How many placed meshes this process read back and how many it built."""
    return dict(_stats)


def folder() -> Path | None:
    """The store's folder for this code (beside JAX's compilation cache), or None when that
    cache is off or cannot be written. Choosing it needs no JAX (`_cache.chosen_dir`)."""
    from . import _cache
    base = _cache.chosen_dir()
    return None if base is None else _cache.versioned_folder(Path(base) / FOLDER,
                                                             _cache.source_digest()[:16])


def _version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "-"


#: mesh files whose geometry is in the file alone (a .gltf may name buffers beside it,
#: which the key would not see: such meshes are built every run)
SELF_CONTAINED = (".obj", ".ply", ".stl", ".off", ".glb")


def key(settings, scao_mode: str) -> str | None:
    """The hex key of one MeshSettings' placed geometry (and its SCAO in `scao_mode`); None
    when nothing is kept (the store off; a file that cannot be read, which the loader
    reports in one line; a format whose geometry may lie in other files)."""
    if folder() is None:
        return None
    h = hashlib.sha256()
    for part in (_version("trimesh"), np.__version__,
                 repr(settings.primitive), repr(settings.subdivisions),
                 repr(bool(settings.scao)), repr(scao_mode),
                 repr(tuple(map(float, settings.scale))),
                 repr(tuple(map(float, settings.rotate_deg))),
                 repr(tuple(map(float, settings.translate)))):
        h.update(part.encode())
        h.update(b"\0")
    if settings.primitive is None and settings.arrays is not None:
        for a in (settings.arrays.vertices, settings.arrays.faces):
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    elif settings.primitive is None:
        path = Path(settings.path)
        if path.suffix.lower() not in SELF_CONTAINED:
            return None
        try:
            data = path.read_bytes()
        except OSError:
            return None       # missing or unreadable: the loader says so in one line
        h.update(path.suffix.lower().encode())
        h.update(data)
    return h.hexdigest()


#: what is kept of a mesh, with its dtype and shape per row (V vertices, F faces)
ARRAYS = {"vertices": (np.float64, 3), "faces": (np.int64, 3),
          "adjacency": (np.int32, 6), "scao_x": (np.float64, 3)}


def read(name: str | None) -> dict | None:
    """The arrays kept under `name` (ARRAYS: vertices (V, 3) float64, faces (F, 3) int64,
    adjacency (F, 6) int32, scao_x (F, 3) float64), or None."""
    where = folder()
    if name is None or where is None:
        return None
    path = where / f"{name}.npz"
    if not path.is_file():
        return None
    try:
        # the file opened here: np.load leaves its own handle open when a zip fails
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            out = {k: z[k] for k in ARRAYS}
        for k, (dtype, cols) in ARRAYS.items():
            a = out[k]
            if a.dtype != dtype or a.ndim != 2 or a.shape[1] != cols:
                raise ValueError(f"{k}: {a.dtype} {a.shape}")
        if len(out["adjacency"]) != len(out["faces"]) or \
                len(out["scao_x"]) != len(out["faces"]):
            raise ValueError("rows")
    except Exception:   # empty, truncated, another format (EOFError, BadZipFile, ...)
        path.unlink(missing_ok=True)
        return None     # built again and rewritten
    _stats["read"] += 1
    return out


def write(name: str | None, **arrays) -> None:
    """Keep a mesh that loaded (the ARRAYS, by name); a folder that cannot be written only
    costs the next run the build."""
    _stats["built"] += 1
    where = folder()
    if name is None or where is None:
        return
    from ._io import atomic_write  # here: a run that reads its meshes back writes none
    arrays = {k: np.asarray(arrays[k], dtype) for k, (dtype, _) in ARRAYS.items()}
    try:    # written whole and renamed: readers see the old file or the new
        atomic_write(where / f"{name}.npz", lambda tmp: np.savez(tmp, **arrays))
    except OSError:
        return
