"""Test-session setup: float64 everywhere, so references can be checked to 1e-12.

The library itself never touches this flag; tests that check float32 behaviour pass
float32 arrays explicitly.
"""

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def rng():
    """A fresh, seeded NumPy generator per test, so failures are reproducible."""
    return np.random.default_rng(20261214)
