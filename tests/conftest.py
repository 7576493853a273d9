"""Test setup: float64 everywhere, so references can be checked to 1e-12.

The library itself never touches this flag; tests that check float32 behaviour pass
float32 arrays explicitly.
"""

import os

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
# the command line keeps compiled programs on disk by default; the tests that call it in this
# process must not turn that on for the whole test run (tests/test_cli_simulate.py checks it)
os.environ["JAXMB_NO_CACHE"] = "1"


@pytest.fixture
def rng():
    """A fresh, seeded NumPy generator per test, so failures are reproducible."""
    return np.random.default_rng(20261214)
