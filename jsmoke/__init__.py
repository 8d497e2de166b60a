"""jsmoke: real-time smoke with external shadows and SCAO (after C. J. Bass, "No Fire
Without Smoke", Coventry 2010), differentiable in JAX, with a moderngl reference path.

The public names below are imported on first use (PEP 562), so that `import jsmoke` and
the `jsmoke` command start without importing JAX until a command needs it (and an
interrupt during that import is the command's to report)."""

from importlib import import_module
from typing import TYPE_CHECKING

_EXPORTS = {
    "read_params_file": "._scene",
    "MeshArrays": "._scene",
    "save_image": "._io",
    "View": "._camera",
    "make_view": "._camera",
    "fit": "._fit",
    "FrameData": "._frame",
    "Layout": "._frame",
    "Prepared": "._frame",
    "RenderConfig": "._frame",
    "resolve_layout": "._frame",
    "SceneMesh": "._mesh",
    "load_meshes": "._mesh",
    "PARAM_NAMES": "._params",
    "ParamError": "._params",
    "Params": "._params",
    "ParticleState": "._particles",
    "make_consts": "._particles",
    "simulate": "._particles",
    "step": "._particles",
    "prepare": "._prepare",
    "render": "._render",
    "render_jit": "._render",
    "render_stack_jit": "._render",
    "smoke_layer": "._render",
    "FitResult": "._report",
    "DEFAULT_SCENE": "._scene",
    "Scene": "._scene",
    "SceneError": "._scene",
    "load_scene": "._scene",
    "draw_noise": "._setup",
    "render_sharded": "._sharding",
    "shard_frames": "._sharding",
    "FootprintError": "._splat",
}

__all__ = sorted(_EXPORTS)
__version__ = "0.1.0"


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'jsmoke' has no attribute {name!r}")
    value = getattr(import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(list(globals()) + __all__)


if TYPE_CHECKING:  # the same names, for type checkers and editors
    from ._camera import View as View
    from ._camera import make_view as make_view
    from ._fit import fit as fit
    from ._frame import FrameData as FrameData
    from ._frame import Layout as Layout
    from ._frame import Prepared as Prepared
    from ._frame import RenderConfig as RenderConfig
    from ._frame import resolve_layout as resolve_layout
    from ._io import save_image as save_image
    from ._mesh import SceneMesh as SceneMesh
    from ._mesh import load_meshes as load_meshes
    from ._params import PARAM_NAMES as PARAM_NAMES
    from ._params import ParamError as ParamError
    from ._params import Params as Params
    from ._particles import ParticleState as ParticleState
    from ._particles import make_consts as make_consts
    from ._particles import simulate as simulate
    from ._particles import step as step
    from ._prepare import prepare as prepare
    from ._render import render as render
    from ._render import render_jit as render_jit
    from ._render import render_stack_jit as render_stack_jit
    from ._render import smoke_layer as smoke_layer
    from ._report import FitResult as FitResult
    from ._scene import DEFAULT_SCENE as DEFAULT_SCENE
    from ._scene import MeshArrays as MeshArrays
    from ._scene import Scene as Scene
    from ._scene import SceneError as SceneError
    from ._scene import load_scene as load_scene
    from ._scene import read_params_file as read_params_file
    from ._setup import draw_noise as draw_noise
    from ._sharding import render_sharded as render_sharded
    from ._sharding import shard_frames as shard_frames
    from ._splat import FootprintError as FootprintError
