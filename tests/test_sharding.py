"""Frames x views split across devices (jsmoke._sharding): on 4 simulated CPU devices the
sharded render gives the same frames and the sharded fit the same parameters as one device.

The device count of the CPU backend is fixed when jax first initialises it (XLA_FLAGS
--xla_force_host_platform_device_count), and the rest of the suite has done that in this
process with one device: the 4-device checks run in one subprocess, which prints its
measurements as JSON, and the tests below assert on them.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsmoke._sharding import frame_devices, pad_items

SCENES = Path(__file__).resolve().parent / "scenes"
DEVICES = 4
# fit_two_views.toml with the thesis's orbiting light over 3 frames: K = 3 frames x 2 views
# = 6 items, not a multiple of 4, so two padded items are rendered and masked out.
ORBIT3 = ["light.orbit={center=[0.0, 0.0, -0.7], radius=3.0, height=2.0, angular_speed=0.8}",
          "render.frames=3", "render.steps_per_frame=10"]

# Frames: each device runs the same per-item render as one device does; only XLA's fusion of
# a differently shaped lax.map may reorder a float32 sum (pixel values are O(1)).
RENDER_ATOL = 1e-6
# `jsmoke render` prepares camera 0 alone: its footprint classes hold fewer padding slots
# than the two-camera prepare the reference comes from, so its splat sums add the same
# fragments in another grouping.
CLI_ATOL = 1e-5
# Parameters: the sharded loss, J^T J and J^T r are sums of per-device partial sums joined
# by an all-reduce, another summation order than one device's, so each LM step differs by
# float32 round-off (~1e-7 relative) and the solver may stop a step earlier or later within
# its own tolerance (rtol 1e-5 on u = log(p / p_init)). 1e-4 is that, with room.
PARAM_RTOL = 1e-4

SCRIPT = r"""
import json, sys, tempfile
from pathlib import Path
import jax, numpy as np
from jsmoke.cli import main
from jsmoke._fit import fit
from jsmoke._params import perturbed
from jsmoke._render import render_params
from jsmoke._params import Params
from jsmoke._prepare import prepare
from jsmoke._render import render_stack_jit
from jsmoke._params import PARAM_NAMES
from jsmoke._scene import load_scene
from jsmoke._sharding import (render_batched, render_sharded_jit, shard_frames,
                              shard_targets, sharded_residual)

scene_path, overrides = sys.argv[1], json.loads(sys.argv[2])
out = {"devices": len(jax.devices()), "platform": jax.devices()[0].platform}
scene = load_scene(scene_path, overrides)
prep = prepare(scene)
truth = {k: getattr(scene.params, k) for k in PARAM_NAMES}
p = Params.make(**truth)
ref = np.asarray(render_stack_jit(p, prep.frames, prep.cfg))
out["count"] = prep.count

sh = shard_frames(prep.frames)
leaf = jax.tree.leaves(sh.frames)[0]
out["padded_count"] = sh.padded_count
out["mask"] = np.asarray(sh.mask).tolist()
out["leaf_spec"] = list(leaf.sharding.spec)
out["leaf_devices"] = len(leaf.sharding.device_set)
out["shard_rows"] = sorted({s.data.shape[0] for s in leaf.addressable_shards})
img = render_sharded_jit(p, sh, prep.cfg)
out["render_shape"] = list(img.shape)
out["render_maxdiff"] = float(np.abs(np.asarray(img) - ref).max())
pad = np.asarray(render_sharded_jit(p, sh, prep.cfg, keep_padding=True))
out["padding_is_last_item"] = float(np.abs(pad[prep.count:] - ref[-1]).max())
bat, _, times = render_batched(p, prep.frames, prep.cfg)
out["batched_maxdiff"] = float(np.abs(bat - ref).max())
out["batches"] = len(times)

targets = render_params(prep, truth)
res = np.asarray(sharded_residual(p._replace(density=p.density * 1.1), shard_targets(targets, sh),
                                  sh, prep.cfg))
ref_res = (np.asarray(render_stack_jit(p._replace(density=p.density * 1.1), prep.frames,
                                       prep.cfg)) - targets).reshape(-1)
out["residual_size"] = [int(res.size), int(ref_res.size)]
out["residual_maxdiff"] = float(np.abs(res[:ref_res.size] - ref_res).max())
out["residual_padding_max"] = float(np.abs(res[ref_res.size:]).max())

# additive: g is density's; the bounce gain draws nothing without [smoke] bounce
names = tuple(n for n in PARAM_NAMES if n not in ("lit_gain", "bounce_gain"))
init = perturbed(truth, names, (1.5, 0.5, 1.5, 0.5, 1.5, 0.5))
steps = []
fits = {}
record = lambda step, loss, size: steps.append(step)
for key, devices, progress in (("one", 1, None), ("sharded", None, record)):
    r = fit(prep, targets, names, init, truth, devices=devices, progress=progress)
    fits[key] = {"params_fit": r.params_fit, "converged": r.converged, "num_steps": r.num_steps,
                 "loss_final": r.loss_final, "num_residuals": r.num_residuals,
                 "max_relative_error": r.max_relative_error, "extra": r.extra,
                 "singular_values": r.identifiability["singular_values"]}
