"""Scenes from Python: `Scene.from_dict` against the same content as a TOML file, meshes
given as arrays or a `trimesh.Trimesh` against the same geometry in a file, their one-line
errors, and the scene staying static and hashable with an array mesh inside."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

import jsmoke
from jsmoke import (
    MeshArrays,
    Params,
    Scene,
    SceneError,
    load_meshes,
    load_scene,
    prepare,
    render_stack_jit,
)

# a tiny scene, but every pass built: floor + meshes, shadow map, smoke, two cameras
SMOKE = {"grid": [2, 2], "per_slot": 4, "center": [0.0, 0.0, 0.0], "radius": 0.1}
SMALL = {"width": 32, "height": 32, "warmup_steps": 3, "seed": 1}
TRI = {"vertices": [[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0.25]], "faces": [[0, 1, 2]]}


def toml_text(d: dict) -> str:
    """A from_dict input written as a scene file (the few types scenes use)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)         # a TOML basic string is a JSON string here
        if isinstance(v, (int, float)):
            return repr(v)               # floats round-trip exactly
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"
        raise TypeError(type(v))
    top = [f"{k} = {val(v)}" for k, v in d.items() if not isinstance(v, (dict, list))]
    body = []
    for k, v in d.items():
        if isinstance(v, dict):
            body += [f"[{k}]"] + [f"{kk} = {val(x)}" for kk, x in v.items()]
        elif isinstance(v, list):
            for entry in v:
                body += [f"[[{k}]]"] + [f"{kk} = {val(x)}" for kk, x in entry.items()]
    return "\n".join(top + body) + "\n"


def scene_dict() -> dict:
    return {
        "render": dict(SMALL, background=[0.1, 0.1, 0.2]),
        "camera": {"eye": [0.0, 1.2, 4.0], "target": [0.0, 0.5, 0.0], "fov_deg": 40.0},
        "light": {"position": [2.0, 4.0, 2.0], "shadow_map_size": 32, "bias": 0.03},
        "mesh": [
            {"primitive": "plane", "scale": 4.0, "subdivisions": 1, "name": "floor"},
            {"path": "tri.obj", "translate": [0.4, 0.3, 0.0], "albedo": [0.8, 0.3, 0.2]},
            dict(TRI, rotate_deg=[0.0, 30.0, 0.0], scale=[1.0, 2.0, 1.0], rim=[0.1, 0.1, 0.1]),
        ],
        "smoke": SMOKE,
        "params": {"density": 0.1, "scao_gain": 1.5},
        "init": {"density": 0.2},
        "view": [{"eye": [3.0, 1.0, 3.0]}],
    }


def as_numpy(d: dict) -> dict:
    """The same content in the types a Python caller has at hand: numpy arrays and
    scalars, tuples, a Path."""
    d = json.loads(json.dumps(d))
    d["camera"]["eye"] = np.array(d["camera"]["eye"])
    d["camera"]["fov_deg"] = np.float64(d["camera"]["fov_deg"])
    d["render"]["width"] = np.int64(d["render"]["width"])
    d["light"]["position"] = tuple(d["light"]["position"])
    d["mesh"][1]["path"] = Path(d["mesh"][1]["path"])
    d["mesh"][2]["vertices"] = np.array(d["mesh"][2]["vertices"], np.float32)
    d["mesh"][2]["faces"] = np.array(d["mesh"][2]["faces"], np.uint8)
    d["mesh"] = tuple(d["mesh"])
    return d


def write_tri_obj(folder: Path):
    (folder / "tri.obj").write_text("v 0 0 0\nv 0.5 0 0\nv 0 0.5 0\nf 1 2 3\n")


def frames(scene: Scene) -> np.ndarray:
    prep = prepare(scene)
    return np.asarray(render_stack_jit(Params.from_scene(scene), prep.frames, prep.cfg))


# --- from_dict is a scene file without the file ------------------------------------------------

def test_from_dict_equals_the_toml_file(tmp_path):
    write_tri_obj(tmp_path)
    d = scene_dict()
    p = tmp_path / "s.toml"
    p.write_text(toml_text(d))
    from_file = load_scene(p)
    from_dict = Scene.from_dict(d, base=tmp_path, name=str(p))
    from_numpy = Scene.from_dict(as_numpy(d), base=tmp_path, name=str(p))
    assert from_dict == from_file and from_numpy == from_file
    assert hash(from_dict) == hash(from_file) == hash(from_numpy)
    assert from_file.meshes[2].arrays is not None      # inline vertices in TOML work too
    assert [m.name for m in from_file.meshes] == ["floor", "tri", "mesh2"]
    a, b = frames(from_file), frames(from_numpy)
    assert a.shape == (2, 32, 32, 3) and np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, b)


