"""Scene files and the CLI: one-line errors with exit code 2, and the render command."""

import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from jsmoke import DEFAULT_SCENE, SceneError, load_scene
from jsmoke.cli import main

SMALL = ["render.width=40", "render.height=32", "smoke.per_slot=8", "light.shadow_map_size=64",
         "render.warmup_steps=3", "render.splat_bound=40"]


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_default_scene_loads():
    s = load_scene()
    assert s.path == str(DEFAULT_SCENE)
    assert len(s.meshes) == 4 and s.smoke is not None
    assert {m.name for m in s.meshes} == {"floor", "wall", "figure", "torus"}


@pytest.mark.parametrize("text, needle", [
    ("[render\nwidth = 3", "malformed TOML"),
    ("[render]\nwidht = 64", "render.widht: unknown key"),
    ("[render]\nwidth = 'big'", "render.width: expected a number"),
    ("[render]\nwidth = 1.5", "render.width: expected an integer"),
    ("[render]\nshadow_mode = 'soft'", "render.shadow_mode: expected one of pixel, center"),
    ("[camera]\neye = [1, 2]", "camera.eye: expected a list of 3 numbers"),
    ("[camera]\nnear = 2.0\nfar = 1.0", "camera.far: must exceed near"),
    ("[light]\nbias = nan", "light.bias: must be finite"),
    ("[params]\ndensity = -1", "params.density: must be >= 0"),
    ("[lights]\nx = 1", "[lights]: unknown section"),
    ("[[mesh]]\npath = 'nothere.obj'", "mesh[0].path: mesh file not found"),
    ("[[mesh]]\nprimitive = 'teapot'", "mesh[0].primitive: expected one of"),
    ("[[mesh]]\nalbedo = [1, 1, 1]", "mesh[0]: give exactly one of path or primitive"),
    ("[light.orbit]\nradius = 'x'", "light.orbit.radius: expected a number"),
    ("[smoke]\ngrid = [0, 2]", "smoke.grid: must be > 0"),
])
def test_bad_scene_files_name_the_key(tmp_path, text, needle):
    p = write(tmp_path, text)
    with pytest.raises(SceneError) as e:
        load_scene(p)
    msg = str(e.value)
    assert needle in msg and str(p) in msg and "\n" not in msg


def test_not_a_triangle_mesh(tmp_path):
    (tmp_path / "pts.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    p = write(tmp_path, "[[mesh]]\npath = 'pts.ply'\n")
    from jsmoke import load_meshes
    s = load_scene(p)
    with pytest.raises(SceneError, match="not a triangle mesh"):
        load_meshes(s.meshes, "flat", s.path)


def test_overrides():
    s = load_scene(None, ["render.width=64", "render.shadow_mode=center",
                          "light.intensity=[2, 2, 2]", "mesh.0.albedo=[0.1, 0.2, 0.3]"])
    assert s.render.width == 64 and s.render.shadow_mode == "center"
    assert s.light.intensity == (2.0, 2.0, 2.0) and s.meshes[0].albedo == (0.1, 0.2, 0.3)
    for bad, needle in [("render.width", "expected section.key=value"),
                        ("render.width=nan", "must be finite"),
                        ("render.width=inf", "must be finite"),
                        ("mesh.9.albedo=[1,1,1]", "no entry '9'")]:
        with pytest.raises(SceneError, match=needle):
            load_scene(None, [bad])


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "jsmoke", *args], capture_output=True,
                          text=True, timeout=300)


