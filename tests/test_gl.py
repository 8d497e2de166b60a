"""The OpenGL reference back end (jsmoke.gl), stage by stage against the host and the JAX
path: the same scene through both, compared buffer by buffer (particles, shadow map, view
depth, mesh layer, smoke layer, final frame), one named tolerance per buffer.

Needs an OpenGL 3.3 core context through EGL (Mesa's llvmpipe will do). Without one the
tests skip with the reason, except under CI=true, where a missing context fails them.
Failing comparisons write both buffers to test-failures/gl/ (an .npz and a .png of
GL | JAX | 8 x |difference|).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from jsmoke import _particles as P
from jsmoke import _setup as S
from jsmoke import load_scene
from jsmoke._compare import (
    FINAL_FRAME,
    MESH_DEPTH,
    MESH_SHADING,
    PARTICLE_ATOL,
    SHADOW_MAP,
    SMOKE_LAYER,
    DepthBar,
    ImageBar,
    jax_buffers,
    psnr,
)
from jsmoke._mesh import MeshPart, load_meshes
from jsmoke._params import Params
from jsmoke._prepare import prepare
from jsmoke._scao import face_curvature, scao_scale, triangle_adjacency
from jsmoke.gl import GLRenderer, GLUnavailable, gl_available

GL_OK, GL_WHY = gl_available()
IN_CI = os.environ.get("CI", "").lower() == "true"
pytestmark = [pytest.mark.gl,
              pytest.mark.skipif(not GL_OK and not IN_CI, reason=GL_WHY)]

FAILURES = Path(__file__).resolve().parent.parent / "test-failures" / "gl"

# --- tolerances, one per buffer: the bars live in jsmoke._compare (PARTICLE_ATOL, SHADOW_MAP,
# MESH_DEPTH, MESH_SHADING, SMOKE_LAYER, FINAL_FRAME), each with the parity measured on these
# scenes and on `jsmoke compare`'s default scene and the margin below it
# (`python benchmarks/parity.py` measures them again). In short: particles agree to a few
# float32 ulp (XLA:CPU's FMAs against llvmpipe's strict IEEE steps); depths and the mesh
# shading to float32 rounding, silhouettes included (the JAX rasteriser follows llvmpipe's
# snapping and tie rule, so every pixel sees the same triangle); the smoke layer to ~1e-6
# (a sum in another order).
# SCAO's x = lambda H_f from the geometry shader vs _scao.face_curvature (float64): Mesa's
# GLSL atan has a relative error of up to 2e-5 (measured: 350 ulp), and one edge's term
# l beta lambda / (4 A) reaches ~3 on the figure's folds while their sum is small, so the
# sum's absolute error reaches 6e-5. It moves ao by at most k_c * 1e-4.
SCAO_X_ATOL = 1e-4

SMALL = ("render.width=64", "render.height=64", "smoke.per_slot=16",
         "light.shadow_map_size=64")

SCENE_DIR = Path(__file__).parent / "scenes"
SCENES = {"default": None, "smoke_only": "gl_smoke_only.toml", "box_sphere": "gl_box_sphere.toml",
          "orbit_torus": "gl_orbit_torus.toml"}


@pytest.fixture(scope="module")
def gl():
    if not GL_OK:  # only reached under CI=true: a missing context is a failure there
        pytest.fail(GL_WHY)
    r = GLRenderer()
    yield r
    r.release()


@pytest.fixture(scope="module")
def scene_dir():
    return SCENE_DIR


def _load(scene_dir, name):
    if SCENES[name] is None:
        return load_scene(None, SMALL)
    return load_scene(scene_dir / SCENES[name])


# --- metrics and failure output -------------------------------------------------------


def _dump(tag, a, b):
    FAILURES.mkdir(parents=True, exist_ok=True)
    np.savez(FAILURES / f"{tag}.npz", gl=a, jax=b)
    try:
        import imageio.v3 as iio
    except ImportError:
        return
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim == 2:  # depth-like: normalise both by the same range
        lo, hi = min(a.min(), b.min()), max(a.max(), b.max())
        a, b = ((x - lo) / max(hi - lo, 1e-12) for x in (a, b))
        a, b = a[..., None].repeat(3, -1), b[..., None].repeat(3, -1)
    img = np.concatenate([a, b, 8.0 * np.abs(a - b)], axis=1)
    iio.imwrite(FAILURES / f"{tag}.png", (np.clip(img, 0, 1) * 255).round().astype(np.uint8))


def check_image(tag, a, b, bar: ImageBar):
    missed = bar.failures(a, b)
    if missed:
        _dump(tag, a, b)
    assert not missed, f"{tag}: " + "; ".join(missed)


def check_depth(tag, a, b, bar: DepthBar):
    w = bar.share(a, b)
    if w < bar.fraction:
        _dump(tag, a, b)
    assert w >= bar.fraction, f"{tag}: {100 * w:.3f}% within {bar.rtol} relative"


# --- the two back ends on one scene ----------------------------------------------------

_PARITY: dict = {}


@pytest.fixture(scope="module")
def parity(gl, scene_dir):
    """name -> (Scene, Prepared, GLResult, the JAX buffers), computed once per scene."""
    def get(name):
        if name not in _PARITY:
            scene = _load(scene_dir, name)
            prep = prepare(scene)
            params = Params.from_scene(scene)
            res = gl.render_scene(scene, params, mesh=prep.mesh)
            jx = jax_buffers(scene, prep, params)
            assert res.frame_index == prep.frame_index and res.view_index == prep.view_index
            assert res.frames.shape[0] == prep.count == scene.render.frames * len(scene.cameras)
            assert res.steps == prep.steps
            _PARITY[name] = (scene, prep, res, jx)
        return _PARITY[name]
    return get


@pytest.mark.parametrize("name", list(SCENES))
def test_parity_particles(parity, name):
    scene, _, res, jx = parity(name)
    assert res.particles.shape == (scene.render.frames, scene.smoke.count, 3)
    err = np.abs(res.particles - jx["particles"]).max()
    assert err <= PARTICLE_ATOL, f"{name}: particle positions differ by {err:.3g}"


@pytest.mark.parametrize("name", [n for n in SCENES if n != "smoke_only"])
def test_parity_shadow_map(parity, name):
    _, prep, res, jx = parity(name)
    assert res.shadow_maps.shape == jx["shadow"].shape
    assert res.shadow_maps.shape[0] == len(prep.steps)
    for f in range(len(prep.steps)):
        check_depth(f"{name}_shadow_f{f}", res.shadow_maps[f], jx["shadow"][f], SHADOW_MAP)


@pytest.mark.parametrize("name", [n for n in SCENES if n != "smoke_only"])
def test_parity_depth(parity, name):
    _, prep, res, jx = parity(name)
    for k in range(prep.count):
        check_depth(f"{name}_depth_{k}", res.depth[k], jx["depth"][k], MESH_DEPTH)


@pytest.mark.parametrize("name", [n for n in SCENES if n != "smoke_only"])
def test_parity_mesh_layer(parity, name):
    _, prep, res, jx = parity(name)
    for k in range(prep.count):
        check_image(f"{name}_mesh_{k}", res.mesh[k], jx["mesh"][k], MESH_SHADING)


@pytest.mark.parametrize("name", list(SCENES))
def test_parity_smoke_layer(parity, name):
    _, prep, res, jx = parity(name)
    for k in range(prep.count):
        assert jx["smoke"][k].max() > 0.05, "the smoke is not in view"
        check_image(f"{name}_smoke_{k}", res.smoke[k], jx["smoke"][k], SMOKE_LAYER)


@pytest.mark.parametrize("name", list(SCENES))
def test_parity_frame(parity, name):
    _, prep, res, jx = parity(name)
    assert res.frames.shape == (prep.count, prep.cfg.height, prep.cfg.width, 3)
    for k in range(prep.count):
        check_image(f"{name}_frame_{k}", res.frames[k], jx["frames"][k], FINAL_FRAME)


def test_orbiting_light_moves_the_shadow(parity):
    _, _, res, _ = parity("orbit_torus")
    a, b = res.shadow_maps
    assert np.mean(np.abs(a - b) > 1e-3) > 0.01  # the torus seen from elsewhere


# --- single stages against the host ----------------------------------------------------


def test_scao_geometry_shader_matches_host(gl):
    """H_f from the GS (triangle adjacency) against _scao.face_curvature, per face: the
    default scene's meshes, and an open sphere cap with a zero-length-edge face (the
    boundary and degeneracy rules)."""
    mesh = load_meshes(load_scene(None).meshes, "flat")
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(sphere.vertices)
    f = sphere.faces[v[sphere.faces].mean(1)[:, 1] < 0.5]
    f = np.concatenate([f, [[f[0, 0], f[0, 0], f[0, 1]]]]).astype(np.int32)
    adj = triangle_adjacency(f)
    cap = MeshPart(mesh.parts[0].settings, v, f, adj, scao_scale(v), 0, len(f))
    open_edges = adj[:, 1::2] == np.roll(adj[:, 0::2], -2, axis=1)
    assert open_edges.any()
    for part in mesh.parts + (cap,):
        host = part.scale * face_curvature(part.vertices, part.adjacency)
        shader = part.scale * gl.face_curvature(part).astype(np.float64)
        assert np.isfinite(shader).all()
        err = np.abs(shader - host).max()
        assert err <= SCAO_X_ATOL, f"{part.settings.name}: x differs by {err:.3g}"
    assert shader[-1] == 0.0  # the degenerate face


def test_transform_feedback_matches_simulate(gl, scene_dir):
    """Long enough for every particle to be reset at least once (life 60 steps)."""
    scene = load_scene(scene_dir / SCENES["smoke_only"],
                       ["render.frames=3", "render.steps_per_frame=25"])
    pos = gl.simulate(scene)
    r = scene.render
    ref = P.simulate_jit(P.make_consts(scene.smoke, r.dt), S.draw_noise(scene.smoke, r),
                         warmup=r.warmup_steps, steps_per_frame=r.steps_per_frame,
                         frames=r.frames).pos
    assert pos.shape == (3, scene.smoke.count, 3)
    assert np.abs(pos - np.asarray(ref)).max() <= PARTICLE_ATOL
    # step 0 is _particles.initial_state, bit for bit
    start = gl.simulate(load_scene(scene_dir / SCENES["smoke_only"], ["render.warmup_steps=0"]))
    init = P.initial_state(P.make_consts(scene.smoke, r.dt)).pos
    np.testing.assert_array_equal(start[0], np.asarray(init))


def test_shadow_map_of_a_plane_at_known_depth(gl, tmp_path):
    """A plane facing a light 5 units above it: linear light depth 5 in every texel, in
    GL's row order; and the inside/outside split of a small square."""
    text = """
[render]
width = 16
height = 16
[camera]
eye = [0.0, 3.0, 3.0]
[light]
position = [0.0, 5.0, 0.0]
target = [0.0, 0.0, 0.0]
up = [0.0, 0.0, -1.0]
fov_deg = 60.0
shadow_map_size = 32
[[mesh]]
primitive = "plane"
scale = [40.0, 1.0, 40.0]
subdivisions = 0
"""
    path = tmp_path / "plane.toml"
    path.write_text(text)
    res = gl.render_scene(load_scene(path))
    sm = res.shadow_maps[0]
    assert sm.shape == (32, 32)
    np.testing.assert_allclose(sm, 5.0, rtol=1e-5)

    # a 1 x 1 square 5 units below the light, offset to +z (the light's -up, so t < 0.5:
    # the lower rows of the map, row 0 at t = 0)
    path.write_text(text.replace('scale = [40.0, 1.0, 40.0]',
                                 'scale = [1.0, 1.0, 1.0]\ntranslate = [0.0, 0.0, 1.0]'))
    sm = gl.render_scene(load_scene(path)).shadow_maps[0]
    c = (np.arange(32) + 0.5) / 32 * 2 - 1
    tan = np.tan(np.radians(30.0))
    x_in = np.abs(c * tan * 5.0) < 0.5
    y_in = np.abs(c * tan * 5.0 + 1.0) < 0.5  # row coordinate: y = -z
    inside = y_in[:, None] & x_in[None, :]
    np.testing.assert_allclose(sm[inside], 5.0, rtol=1e-5)
    assert (sm[~inside] == np.float32(30.0)).all()  # light.far by default
    assert inside[:16].any() and not inside[16:].any()