def test_from_dict_resolves_paths_from_the_current_folder(tmp_path, monkeypatch):
    write_tri_obj(tmp_path)
    monkeypatch.chdir(tmp_path)
    s = Scene.from_dict({"mesh": [{"path": "tri.obj"}]})
    assert s.path == "<dict>" and s.meshes[0].path == str((tmp_path / "tri.obj").resolve())
    # a dict is not changed by being read
    d = {"mesh": [{"path": "tri.obj", "scale": 2}]}
    Scene.from_dict(d)
    assert d == {"mesh": [{"path": "tri.obj", "scale": 2}]}


@pytest.mark.parametrize("scene", ["default", "arrays"])
def test_to_dict_round_trips(tmp_path, scene):
    if scene == "default":
        s = load_scene()
    else:
        write_tri_obj(tmp_path)
        s = Scene.from_dict(scene_dict(), base=tmp_path)
    assert Scene.from_dict(s.to_dict(), name=s.path) == s


# --- errors: one line, naming the dict and the key ---------------------------------------------

GOOD_V = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
NAN_MESH = trimesh.Trimesh([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [0.0, 1.0, 0.0]], [[0, 1, 2]],
                           process=False)

ERRORS = [
    ({"render": {"widht": 64}}, "render.widht: unknown key"),
    ({"lights": {}}, "[lights]: unknown section"),
    ({"render": {"width": "64"}}, "render.width: expected a number"),
    ({"camera": {"eye": np.array([1.0, 2.0])}}, "camera.eye: expected a list of 3 numbers"),
    ({"smoke": True}, "smoke: expected a table"),
    ({"mesh": {"primitive": "box"}}, "mesh: expected [[mesh]] tables"),
    ({"mesh": [{"verts": GOOD_V}]}, "mesh[0].verts: unknown key"),
    ({"mesh": [{"path": "a.obj", "vertices": GOOD_V, "faces": [[0, 1, 2]]}]},
     "mesh[0]: give exactly one of path or primitive or vertices + faces or trimesh; "
     "got path and vertices"),
    ({"mesh": [{"primitive": "box", "faces": [[0, 1, 2]]}]}, "got primitive and faces"),
    ({"mesh": [{"trimesh": NAN_MESH, "vertices": GOOD_V, "faces": [[0, 1, 2]]}]},
     "got vertices and trimesh"),
    ({"mesh": [{"vertices": GOOD_V}]}, "mesh[0].faces: missing"),
    ({"mesh": [{"faces": [[0, 1, 2]]}]}, "mesh[0].vertices: missing"),
    ({"mesh": [{"vertices": GOOD_V + [[1.0, 1.0, 0.0]], "faces": [[0, 1, 3, 2]]}]},
     "mesh[0].faces: not a triangle mesh: expected [F, 3] vertex indices, got shape (1, 4)"),
    ({"mesh": [{"vertices": GOOD_V, "faces": [0, 1, 2]}]},
     "mesh[0].faces: not a triangle mesh: expected [F, 3]"),
    ({"mesh": [{"vertices": GOOD_V, "faces": []}]}, "mesh[0].faces: not a triangle mesh: no faces"),
    ({"mesh": [{"vertices": GOOD_V, "faces": np.zeros((0, 3), int)}]},
     "mesh[0].faces: not a triangle mesh: no faces"),
    ({"mesh": [{"vertices": [[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [0.0, 1.0, 0.0]],
                "faces": [[0, 1, 2]]}]}, "mesh[0].vertices: mesh has non-finite vertices"),
    ({"mesh": [{"vertices": np.full((3, 3), np.inf), "faces": [[0, 1, 2]]}]},
     "mesh[0].vertices: mesh has non-finite vertices"),
    ({"mesh": [{"vertices": GOOD_V, "faces": [[0, 1, 3]]}]},
     "mesh[0].faces: vertex index 3 out of range for 3 vertices"),
    ({"mesh": [{"vertices": GOOD_V, "faces": [[0, -1, 2]]}]}, "vertex index -1 out of range"),
    ({"mesh": [{"vertices": GOOD_V, "faces": [[0.0, 1.0, 2.0]]}]},
     "mesh[0].faces: expected integer vertex indices, got dtype float64"),
    ({"mesh": [{"vertices": [[0, 0], [1, 0, 0]], "faces": [[0, 1, 2]]}]},
     "mesh[0].vertices: expected a [V, 3] array of numbers"),
    ({"mesh": [{"vertices": [[0, 0], [1, 0], [0, 1]], "faces": [[0, 1, 2]]}]},
     "mesh[0].vertices: expected a [V, 3] array, got shape (3, 2)"),
    ({"mesh": [{"vertices": [["a", "b", "c"]] * 3, "faces": [[0, 1, 2]]}]},
     "mesh[0].vertices: expected numbers, got dtype <U1"),
    ({"mesh": [{"trimesh": "bunny.obj"}]}, "mesh[0].trimesh: expected a trimesh.Trimesh, got str"),
    ({"mesh": [{"trimesh": trimesh.Scene()}]}, "expected a trimesh.Trimesh, got Scene"),
    ({"mesh": [{"trimesh": NAN_MESH}]}, "mesh[0].trimesh.vertices: mesh has non-finite vertices"),
    ({"mesh": [{"trimesh": trimesh.Trimesh(GOOD_V, np.zeros((0, 3), int), process=False)}]},
     "mesh[0].trimesh.faces: not a triangle mesh: no faces"),
    ({"mesh": [dict(TRI, scale="big")]}, "mesh[0].scale: expected a list of 3 numbers"),
    ({"smoke": False}, "scene has neither smoke nor mesh"),
]


@pytest.mark.parametrize("data, needle", ERRORS, ids=[n for _, n in ERRORS])
def test_errors_are_one_line_and_name_the_key(data, needle):
    with pytest.raises(SceneError) as e:
        Scene.from_dict(data, name="my-scene")
    msg = str(e.value)
    assert msg.startswith("my-scene: ") and needle in msg and "\n" not in msg, msg


def test_not_a_dict():
    with pytest.raises(SceneError, match=r"^<dict>: expected a dict of sections, got \[\]$"):
        Scene.from_dict([])


def test_placement_overflow_is_caught_when_loading():
    # finite arrays, non-finite once placed: load_meshes' check, as for a file
    s = Scene.from_dict({"mesh": [dict(TRI, scale=1e308, translate=[1.7e308, 0, 0])]})
    with pytest.raises(SceneError) as e:
        load_meshes(s.meshes, "flat", s.path)
    assert str(e.value) == ("<dict>: mesh[0]: mesh has non-finite vertices once placed "
                            "(scale, rotate_deg, translate too large)")


def test_toml_keys_for_arrays(tmp_path):
    ok = tmp_path / "ok.toml"
    ok.write_text("[[mesh]]\nvertices = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]\nfaces = [[0, 1, 2]]\n")
    assert load_scene(ok).meshes[0].arrays.num_faces == 1
    for text, needle in [("[[mesh]]\ntrimesh = 'bunny.obj'\n",
                          "mesh[0].trimesh: expected a trimesh.Trimesh, got str"),
                         ("[[mesh]]\nvertices = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]\n"
                          "faces = [[0, 1, 2, 0]]\n", "mesh[0].faces: not a triangle mesh")]:
        p = tmp_path / "bad.toml"
        p.write_text(text)
        with pytest.raises(SceneError) as e:
            load_scene(p)
        assert str(e.value).startswith(f"{p}: ") and needle in str(e.value)


# --- an array mesh is a file mesh without the file ---------------------------------------------

def geometry():
    """An icosphere with vertices on a 1/64 grid: a file in decimal holds them exactly."""
    m = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    return np.round(m.vertices * 64) / 64, np.asarray(m.faces, np.int64)


PLACE = {"scale": [1.5, 1.0, 0.75], "rotate_deg": [10.0, 20.0, 30.0],
         "translate": [0.0, 0.6, 0.0], "albedo": [0.3, 0.5, 0.7], "specular": 0.3,
         "crease_deg": 45.0}


def sphere_scene(entry: dict, base: Path, size=SMALL) -> Scene:
    return Scene.from_dict({
        "render": dict(size, scao_mode="smooth"),
        "camera": {"eye": [0.0, 1.5, 3.5], "target": [0.0, 0.4, 0.0]},
        "light": {"position": [2.0, 4.0, 2.0], "shadow_map_size": 64, "bias": 0.08},
        "mesh": [{"primitive": "plane", "scale": 3.0, "subdivisions": 1},
                 dict(entry, **PLACE)],
        "smoke": SMOKE,
    }, base=base)


@pytest.fixture(scope="module")
def sphere_variants(tmp_path_factory):
    """The same sphere as an .obj, a .ply, arrays and a trimesh.Trimesh."""
    folder = tmp_path_factory.mktemp("meshes")
    v, f = geometry()
    trimesh.Trimesh(v, f, process=False).export(folder / "sphere.obj")
    trimesh.Trimesh(v, f, process=False).export(folder / "sphere.ply")
    entries = {"obj": {"path": "sphere.obj"}, "ply": {"path": "sphere.ply"},
               "arrays": {"vertices": v, "faces": f},
               "trimesh": {"trimesh": trimesh.Trimesh(v, f)}}   # trimesh's default processing
    return folder, {k: sphere_scene(e, folder) for k, e in entries.items()}


def test_array_and_trimesh_meshes_load_as_the_file_does(sphere_variants):
    _, scenes = sphere_variants
    ref = load_meshes(scenes["obj"].meshes, "smooth")
    for name, s in scenes.items():
        got = load_meshes(s.meshes, "smooth")
        for k in ("triangles", "normals", "albedo", "specular", "shininess", "rim", "scao_x",
                  "casts_shadow"):
            np.testing.assert_array_equal(getattr(got, k), getattr(ref, k), err_msg=f"{name} {k}")
        for a, b in zip(got.parts, ref.parts):
            for k in ("vertices", "faces", "adjacency"):
                np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=name)
            assert (a.scale, a.start, a.stop) == (b.scale, b.start, b.stop)


