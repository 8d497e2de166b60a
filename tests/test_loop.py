"""The device frame loop (`_loop`): frame k of the compiled step is frame k of `prepare` +
`render`, for a still and an orbiting light, the three blends, falloff on and off, opacity
shadow maps (uniform and deep), and the CLI's `render --loop` writes what the prepared path
writes."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from jsmoke._frame import resolve_layout
from jsmoke._loop import make_loop
from jsmoke._params import Params
from jsmoke._prepare import prepare
from jsmoke._render import render_params
from jsmoke._scene import load_scene

ROOT = Path(__file__).resolve().parent.parent
SMALL = ["render.width=40", "render.height=40", "smoke.per_slot=24"]

CASES = {
    "still light, additive": (ROOT / "data/scenes/default.toml", []),
    "orbit, additive, centre mode, one-sided": (ROOT / "data/scenes/orbit.toml", [
        'render.shadow_mode="center"', 'render.soft_weight="one_sided"']),
    "orbit, over, falloff": (ROOT / "data/scenes/orbit.toml",
                             ['smoke.blend="over"', 'light.falloff="inverse_square"']),
    # the surfaces' light scattered by the smoke (MODEL.md 8.7), composed by `render`
    "orbit, over, bounce": (ROOT / "data/scenes/orbit.toml",
                            ['smoke.blend="over"', "smoke.bounce=0.1",
                             "params.bounce_gain=0.8"]),
    "smoke only, falloff": (ROOT / "tests/scenes/gl_smoke_only.toml",
                            ['light.falloff="inverse_square"']),
    # weighted blended OIT: its fragments built in the step, as the over rung's
    "orbit, wboit, centre mode": (ROOT / "data/scenes/orbit.toml",
                                  ['smoke.blend="wboit"', 'render.shadow_mode="center"']),
    # opacity shadow maps: the layers from the light drawn in the step, every frame
    "orbit, over, opacity maps": (ROOT / "data/scenes/orbit.toml", [
        'smoke.blend="over"', 'smoke.shadows="opacity"', "smoke.opacity_map_size=32",
        "smoke.opacity_layers=4", "params.density=0.2"]),
    "still light, additive, deep opacity maps": (ROOT / "data/scenes/default.toml", [
        'smoke.shadows="opacity"', 'smoke.opacity_maps="deep"', "smoke.opacity_map_size=32",
        "smoke.opacity_layers=4", "params.density=0.2"]),
}


# the additive cases again with the smoke's sums splatted patch by patch (the layouts'
# default, on a CPU and a GPU alike, sums them by screen tiles: `_tile_splat`)
PATCHED = ("still light, additive", "orbit, additive, centre mode, one-sided",
           "smoke only, falloff", "still light, additive, deep opacity maps")


# and by the tile-splat kernel (`_tile_splat_gpu`, a GPU's layout; here interpreted): pixel
# mode under a shadow map, falloff without one
KERNEL = ("still light, additive", "smoke only, falloff")


@pytest.mark.parametrize("case", sorted(CASES) + [c + ", patches" for c in PATCHED]
                         + [c + ", kernel" for c in KERNEL])
def test_loop_frames_are_the_prepared_frames(case):
    splat = case.rsplit(", ", 1)[-1]
    splat = splat if splat in ("patches", "kernel") else "tiles"
    path, sets = CASES[case.removesuffix(", " + splat)]
    scene = load_scene(path, SMALL + sets)
    frames = 3
    params = Params.from_scene(scene)
    loop = make_loop(scene, frames, layout=replace(resolve_layout(), uncached_splat=splat))
    assert loop.cfg.layout.uncached_splat == splat
    assert loop.tile_kernel == (splat == "kernel")     # the kernel ran, not the scan
    if splat == "kernel":       # and the layout's line says so, or where it did not
        assert "loop splat by kernel" in loop.describe() and "not the layout" not in \
            loop.describe()
        text = replace(loop, tile_kernel=False).describe()
        assert "loop splat by tiles (2048 items a step)" in text and "particles an item" \
            not in text and "not the layout's kernel" in text
    if loop.cfg.blend != "additive":    # over and wboit: no tile splat, kernel or scan
        on_gpu = replace(loop, tile_kernel=False, cfg=replace(
            loop.cfg, layout=replace(loop.cfg.layout, uncached_splat="kernel")))
        text = on_gpu.describe()
        assert f"loop splat by the {loop.cfg.blend} blend's own sums" in text
        assert "particles an item" not in text and "items a step" not in text
    got = np.stack([np.asarray(im) for im in loop.run(params)])
    want = render_params(prepare(scene, frames=frames, views=(0,)), params.as_dict())
    assert got.shape == want.shape == (frames, 40, 40, 3)
    # the same formulas; the prepared frame sums some terms in another order (its cache)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=2e-5)
    # and the frames differ from each other (the state advances)
    assert np.abs(got[1] - got[0]).max() > 1e-4


def _shrink(monkeypatch, how):
    """make_loop with one of its sizes measured ahead, then made too small: the camera's
    or the light's first footprint class one slot short of frame 0's members ("slots",
    "light slots"), the camera's classes a 4-px patch below the particles' footprints
    ("bound"), the screen tiles' pair or item slots ("tile pairs", "tile items")."""
    import jsmoke._loop as L
    from jsmoke import _opacity, _tile_splat
    if how.startswith("tile"):
        real_measure = _tile_splat.measure
        small = {"tile pairs": dict(pairs=64), "tile items": dict(items=4, batch=4),
                 "tile items, kernel": dict(items=4, batch=4)}[how]
        monkeypatch.setattr(_tile_splat, "measure",
                            lambda *a, **k: real_measure(*a, **k)._replace(**small))
    elif how == "light slots":
        real_light = _opacity.light_buckets

        def shrunk_light(*a, **k):
            buckets, classes = real_light(*a, **k)
            (b, _), rest = buckets[0], buckets[1:]
            return ((b, int(np.sum(classes[0] == 0)) - 1),) + rest, classes
        monkeypatch.setattr(_opacity, "light_buckets", shrunk_light)
    else:
        real = L.footprint_classes

        def shrunk(*a, **k):
            bound, buckets, classes = real(*a, **k)
            assert len(buckets) == 1      # the small scene's particles fit one class
            (b, cap), = buckets
            if how == "slots":
                return bound, ((b, int(np.sum(classes[0] == 0)) - 1),), classes
            return 4, ((4, cap),), classes
        monkeypatch.setattr(L, "footprint_classes", shrunk)


