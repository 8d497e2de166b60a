import os

import jax
import pytest

# XLA:CPU settings for the suite's compiles, each used where the installed XLA knows it
# (pytest_configure says why each)
_SUITE_XLA_FLAGS = ("--xla_cpu_use_fusion_emitters=false",
                    "--xla_cpu_parallel_codegen_split_count=1")


def _xla_accepts(flags: str) -> bool:
    """Whether a JAX process starts and compiles with XLA_FLAGS=flags."""
    import subprocess
    import sys
    code = "import jax; jax.jit(lambda x: x + 1)(1.0).block_until_ready()"
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    try:
        return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                              timeout=300).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def pytest_configure(config):
    # A compilation cache of the run's own (here and in the CLI subprocesses): programs
    # compiled by other runs, or left half written by a process that was killed, are never
    # read, so a test's outcome does not depend on what ran before it on the machine.
    # Under pytest-xdist each worker process gets a folder of its own inside the run's, so
    # that two processes never write one cache entry at once.
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if "JSMOKE_CACHE_DIR" not in os.environ:
        import tempfile
        os.environ["JSMOKE_CACHE_DIR"] = tempfile.mkdtemp(prefix="jsmoke-test-cache-")
        os.environ["JSMOKE_TEST_CACHE_ROOT"] = os.environ["JSMOKE_CACHE_DIR"]
        config._jsmoke_cache = os.environ["JSMOKE_CACHE_DIR"]
    elif worker and os.environ.get("JSMOKE_TEST_CACHE_ROOT") == os.environ["JSMOKE_CACHE_DIR"]:
        root = os.environ["JSMOKE_CACHE_DIR"]
        os.environ["JSMOKE_CACHE_DIR"] = os.path.join(root, worker)
        os.makedirs(os.environ["JSMOKE_CACHE_DIR"], exist_ok=True)
        # ... except jsmoke's own store of whole executables (`_stored_jit`), which the
        # workers share: its files are written whole (a temporary file renamed into place)
        # under keys that hold nothing of a worker's, so a program one worker compiled the
        # other reads back (112 of the ~630 stored programs were compiled by both). JAX's
        # cache stays per worker: its keys hold its folder's path, and it writes in place.
        from jsmoke._stored_jit import SUBDIR
        shared = os.path.join(root, SUBDIR)
        os.makedirs(shared, exist_ok=True)
        link = os.path.join(os.environ["JSMOKE_CACHE_DIR"], SUBDIR)
        if not os.path.lexists(link):
            os.symlink(shared, link)
    # XLA compiles the suite's CPU programs at LLVM's optimisation level 0: the suite is
    # mostly compiling (every scene setting has programs of its own), and at level 0 it ran
    # 20-40% faster per module, the programs' run time included. The images differ from the
    # default level's by float rounding (4e-5 of values up to 2 in the default frame at 96²),
    # inside every bar; comparisons bit for bit are between programs of one level.
    # JSMOKE_TEST_XLA_OPT=default tests at the level users run; a GPU build is left alone.
    import importlib.metadata
    accelerated = any((d.metadata["Name"] or "").lower().replace("_", "-").startswith(
        ("jax-cuda", "jax-rocm")) for d in importlib.metadata.distributions())
    fast_compile = os.environ.get("JSMOKE_TEST_XLA_OPT", "0") != "default" and not accelerated
    if fast_compile and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   " --xla_backend_optimization_level=0").strip()
    # ... and with XLA:CPU's elemental emitters in place of its newer fusion emitters, which
    # compile slower (the rasteriser: 1.3 s against 0.5 s) and run faster (its G-buffer at
    # 256²: 0.20 s against 0.66 s). At the suite's sizes compiling wins: on the 2-core CPU
    # the whole suite took 731 s against 829 s (worker time 1403 s against 1598 s; the
    # modules that mostly run, the frame loop's and the reference fits', 5-10% slower).
    # The programs round differently, so bit-for-bit comparisons are between runs of one
    # program. ... and with each program's code generated as one LLVM module, not split
    # for threads to compile side by side: the workers keep every core busy already, and
    # the split's overhead was a sixth of a module's CPU time (test_opacity, one process:
    # 61-63 s user time against 76 s, wall 59-61 s against 68-69 s).
    # Each only where this XLA knows the flag (an unknown one aborts the process): probed
    # in the process that starts the workers, whose environment they inherit.
    if fast_compile:
        have = os.environ.get("XLA_FLAGS", "")
        extra = [f for f in _SUITE_XLA_FLAGS if f.split("=")[0] not in have]
        join = lambda fs: " ".join([have] + fs).strip()
        if extra and _xla_accepts(join(extra)):
            os.environ["XLA_FLAGS"] = join(extra)
        elif extra:        # one at a time: keep those this XLA knows
            known = [f for f in extra if _xla_accepts(join([f]))]
            if known:
                os.environ["XLA_FLAGS"] = join(known)
    # Strict numerics, as optimistix's tests run: an implicit rank promotion (a [3] vector
    # broadcast against [H, W, 3] without saying so) is an error, here and in the `jsmoke`
    # subprocesses the CLI tests start (they read the environment variable).
    os.environ["JAX_NUMPY_RANK_PROMOTION"] = "raise"
    jax.config.update("jax_numpy_rank_promotion", "raise")


def pytest_xdist_auto_num_workers(config):
    """Workers for `-n auto`: one a core, at most 4. Each worker mostly compiles (one core
    a compile) and runs its programs on every core, and holds its own JAX and GL state, so
    more workers than that buy little and cost memory."""
    return max(1, min(len(os.sched_getaffinity(0)), 4))


def pytest_unconfigure(config):
    path = getattr(config, "_jsmoke_cache", None)
    if path:
        import shutil
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module. XLA:CPU maps each executable's
    code and data as three memory mappings, and the whole suite compiles thousands of
    programs: kept to the end, they pass Linux's default vm.max_map_count (65530) and a
    later compile fails inside XLA (a segfault or an abort), far from its cause."""
    yield
    jax.clear_caches()
    from jsmoke import _stored_jit
    _stored_jit.clear()


@pytest.fixture
def x64():
    """Run a test in float64 (gradient checks), restoring the setting afterwards."""
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", False)


@pytest.fixture(scope="module")
def gl():
    """A GL renderer for a module's tests (a module may define its own); skipped with the
    reason where no OpenGL context can be made, failed under CI=true, where GL must run."""
    from jsmoke.gl import GLRenderer, gl_available
    ok, why = gl_available()
    if not ok:
        in_ci = os.environ.get("CI", "").lower() == "true"
        (pytest.fail if in_ci else pytest.skip)(f"no OpenGL context: {why}")
    r = GLRenderer()
    yield r
    r.release()
