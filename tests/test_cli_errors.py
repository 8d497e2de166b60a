"""Bad input through the command line: each a one-line `jsmoke: error: ...` naming
the cause, exit code 2, no traceback, no output file left behind.

In-process (`jsmoke.cli.main` with capsys): a subprocess costs ~3 s here. The render-side
cases of tests/test_scene_cli.py (scene not found, a bad --set on render, an unwritable
-o folder, an unsupported output type, a still image of several frames, a too-small
splat_bound) and of tests/test_fit.py (bad --init / --params / --report names, a .npy
target of the wrong size or count) are not repeated here.
"""

from pathlib import Path

import numpy as np
import pytest

from jsmoke.cli import main

SCENES = Path(__file__).resolve().parent / "scenes"
SMOKE_ONLY = str(SCENES / "fit_smoke_only.toml")      # 48x48, no mesh: cheap to load


def run(capsys, argv, tmp_path):
    """main(argv) with cwd = tmp_path; returns (exit code, stderr). Asserts the one-line
    error contract and that tmp_path holds no file it did not hold before."""
    before = set(tmp_path.rglob("*"))
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path)
        rc = main(argv)
    out = capsys.readouterr()
    err = out.err
    lines = err.strip().splitlines()
    assert rc == 2, (rc, err, out.out[-500:])
    assert len(lines) == 1 and err.endswith("\n"), err
    assert lines[0].startswith("jsmoke: error: ") and "Traceback" not in err, err
    assert set(tmp_path.rglob("*")) == before, "an output file was left behind"
    return rc, lines[0]


