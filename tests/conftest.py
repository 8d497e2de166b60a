import jax
import pytest


@pytest.fixture
def x64():
    """Run a test in float64 (gradient checks), restoring the setting afterwards."""
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", False)