@pytest.mark.parametrize("args, needle", [
    (["render", "/nonexistent/scene.toml"], "scene file not found"),
    (["render", "--set", "render.width=oops"], "render.width: expected a number"),
    (["render", "--set", "params.density=nan"], "must be finite"),
    (["render", "-o", "/nonexistent/dir/x.png"], "does not exist"),
    (["render", "-o", "x.bmp"], "unsupported output type"),
    (["render", "--frames", "3", "-o", "x.png"], "need an animation"),
    (["render", "--set", "render.splat_bound=4"], "raise splat_bound to at least"),
])
def test_cli_errors_are_one_line_exit_2(tmp_path, args, needle):
    r = subprocess.run([sys.executable, "-m", "jsmoke", *args], capture_output=True,
                       text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jsmoke: error:") and needle in lines[0], \
        r.stderr
    assert "Traceback" not in r.stderr
    assert not list(tmp_path.iterdir())   # no partial output


def test_cli_render_png_and_raw(tmp_path):
    out, raw = tmp_path / "f.png", tmp_path / "f.npy"
    args = ["render", "-o", str(out), "--raw", str(raw)]
    for s in SMALL:
        args += ["--set", s]
    assert main(args) == 0
    import imageio.v3 as iio
    img = iio.imread(out)
    arr = np.load(raw)
    assert img.shape == (32, 40, 3) and arr.shape == (32, 40, 3) and arr.dtype == np.float32
    # the PNG holds the raw frame through the scene's exposure, tone map and sRGB encoding
    from jsmoke._color import to_8bit
    np.testing.assert_array_equal(img, to_8bit(arr, load_scene(None).color()))


def test_cli_render_caches_no_fragments_unless_asked(tmp_path, capsys):
    """`jsmoke render` draws each frame once: with fragment_cache_mb "auto" it builds no
    fragment cache (prepare(once=True)); a number set in the scene is kept. Both draw the
    same frame."""
    frames = {}
    for name, extra in (("auto", []), ("64", ["--set", "render.fragment_cache_mb=64"])):
        raw = tmp_path / f"{name}.npy"
        args = ["render", "-v", "-o", str(tmp_path / f"{name}.png"), "--raw", str(raw)] + extra
        for s in SMALL:
            args += ["--set", s]
        assert main(args) == 0
        out = capsys.readouterr()
        text = out.out + out.err
        assert ("fragments not cached" if name == "auto" else "fragments cached") in text, text
        frames[name] = np.load(raw)
    np.testing.assert_allclose(frames["auto"], frames["64"], rtol=1e-5, atol=2e-6)
    assert np.abs(frames["auto"]).max() > 0.05


def test_cli_render_animation_with_orbit(tmp_path):
    out, raw = tmp_path / "a.gif", tmp_path / "a.npy"
    args = ["render", "-o", str(out), "--raw", str(raw), "--frames", "3",
            "--set", "light.orbit={center=[0,0,-0.7], radius=3.0, height=2.0, angular_speed=4.0}"]
    for s in SMALL:
        args += ["--set", s]
    assert main(args) == 0
    arr = np.load(raw)
    assert arr.shape == (3, 32, 40, 3)
    # the light moves: the frames differ by more than the smoke's own motion would
    assert np.abs(arr[0] - arr[2]).mean() > 1e-3
    import imageio.v3 as iio
    assert iio.imread(out).shape[0] == 3


# imageio-ffmpeg leaves its ffmpeg subprocess's pipes to the garbage collector, which
# reports them as unclosed files (its code, not ours)
@pytest.mark.filterwarnings("ignore::ResourceWarning",
                            "ignore::pytest.PytestUnraisableExceptionWarning")
def test_write_frames_mp4_keeps_size(tmp_path):
    import imageio.v3 as iio

    from jsmoke._io import write_frames
    frames = np.random.default_rng(0).uniform(0, 1, (4, 34, 48, 3)).astype(np.float32)
    write_frames(tmp_path / "a.mp4", frames, fps=10)
    back = iio.imread(tmp_path / "a.mp4")
    assert back.shape == (4, 34, 48, 3)
    # lossy (pixels off by ~45 on this noise), but each frame keeps its mean level, within
    # 1.1 of 255 x mean here: a black video, or values written unscaled (0..1), fails
    want = 255 * frames.mean(axis=(1, 2, 3))
    assert np.abs(back.mean(axis=(1, 2, 3)) - want).max() < 4, (back.mean(axis=(1, 2, 3)), want)
    assert [p.name for p in tmp_path.iterdir()] == ["a.mp4"]   # no temporary left behind


def test_two_lights_say_one_is_supported(tmp_path):
    p = write(tmp_path, "[[light]]\nposition = [0.0, 5.0, 0.0]\n[[light]]\n"
                        "position = [1.0, 5.0, 0.0]\n")
    with pytest.raises(SceneError, match="one light is supported"):
        load_scene(p)


def test_params_file_errors(tmp_path):
    from jsmoke._scene import read_params_file
    with pytest.raises(SceneError, match="parameter file not found"):
        read_params_file(tmp_path / "none.toml")
    p = write(tmp_path, "[render]\nwidth = 8\n", "no.toml")
    with pytest.raises(SceneError, match="no \\[params\\] table"):
        read_params_file(p)
    p = write(tmp_path, "[params]\nsoftness = 0.0\n", "zero.toml")
    with pytest.raises(SceneError, match="params.softness: must be > 0"):
        read_params_file(p)


# while importing JAX (a KeyboardInterrupt there crashed the process on exit), in its garbage
# collector callback (which swallowed it), while preparing
@pytest.mark.parametrize("after", [0.2, 0.5, 2.5])
def test_ctrl_c_exits_130_with_one_line(tmp_path, after):
    import os
    import signal
    import time
    out = tmp_path / "f.png"
    env = dict(os.environ, JSMOKE_CACHE_DIR="off")     # keep it busy compiling
    proc = subprocess.Popen([sys.executable, "-m", "jsmoke", "render", "-o", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tmp_path, env=env)
    time.sleep(after)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.fail(f"the render finished within {after} s: the signal came too late")
    assert proc.returncode == 130, err
    assert err.strip() == "jsmoke: interrupted", err
    assert list(tmp_path.iterdir()) == []                 # nothing partial


def test_interrupted_writes_leave_nothing(tmp_path):
    # what the Ctrl-C handler removes: the temporary file of a write not yet renamed
    from jsmoke import _io
    seen = []

    def write(tmp):
        seen.append(tmp in _io.PENDING)
        _io.remove_pending()                 # as the handler would, mid-write
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _io.atomic_write(tmp_path / "a.png", write)
    assert seen == [True] and not _io.PENDING and list(tmp_path.iterdir()) == []


def test_out_of_memory_is_one_line_with_the_size(tmp_path, capsys, monkeypatch):
    # XLA reports a failed allocation as RESOURCE_EXHAUSTED with the bytes it wanted
    from jsmoke.cli import _render

    def oom(*a, **k):
        raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 10737418240 bytes.")

    monkeypatch.setattr(_render, "render_frames", oom)
    rc = main(["render", "-o", str(tmp_path / "f.png")] + [x for s in SMALL for x in ("--set", s)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("jsmoke: error: out of memory allocating 10.00 GiB: lower")
    assert "\n" not in err


def test_readme_scene_table_gives_every_key_and_its_default():
    # the README's table of scene keys is the user's reference: every key of the schema is
    # in it, with the default the code has
    import re
    from dataclasses import fields
    from pathlib import Path

    from jsmoke import _scene as S
    text = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    found = re.findall(r"^\| `(\[\[?\w+\]\]?)` \| `(\w+)` \| `([^`]*)` \|(.*)$", text, re.M)
    rows = {(sec, key): default for sec, key, default, _ in found}
    meaning = {(sec, key): rest for sec, key, _, rest in found}
    for sec, cls in (("[render]", S.RenderSettings), ("[camera]", S.CameraSettings),
                     ("[light]", S.LightSettings), ("[[mesh]]", S.MeshSettings),
                     ("[smoke]", S.SmokeSettings), ("[params]", S.ParamSettings)):
        defaults = {f.name: f.default for f in fields(cls)}
        for key in S._KINDS[cls]:          # the keys a scene may set
            assert (sec, key) in rows, f"README lacks {sec} {key}"
            # a key of named choices (blend, shadow_mode, ...) names every one of them
            for choice in getattr(S._KINDS[cls][key], "choices", ()):
                assert f'"{choice}"' in meaning[(sec, key)] or \
                    f"`{choice}`" in meaning[(sec, key)], (sec, key, choice)
            shown = rows[(sec, key)]
            d = defaults.get(key)
            if isinstance(d, (int, float)) and not isinstance(d, bool):
                assert float(shown) == pytest.approx(d, rel=1e-5), (sec, key, shown, d)
            elif isinstance(d, str):
                assert shown.strip('"') == d, (sec, key, shown, d)


def test_stream_frames_leaves_nothing_on_a_failure_and_counts_the_frames(tmp_path):
    from jsmoke._io import OutputError, stream_frames

    frame = np.full((6, 8, 3), 0.5, np.float32)

    def broken():
        yield frame
        raise RuntimeError("the renderer failed")

    for name in ("a.gif", "a.mp4"):
        with pytest.raises(RuntimeError, match="renderer failed"):
            stream_frames(tmp_path / name, broken(), 2, fps=10)
    assert list(tmp_path.iterdir()) == []           # no file, no temporary left
    with pytest.raises(OutputError, match="1 of the 3 frame"):
        stream_frames(tmp_path / "b.gif", iter([frame]), 3)
    with pytest.raises(OutputError, match="more than the 1 frame"):
        stream_frames(tmp_path / "b.png", iter([frame, frame]), 1)
    with pytest.raises(OutputError, match="2 frames need an animation"):
        stream_frames(tmp_path / "b.png", iter([frame, frame]), 2)
    assert list(tmp_path.iterdir()) == []
    stream_frames(tmp_path / "c.gif", iter([frame, 0.25 * frame]), 2, fps=10)
    got = iio.imread(tmp_path / "c.gif")
    assert got.shape[0] == 2 and got[0, 0, 0, 0] == 128 and got[1, 0, 0, 0] == 32