# what each size's overflow is named, and the sums that draw with it
OUTGROWN = {"slots": ("footprint class's slots", "patches", []),
            "bound": ("largest footprint class's patch", "patches", []),
            "tile pairs": ("pair slots", "tiles", []),
            "tile items": ("work items", "tiles", []),
            "tile items, kernel": ("work items", "kernel", []),
            "light slots": ("light footprint class's slots", "tiles", [
                'smoke.shadows="opacity"', "smoke.opacity_map_size=32",
                "smoke.opacity_layers=4"])}


@pytest.mark.parametrize("how", sorted(OUTGROWN))
def test_loop_refuses_a_frame_that_outgrows_its_measured_sizes(monkeypatch, how):
    """The step's sizes (footprint classes, their largest patch, screen-tile slots) are
    measured ahead; a frame that outgrows one (here: made too small on purpose) would drop
    or clip particles. The loop raises, naming it, before the frame is handed out, and the
    state keeps the flag for later frames."""
    from jsmoke._loop import LoopBudgetError
    words, splat, sets = OUTGROWN[how]
    scene = load_scene(ROOT / "data/scenes/default.toml", SMALL + sets)
    params = Params.from_scene(scene)
    layout = replace(resolve_layout(), uncached_splat=splat)
    whole = make_loop(scene, 2, layout=layout)
    _shrink(monkeypatch, how)
    loop = make_loop(scene, 2, layout=layout)
    with pytest.raises(LoopBudgetError, match=words) as e:
        next(loop.run(params))
    assert "\n" not in str(e.value) and "render without --loop" in str(e.value)
    s1, img = loop.step(params, loop.initial)
    s2, _ = loop.step(params, s1)
    assert int(s1.overflow) != 0 and int(s2.overflow) == int(s1.overflow)
    _, want = whole.step(params, whole.initial)
    if how not in ("slots", "light slots"):    # (a dropped slot may hold a dead particle)
        assert np.abs(np.asarray(img) - np.asarray(want)).max() > 1e-4   # something is lost