def test_layers_and_parameters(gl, parity):
    """density = 0 leaves the mesh layer as the frame; a dict of some parameters replaces
    the scene's; without a mesh the opaque layer is the background at depth far."""
    scene, prep, res, _ = parity("box_sphere")
    none = gl.render_scene(scene, {"density": 0.0}, mesh=prep.mesh)
    assert not none.smoke.any()
    np.testing.assert_array_equal(none.frames, none.mesh)
    np.testing.assert_array_equal(none.mesh, res.mesh)
    brighter = gl.render_scene(scene, {"scao_ambient": 0.6}, mesh=prep.mesh)
    assert (brighter.mesh >= res.mesh).all() and (brighter.mesh > res.mesh).any()
    with pytest.raises(ValueError, match="unknown parameter"):
        gl.render_scene(scene, {"densty": 0.1})
    with pytest.raises(ValueError, match="softness"):
        gl.render_scene(scene, {"softness": 0.0})

    scene, _, res, _ = parity("smoke_only")
    bg = np.asarray(scene.render.background, np.float32)
    assert res.shadow_maps is None
    assert (res.mesh == bg).all() and (res.depth == np.float32(scene.camera.far)).all()
    assert set(res.seconds) >= {"particles", "shadow", "mesh", "smoke", "total"}