def test_array_and_trimesh_meshes_render_as_the_file_does(sphere_variants):
    _, scenes = sphere_variants
    out = {k: frames(s) for k, s in scenes.items()}
    # the sphere is in view and shaded, not only the floor
    assert np.abs(out["obj"] - out["obj"][:, :1, :1]).max() > 0.05
    for k in ("ply", "arrays", "trimesh"):
        np.testing.assert_array_equal(out[k], out["obj"], err_msg=k)


def test_array_mesh_scene_is_static_and_hashable():
    v, f = geometry()
    a = Scene.from_dict({"mesh": [{"vertices": v, "faces": f}]})
    b = Scene.from_dict({"mesh": [{"vertices": v.tolist(), "faces": f.astype(np.int32)}]})
    assert a == b and hash(a) == hash(b) and len({a, b}) == 1
    assert a.meshes[0].arrays is not b.meshes[0].arrays
    # the scene holds a copy: changing the caller's array afterwards changes nothing
    v[0, 0] += 1.0
    assert a == b
    c = Scene.from_dict({"mesh": [{"vertices": v, "faces": f}]})
    assert c != a and hash(c.meshes[0].arrays) != hash(a.meshes[0].arrays)
    arr = a.meshes[0].arrays
    assert arr.vertices.dtype == np.float64 and arr.faces.dtype == np.int64
    assert not arr.vertices.flags.writeable and not arr.faces.flags.writeable
    assert "42 vertices, 80 faces" in repr(arr) and len(repr(a)) < 2000
    with pytest.raises(AttributeError):
        arr.num_faces = 1
    m = MeshArrays.make(v, f)
    assert m == c.meshes[0].arrays and m != object()