def test_loop_does_not_flag_what_it_draws_whole(monkeypatch):
    """The flag's edges: a live particle's footprint at the largest patch's limit (B - 2 px)
    is drawn whole, one just past it is clipped; a particle of fade 0 draws nothing however
    large; the camera's classes are not checked where the sums come by screen tiles."""
    import jax.numpy as jnp

    from jsmoke._loop import _into_classes
    from jsmoke._setup import camera_view
    from jsmoke._splat import footprint_px
    scene = load_scene(ROOT / "data/scenes/default.toml", SMALL)
    cam = camera_view(scene, 0)
    pos = jnp.asarray([[-0.35, 0.95, -0.4]] * 3, jnp.float32)
    unit = float(footprint_px(cam, 40, pos[:1], jnp.ones(1, jnp.float32))[0])
    b = 16
    for width, fade, flagged in ((b - 2 - 0.05, 1.0, False), (b - 2 + 0.05, 1.0, True),
                                 (b + 20, 0.0, False)):
        radius = jnp.asarray([width / unit, 0.01, 0.01], jnp.float32)
        fades = jnp.asarray([fade, 1.0, 1.0], jnp.float32)
        _, bits = _into_classes(cam, 40, ((b, 8),), pos, radius, fades)
        assert (int(bits) & 2 != 0) == flagged, (width, fade)
    _, bits = _into_classes(cam, 40, ((b, 2),), pos, jnp.full(3, 0.01), jnp.ones(3))
    assert int(bits) == 1                       # three members, two slots
    # tiles: a loop whose camera classes are too small (unused: the additive sums come by
    # screen tiles) draws every frame whole, and says so; by patches the same is flagged
    _shrink(monkeypatch, "slots")
    for splat, flagged in (("tiles", False), ("patches", True)):
        loop = make_loop(scene, 2, layout=replace(resolve_layout(), uncached_splat=splat))
        st, _ = loop.step(Params.from_scene(scene), loop.initial)
        assert (int(st.overflow) != 0) == flagged, splat


def test_loop_state_steps_one_frame_at_a_time():
    scene = load_scene(ROOT / "data/scenes/default.toml", SMALL)
    loop = make_loop(scene, 2)
    params = Params.from_scene(scene)
    s1, a = loop.step(params, loop.initial)
    s2, b = loop.step(params, s1)
    assert int(loop.initial.frame) == 0 and int(s1.frame) == 1 and int(s2.frame) == 2
    assert int(s2.overflow) == 0      # both frames fit the sizes measured ahead
    # the step is pure: the same state in gives the same frame out
    _, a2 = loop.step(params, loop.initial)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(a2))
    assert not np.array_equal(np.asarray(a), np.asarray(b))