def scene_file(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def write_obj(path, text):
    Path(path).write_text(text)
    return path


TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


# --- scene files, through both commands --------------------------------------------------------

SCENE_CASES = [
    ("[render\nwidth = 3", "malformed TOML"),
    ("[render]\nwidht = 64", "render.widht: unknown key"),
    ("[smoke]\nradius = 'big'", "smoke.radius: expected a number"),
    ("[light]\nintensity = [1, 1]", "light.intensity: expected a list of 3 numbers"),
    ("[light]\nintensity = [1, nan, 1]", "light.intensity: must be finite"),
    ("[params]\nsoftness = 0.0", "params.softness: must be > 0"),
    ("[init]\nsoftness = 0.0", "init.softness: must be > 0"),
    ("[init]\nopacity = 0.1", "init.opacity: unknown parameter"),
    ("[[mesh]]\npath = 'nothere.obj'", "mesh[0].path: mesh file not found"),
]


@pytest.mark.parametrize("command", ["render", "fit"])
@pytest.mark.parametrize("text, needle", SCENE_CASES, ids=[n for _, n in SCENE_CASES])
def test_bad_scene_file(capsys, tmp_path, command, text, needle):
    p = scene_file(tmp_path, text)
    _, line = run(capsys, [command, p], tmp_path)
    assert needle in line and p in line, line


MESHES = [
    ("lines.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nl 1 2 3\n", "is not a triangle mesh"),
    ("points.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y"
     "\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n", "is not a triangle mesh"),
    ("empty.obj", "", "is not a triangle mesh"),
    ("garbage.stl", "this is not an STL file\n", "is not a triangle mesh"),
    ("index.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n", "cannot read mesh index.obj"),
    # NaN vertices: one line, and no RuntimeWarning from trimesh's merge on stderr
    ("nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "mesh has non-finite vertices"),
]


@pytest.mark.parametrize("command", ["render", "fit"])
@pytest.mark.parametrize("name, text, needle", MESHES, ids=[m[0] for m in MESHES])
def test_bad_mesh_file(capsys, tmp_path, command, name, text, needle):
    write_obj(tmp_path / name, text)
    p = scene_file(tmp_path, f"[[mesh]]\npath = '{name}'\n")
    _, line = run(capsys, [command, p, "--target-backend", "jax"] if command == "fit"
                  else [command, p], tmp_path)
    assert needle in line and "mesh[0]" in line, line


# --- overrides and numbers on the command line -------------------------------------------------

@pytest.mark.parametrize("argv, needle", [
    (["--set", "params.density=nan"], "must be finite"),
    (["--set", "params.density=inf"], "must be finite"),
    (["--set", "light.intensity=[1, inf, 1]"], "light.intensity: must be finite"),
    (["--set", "params.softness=0"], "params.softness: must be > 0"),
    (["--set", "params.opacity=0.1"], "params.opacity: unknown key"),
    # a scene without [[mesh]]: the override makes a table, which the schema refuses
    (["--set", "mesh.0.path='nothere.obj'"], "mesh: expected [[mesh]] tables"),
    (["--set", "render.width"], "expected section.key=value"),
    (["--init", "density=1e999"], "must be finite"),          # overflows to inf
    (["--init", "density=-inf"], "must be finite"),
    (["--rtol", "nan"], "--rtol must be finite and > 0"),
    (["--rtol", "inf"], "--rtol must be finite and > 0"),
    (["--atol", "0"], "--atol must be finite and > 0"),
    (["--frames", "0"], "--frames must be >= 1"),
    # argparse's own errors, one line too
    (["--solver", "adam"], "argument --solver: invalid choice: 'adam'"),
    (["--target-backend", "vulkan"], "argument --target-backend: invalid choice"),
    (["--max-steps", "many"], "argument --max-steps: invalid int value"),
    (["--bogus"], "unrecognized arguments: --bogus"),
])
def test_fit_bad_arguments(capsys, tmp_path, argv, needle):
    _, line = run(capsys, ["fit", SMOKE_ONLY, "--target-backend", "jax", "-q"] + argv,
                  tmp_path)
    assert needle in line, line


def test_render_softness_zero_is_one_line(capsys, tmp_path):
    # was a ValueError traceback from Params.make: the schema now rejects it
    _, line = run(capsys, ["render", SMOKE_ONLY, "--set", "params.softness=0"], tmp_path)
    assert "params.softness: must be > 0" in line


def test_bench_unknown_knob_is_one_line_before_any_work(capsys, tmp_path):
    _, line = run(capsys, ["bench", "--quick", "--knobs", "size,nope", "--out",
                           str(tmp_path / "b")], tmp_path)
    assert "--knobs: unknown nope" in line
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("argv, needle", [
    (["--loop", "32x1"], "--loop: a loop size is WIDTH:K"),
    (["--loop", "4:1"], "WIDTH >= 8 and K >= 1"),
    (["--loop", "32:1", "--frames", "1"], "--frames must be >= 2"),
])
def test_bench_loop_bad_sizes_are_one_line_before_any_work(capsys, tmp_path, argv, needle):
    _, line = run(capsys, ["bench", "--out", str(tmp_path / "b")] + argv, tmp_path)
    assert needle in line, line
    assert not (tmp_path / "b").exists()


def test_unknown_command_is_one_line(capsys, tmp_path):
    _, line = run(capsys, ["draw"], tmp_path)
    assert "invalid choice: 'draw'" in line


# --- targets -----------------------------------------------------------------------------------

def test_fit_target_png_of_the_wrong_size(capsys, tmp_path):
    import imageio.v3 as iio
    iio.imwrite(tmp_path / "t.png", np.zeros((40, 48, 3), np.uint8))
    _, line = run(capsys, ["fit", SMOKE_ONLY, "--target", "t.png"], tmp_path)
    assert "--target t.png: expected 48x48 images" in line and "(40, 48, 3)" in line


@pytest.mark.parametrize("array, needle", [
    (np.zeros((48, 48), np.float32), "target must be (H, W, 3) or (F, H, W, 3) RGB"),
    (np.zeros((48, 48, 2), np.float32), "target must be (H, W, 3) or (F, H, W, 3) RGB"),
    (np.full((48, 48, 3), np.nan, np.float32), "target holds NaN or inf"),
    (np.full((48, 48, 3), np.inf, np.float32), "target holds NaN or inf"),
])
def test_fit_bad_target_array(capsys, tmp_path, array, needle):
    np.save(tmp_path / "t.npy", array)
    _, line = run(capsys, ["fit", SMOKE_ONLY, "--target", "t.npy"], tmp_path)
    assert needle in line and "t.npy" in line, line


def test_fit_target_missing_or_unreadable(capsys, tmp_path):
    _, line = run(capsys, ["fit", SMOKE_ONLY, "--target", "nothere.npy"], tmp_path)
    assert "target file not found" in line
    (tmp_path / "bad.npy").write_bytes(b"not numpy")
    _, line = run(capsys, ["fit", SMOKE_ONLY, "--target", "bad.npy"], tmp_path)
    assert "cannot read target" in line


# --- outputs that cannot be written ------------------------------------------------------------
# (this machine runs as root, so a read-only folder would not stop a write: the paths below
# fail for every user)

@pytest.mark.parametrize("argv, needle", [
    (["-o", "folder.png"], "folder.png: cannot write: is a folder"),
    (["-o", "afile/x.png"], "cannot write: afile is not a folder"),
    (["-o", "x.png", "--raw", "x.txt"], "x.txt: unsupported output type .txt"),
    (["-o", "x.png", "--raw", "nothere/x.npy"], "does not exist"),
])
def test_render_output_cannot_be_written(capsys, tmp_path, argv, needle):
    (tmp_path / "folder.png").mkdir()
    (tmp_path / "afile").write_text("")
    _, line = run(capsys, ["render", SMOKE_ONLY] + argv, tmp_path)
    assert needle in line, line


@pytest.mark.parametrize("argv, needle", [
    (["--report", "nothere/r.json"], "folder nothere does not exist"),
    (["--report", "folder.json"], "is a folder"),
    (["--report", "afile/r.json"], "cannot write: afile is not a folder"),
    (["--out", "afile"], "--out afile: exists and is not a folder"),
])
def test_fit_output_cannot_be_written(capsys, tmp_path, argv, needle):
    # checked before anything is loaded or fitted: the error comes at once
    (tmp_path / "folder.json").mkdir()
    (tmp_path / "afile").write_text("")
    _, line = run(capsys, ["fit", SMOKE_ONLY, "--target-backend", "jax"] + argv, tmp_path)
    assert needle in line, line


def test_the_command_exits_with_mains_code_after_its_exit_handlers(tmp_path):
    """`jsmoke` (`cli.run`) skips Python's teardown of JAX's runtime: it still returns
    main's exit code, with its output flushed and the exit handlers run, and not under a
    profiler."""
    import subprocess
    import sys
    code = ("import atexit, sys\n"
            "atexit.register(lambda: print('handler ran'))\n"
            "class Torn:\n"
            "    def __del__(self):\n"
            "        print('torn down')\n"            # only by Python's own teardown
            "kept = Torn()\n"
            "print('before', end='')\n"
            "sys.argv = ['jsmoke', 'no-such-command']\n"
            "from jsmoke.cli import run\n"
            "run()\n")
    import os
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}   # pipes buffered
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300, cwd=tmp_path, env=env)
    assert r.returncode == 2, r.stderr
    assert r.stdout == "beforehandler ran\n", r.stdout          # not torn down
    # the same process with a thread Python would wait for: the usual exit, teardown and all
    waits = code.replace("run()\n", "import threading, time\n"
                         "threading.Thread(target=time.sleep, args=(1,)).start()\nrun()\n")
    r = subprocess.run([sys.executable, "-c", waits], capture_output=True, text=True,
                       timeout=300, cwd=tmp_path, env=env)
    assert r.returncode == 2 and r.stdout == "beforehandler ran\ntorn down\n", r.stdout
    assert r.stderr.startswith("jsmoke: error: ") and len(r.stderr.splitlines()) == 1
    # and a profiler's results, written after the command returns, are not lost
    prof = tmp_path / "cli.prof"
    r = subprocess.run([sys.executable, "-m", "cProfile", "-o", str(prof), "-m", "jsmoke",
                        "no-such-command"], capture_output=True, text=True, timeout=300,
                       cwd=tmp_path, env=env)
    assert r.stderr.startswith("jsmoke: error: "), r.stderr
    assert prof.is_file() and prof.stat().st_size > 0, (r.returncode, r.stderr)
