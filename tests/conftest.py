import os

import jax
import pytest


def pytest_configure(config):
    # Strict numerics, as optimistix's tests run: an implicit rank promotion (a [3] vector
    # broadcast against [H, W, 3] without saying so) is an error, here and in the `jsmoke`
    # subprocesses the CLI tests start (they read the environment variable).
    os.environ["JAX_NUMPY_RANK_PROMOTION"] = "raise"
    jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def x64():
    """Run a test in float64 (gradient checks), restoring the setting afterwards."""
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", False)