def test_unavailable_is_one_line(monkeypatch):
    import moderngl

    from jsmoke.gl import _context

    def fail(**kw):
        raise Exception("eglInitialize failed\n(no display)")

    monkeypatch.setattr(moderngl, "create_standalone_context", fail)
    with pytest.raises(GLUnavailable) as e:
        _context.create_context()
    msg = str(e.value)
    assert "\n" not in msg and "eglInitialize failed" in msg and "apt-get install" in msg
    assert isinstance(e.value, RuntimeError)


def test_gl_available_names_the_renderer(gl):
    ok, info = gl_available()
    assert ok and info == gl.info


# 64 px as in SMALL
CLI_SMALL = [a for s in SMALL for a in ("--set", s)]


def test_cli_render_backend_gl_and_compare(gl, tmp_path, capsys):
    from jsmoke.cli import main

    raw_gl, raw_jax = tmp_path / "gl.npy", tmp_path / "jax.npy"
    assert main(["render", "--backend", "gl", "-o", str(tmp_path / "gl.png"), "--raw",
                 str(raw_gl), *CLI_SMALL]) == 0
    assert main(["render", "-o", str(tmp_path / "jax.png"), "--raw", str(raw_jax),
                 *CLI_SMALL]) == 0
    a, b = np.load(raw_gl), np.load(raw_jax)
    assert a.shape == b.shape == (64, 64, 3)
    assert psnr(a, b) >= FINAL_FRAME.psnr_db
    capsys.readouterr()
    diff = tmp_path / "diff.png"
    rc = main(["compare", "--diff", str(diff), *CLI_SMALL])
    out = capsys.readouterr().out
    for buffer in ("particles", "shadow map", "mesh depth", "mesh shading", "smoke layer",
                   "final frame"):
        assert buffer in out
    assert diff.is_file()
    # exit 0 exactly when every buffer meets its bar
    assert (rc == 0) == ("FAIL" not in out)


def test_frame_seconds_counts_every_pass_of_the_frame():
    """The benchmarks' GL frame: every pass that draws it, the opacity maps' included, with
    or without the readback; never the scene's loading and upload."""
    from jsmoke.gl._renderer import FRAME_PASSES, GLResult

    secs = {"load": 100.0, "upload": 200.0, "particles": 1.0, "shadow": 2.0, "opacity": 4.0,
            "mesh": 8.0, "smoke": 16.0, "bounce": 64.0, "readback": 32.0}
    res = GLResult(*([None] * 9), seconds=secs)
    assert res.frame_seconds() == 127.0
    assert res.frame_seconds(readback=False) == 95.0
    assert set(FRAME_PASSES) == set(secs) - {"load", "upload", "readback"}