def test_reexports(tmp_path):
    img = np.full((4, 5, 3), 0.5, np.float32)
    jsmoke.save_image(tmp_path / "x.png", img)
    import imageio.v3 as iio
    # without a ColorSettings: round(255 sat(C)) of the linear values
    np.testing.assert_array_equal(iio.imread(tmp_path / "x.png"), np.full((4, 5, 3), 128))
    (tmp_path / "p.toml").write_text("[params]\ndensity = 0.25\n")
    assert jsmoke.read_params_file(tmp_path / "p.toml") == {"density": 0.25}


# --- the GL back end loads array meshes through the same load_meshes ---------------------------

@pytest.mark.gl
def test_gl_renders_an_array_mesh(sphere_variants):
    import os

    from jsmoke._compare import MESH_SHADING, jax_buffers
    from jsmoke.gl import GLRenderer, gl_available
    ok, why = gl_available()
    if not ok:   # as tests/test_gl.py: a missing context is a failure under CI
        (pytest.fail if os.environ.get("CI", "").lower() == "true" else pytest.skip)(why)
    folder, _ = sphere_variants
    v, f = geometry()
    arrays = sphere_scene({"vertices": v, "faces": f}, folder)
    from_file = sphere_scene({"path": "sphere.obj"}, folder)
    gl = GLRenderer()
    try:
        res = gl.render_scene(arrays)          # GL loads the meshes itself
        ref = gl.render_scene(from_file)
    finally:
        gl.release()
    np.testing.assert_array_equal(res.frames, ref.frames)
    # the sphere covers pixels (its albedo is blue, the floor's grey; ~20% of the image),
    # and the opaque pass agrees with the JAX path's
    blue = res.mesh[0, ..., 2] > res.mesh[0, ..., 0] + 0.05
    assert blue.mean() > 0.1
    jx = jax_buffers(arrays)
    assert not MESH_SHADING.failures(res.mesh[0], jx["mesh"][0])
