"""The code's layout (docs/ARCHITECTURE.md), checked: the GL reference is independent of the
JAX frame pipeline, no private name crosses a module boundary, imports have no cycle, and
the bundled scenes travel with a non-editable install."""

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "jsmoke"

# What the GL reference may import from the library: the scene, the fitted parameters, the
# shared host inputs, the meshes and the cameras (and, through those, their own imports).
GL_MAY_IMPORT = {"_scene", "_params", "_setup", "_mesh", "_camera"}
# The JAX frame pipeline, which must not see the GL package (nor be seen by it).
PIPELINE = {"_frame", "_prepare", "_render", "_fragcache", "_raster", "_splat", "_buckets",
            "_litsum_gpu", "_shading", "_shadow", "_particles", "_fit", "_sharding"}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, top_level_only: bool = False):
    """(target module, imported names) for each relative import of the file, resolved to
    a dotted module name; top_level_only: only module-level statements."""
    tree = ast.parse(path.read_text())
    mod = _module_name(path)
    package = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = []
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.level > 0:
            base = package.split(".")
            if node.level > 1:
                base = base[: -(node.level - 1)]
            target = ".".join(base + ([node.module] if node.module else []))
            names = [a.name for a in node.names]
            if node.module is None:  # from . import _x: the modules themselves
                for n in names:
                    out.append((f"{target}.{n}", []))
            else:
                out.append((target, names))
    return out


def _library_files():
    return sorted(p for p in PKG.rglob("*.py"))


def test_gl_imports_only_scene_setup_params_meshes_cameras():
    for path in (PKG / "gl").glob("*.py"):
        for target, _ in _imports(path):
            if target.startswith("jsmoke.gl"):
                continue
            leaf = target.split(".")[1]
            assert leaf in GL_MAY_IMPORT, f"{path.name} imports {target}"


def test_pipeline_does_not_import_gl():
    for name in PIPELINE:
        for target, _ in _imports(PKG / f"{name}.py"):
            assert not target.startswith("jsmoke.gl"), f"{name} imports {target}"


def test_no_private_name_crosses_a_module():
    for path in _library_files():
        for target, names in _imports(path):
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            assert not private, f"{_module_name(path)} imports {private} from {target}"


def test_no_import_cycle():
    graph = {}
    for path in _library_files():
        graph[_module_name(path)] = {t for t, _ in _imports(path, top_level_only=True)
                                     if t != _module_name(path)}
    state = {}

    def visit(m, stack):
        state[m] = "open"
        for t in graph.get(m, ()):
            if t not in graph:
                continue
            assert state.get(t) != "open", "import cycle: " + " -> ".join(stack + [m, t])
            if t not in state:
                visit(t, stack + [m])
        state[m] = "done"

    for m in graph:
        if m not in state:
            visit(m, [])


def test_layout_checks_can_fail(tmp_path):
    # the checks above read imports correctly: a file with a private cross import and one
    # with a gl import are seen as such
    (tmp_path / "jsmoke").mkdir()
    bad = tmp_path / "jsmoke" / "_x.py"
    bad.write_text("from ._scao import _AREA_EPS\nfrom .gl import GLRenderer\n")
    global ROOT
    old = ROOT
    ROOT = tmp_path
    try:
        got = _imports(bad)
    finally:
        ROOT = old
    assert ("jsmoke._scao", ["_AREA_EPS"]) in got and ("jsmoke.gl", ["GLRenderer"]) in got


@pytest.mark.skipif(not os.environ.get("CI") and not os.environ.get("JSMOKE_TEST_INSTALL"),
                    reason="installs the package into a temporary folder (~20 s); runs in CI "
                           "or with JSMOKE_TEST_INSTALL=1")
def test_non_editable_install_finds_the_bundled_scene(tmp_path):
    # pip install . (no deps: they are this venv's) into a folder, then load and render the
    # default scene from another working directory, with the checkout off sys.path
    # build from a copy: setuptools writes build/ beside the sources it builds
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for name in ("jsmoke", "data"):
        shutil.copytree(ROOT / name, src / name,
                        ignore=shutil.ignore_patterns("__pycache__"))
    target = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                        "--target", str(target), str(src)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    script = ("import jsmoke;"
              "assert 'site' in jsmoke.__file__, jsmoke.__file__;"
              "s = jsmoke.load_scene(None, ['render.width=16', 'render.height=16',"
              " 'smoke.per_slot=2', 'light.shadow_map_size=16', 'render.splat_bound=8']);"
              "print(jsmoke.DEFAULT_SCENE)")
    env = dict(os.environ, PYTHONPATH=str(target))
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       cwd=tmp_path, env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert str(target) in r.stdout
    out = tmp_path / "frame.png"
    r = subprocess.run([sys.executable, "-m", "jsmoke", "render", "-o", str(out),
                        "--set", "render.width=32", "--set", "render.height=32",
                        "--set", "smoke.per_slot=4", "--set", "light.shadow_map_size=32",
                        "--set", "render.splat_bound=24"],
                       capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert out.stat().st_size > 0


def test_rank_promotion_is_strict_in_the_tests():
    # tests/conftest.py makes implicit rank promotion an error, so the library's explicit
    # broadcasts (_camera.lead) stay explicit
    import jax.numpy as jnp
    with pytest.raises(ValueError, match="rank_promotion"):
        jnp.ones(3) + jnp.ones((2, 3))
    assert os.environ["JAX_NUMPY_RANK_PROMOTION"] == "raise"