def test_render_loop_cli_matches_the_prepared_render(tmp_path):
    base = [sys.executable, "-m", "jsmoke", "render", str(ROOT / "data/scenes/orbit.toml"),
            "--frames", "2"] + [a for s in SMALL for a in ("--set", s)]
    for name, extra in (("loop", ["--loop"]), ("prep", [])):
        p = subprocess.run(base + extra + ["-o", str(tmp_path / f"{name}.gif"), "--raw",
                                           str(tmp_path / f"{name}.npy")],
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr
    np.testing.assert_allclose(np.load(tmp_path / "loop.npy"), np.load(tmp_path / "prep.npy"),
                               rtol=1e-5, atol=2e-5)
    # without --raw the loop's frames go to the writer as they are drawn: the same GIF
    p = subprocess.run(base + ["--loop", "-o", str(tmp_path / "stream.gif")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    kept, streamed = (iio.imread(tmp_path / f"{n}.gif") for n in ("loop", "stream"))
    assert streamed.shape == kept.shape and streamed.shape[0] == 2
    np.testing.assert_array_equal(streamed, kept)


def test_bench_loop_writes_its_row(tmp_path):
    """`jsmoke bench --loop`: one row of the frame loop against the prepared path and GL,
    printed and in loop.json, for the size asked (32^2, 1 K particles: the orbit scene's
    grid of 8 slots of 128)."""
    p = subprocess.run([sys.executable, "-m", "jsmoke", "bench", "--loop", "32:1", "--frames",
                        "2", "--out", str(tmp_path)], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    import json
    rows = json.loads((tmp_path / "loop.json").read_text())["rows"]
    assert [(r["size"], r["particles"], r["frames"]) for r in rows] == [(32, 1024, 2)]
    r = rows[0]
    assert all(r[k] > 0 for k in ("loop_setup_s", "loop_first_frame_s", "loop_frame_ms",
                                  "loop_stream_ms", "prepare_s", "prepared_render_ms"))
    from jsmoke.gl import gl_available
    assert ("gl_frame_ms" in r) == gl_available()[0]
    assert "| 32² | 1,024 |" in p.stdout


def test_startup_rows_time_every_run_and_keep_a_failure_line():
    from jsmoke._bench_frames import startup_rows
    rows = startup_rows({"help": ["--help"], "missing": ["render", "nowhere.toml"]}, runs=2)
    ok, bad = rows
    assert ok["argv"] == ["jsmoke", "--help"] and len(ok["wall_s"]) == 2
    assert ok["exit_codes"] == [0, 0] and ok["error"] == "" and min(ok["wall_s"]) > 0
    assert bad["exit_codes"] == [2, 2] and "nowhere.toml" in bad["error"]


def test_render_loop_refuses_the_gl_backend():
    p = subprocess.run([sys.executable, "-m", "jsmoke", "render", "--loop", "--backend", "gl"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--loop" in p.stderr and p.stderr.count("\n") == 1


@pytest.mark.parametrize("frames, start, bad, want", [
    (1, 0, None, [0]),                  # one frame: nothing dispatched ahead
    (5, 0, None, [0, 1, 2, 3, 4]),
    (5, 3, None, [3, 4]),               # from a state part way through
    (5, 5, None, []),                   # a state past the last frame: nothing
    (5, 0, 2, [0, 1]),                  # frame 2 outgrew a size: raised before it is out
])
def test_run_streams_each_frame_once_dispatching_one_ahead(frames, start, bad, want):
    """`FrameLoop.run` on a stand-in step (the image is the frame's index): every frame from
    the state's on, in order, each checked before it is handed out; the step runs at most
    one frame ahead of the frame handed out, and a frame that set an overflow bit raises
    before it is handed out."""
    from jsmoke._loop import FrameLoop, LoopBudgetError, LoopState
    calls = []

    def step(params, st):
        f = int(st.frame)
        calls.append(f)
        return LoopState(None, np.int32(f + 1), np.int32(int(st.overflow) | (8 if f == bad
                                                                              else 0))), f

    loop = FrameLoop(None, None, frames, LoopState(None, np.int32(0), np.int32(0)), step)
    got, ahead = [], []
    stream = loop.run(None, LoopState(None, np.int32(start), np.int32(0)))
    if bad is None:
        for img in stream:
            got.append(img)
            ahead.append(len(calls) - len(got))
    else:
        with pytest.raises(LoopBudgetError, match="work items"):
            for img in stream:
                got.append(img)
    assert got == want
    assert all(a <= 1 for a in ahead)
    assert calls == list(range(start, min(frames, (bad if bad is not None else frames) + 2)))


@pytest.mark.parametrize("case, splat, chunk", [
    ("still light, additive", "kernel", 16),         # the kernel's items: the layout's
    ("still light, additive, deep opacity maps", "kernel", 32),   # it does not draw them
    ("still light, additive", "tiles", 32),          # the scan's own items
])
def test_the_kernel_and_the_scan_each_get_their_work_items(case, splat, chunk, monkeypatch):
    """The budget's items hold the layout's kernel_chunk particles where the kernel sums
    the tiles, and the scan's `_tile_splat.CHUNK` where the scan does (also where the
    layout asks for the kernel but the scene has what it does not compute)."""
    from jsmoke import _tile_splat
    assert _tile_splat.CHUNK == 32
    seen = []
    real = _tile_splat.measure

    def spy(*a, **k):
        seen.append(k["chunk"])
        return real(*a, **k)

    monkeypatch.setattr(_tile_splat, "measure", spy)
    path, sets = CASES[case]
    loop = make_loop(load_scene(path, SMALL + sets), 2,
                     layout=replace(resolve_layout(), uncached_splat=splat, kernel_chunk=16))
    assert seen == [chunk]
    assert loop.tile_kernel == (chunk == 16)