out["fits"] = fits
out["progress_steps"] = steps

with tempfile.TemporaryDirectory() as d:
    raw = Path(d) / "frames.npy"
    args = ["render", scene_path, "--frames", "3", "-o", str(Path(d) / "anim.gif"),
            "--raw", str(raw)]
    for o in overrides:
        args += ["--set", o]
    out["cli_rc"] = main(args)
    frames = np.load(raw)
view0 = [k for k, v in enumerate(prep.view_index) if v == 0]
out["cli_shape"] = list(frames.shape)
out["cli_maxdiff"] = float(np.abs(frames - ref[view0]).max())
print("RESULT " + json.dumps(out))
"""


@pytest.fixture(scope="module")
def four_devices():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                        f" --xla_force_host_platform_device_count={DEVICES}").strip()
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(SCENES / "fit_two_views.toml"),
                           json.dumps(ORBIT3)], env=env, capture_output=True, text=True,
                          timeout=300)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, \
        f"subprocess failed (rc {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return json.loads(lines[-1][len("RESULT "):]), proc.stdout


def test_subprocess_has_four_devices(four_devices):
    out, _ = four_devices
    assert out["devices"] == DEVICES and out["platform"] == "cpu"
    assert out["count"] == 6


def test_items_padded_and_placed_on_the_frames_axis(four_devices):
    out, _ = four_devices
    assert out["padded_count"] == 8
    assert out["mask"] == [True] * 6 + [False] * 2
    assert out["leaf_spec"] == ["frames"]
    assert out["leaf_devices"] == DEVICES
    assert out["shard_rows"] == [2]  # each device holds its own block of 8 / 4 items
    assert out["padding_is_last_item"] <= RENDER_ATOL


def test_sharded_render_matches_one_device(four_devices):
    out, _ = four_devices
    assert out["render_shape"] == [6, 48, 48, 3]
    assert out["render_maxdiff"] <= RENDER_ATOL
    assert out["batches"] == 2  # 8 padded items, one per device per batch
    assert out["batched_maxdiff"] <= RENDER_ATOL


def test_sharded_residual_is_the_unsharded_one_then_zeros(four_devices):
    out, _ = four_devices
    full, real = out["residual_size"]
    assert real == 6 * 48 * 48 * 3 and full == 8 * 48 * 48 * 3
    assert out["residual_maxdiff"] <= RENDER_ATOL
    assert out["residual_padding_max"] == 0.0


def test_sharded_fit_matches_one_device(four_devices):
    out, _ = four_devices
    one, sharded = out["fits"]["one"], out["fits"]["sharded"]
    assert one["extra"] == {}                      # devices=1: no mesh, today's fit
    assert sharded["extra"] == {"devices": DEVICES}  # the default takes every device
    assert one["converged"] and sharded["converged"]
    assert one["num_residuals"] == sharded["num_residuals"] == 6 * 48 * 48 * 3
    for k, v in one["params_fit"].items():
        np.testing.assert_allclose(sharded["params_fit"][k], v, rtol=PARAM_RTOL, err_msg=k)
    np.testing.assert_allclose(sharded["singular_values"], one["singular_values"], rtol=1e-3)
    assert sharded["max_relative_error"] < 1e-3
    # progress arrives once per step, in order, without ordered effects (single-device only)
    assert out["progress_steps"] == list(range(1, sharded["num_steps"] + 1))


def test_render_cli_batches_frames_across_devices(four_devices):
    out, stdout = four_devices
    assert out["cli_rc"] == 0
    assert out["cli_shape"] == [3, 48, 48, 3]
    assert out["cli_maxdiff"] <= CLI_ATOL
    assert "on 3 devices" in stdout  # 3 frames: the fourth device would render padding only


# --- in this process (one device) ----------------------------------------------------------

def test_one_device_means_no_mesh():
    if len(jax.devices()) != 1:
        pytest.skip("this process has several devices")
    assert len(frame_devices(None, 6)) == 1
    assert len(frame_devices(1, 6)) == 1


def test_frame_devices_choices_and_errors():
    devs = jax.devices()
    assert frame_devices(None) == list(devs)
    assert frame_devices([devs[0]], 6) == [devs[0]]
    assert len(frame_devices(None, 0)) == 1
    for bad in (0, len(devs) + 1, "all", True, [], [devs[0], devs[0]]):
        with pytest.raises(ValueError):
            frame_devices(bad)


def test_pad_items_repeats_the_last_item():
    tree = {"a": jnp.arange(6.0), "b": jnp.arange(12.0).reshape(6, 2), "none": None}
    padded, mask = pad_items(tree, 4)
    assert padded["none"] is None
    np.testing.assert_array_equal(padded["a"], [0, 1, 2, 3, 4, 5, 5, 5])
    np.testing.assert_array_equal(padded["b"][6:], [[10, 11], [10, 11]])
    np.testing.assert_array_equal(mask, [1, 1, 1, 1, 1, 1, 0, 0])
    same, mask = pad_items(tree, 3)
    assert same["a"].shape == (6,) and mask.all()
