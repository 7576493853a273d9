"""Test setup: float64 everywhere, so references can be checked to 1e-12, one persistent
compilation cache for the whole run, and XLA's cheaper compile pipeline.

The library itself never touches the float64 flag; tests that check float32 behaviour pass
float32 arrays explicitly. The compilation cache (JAX's own, in a directory of this run) is
shared by the test processes and by the commands and scripts they start, so a program that
one of them compiled is loaded by the others instead of compiled again. A test that checks
the cache itself points ``JAXMB_CACHE_DIR`` somewhere else.

Compiling is most of the suite's time and the programs run briefly, so the tests (and the
processes they start, through the environment) compile with ``jax_disable_most_optimizations``:
about a quarter less compile time, the same results to rounding; the benchmarks, the command
line and users keep XLA's full pipeline.
"""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jaxmb  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_disable_most_optimizations",
                  os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] not in ("0", ""))


def _shared_cache_directory() -> str:
    """A directory shared by every process of this test run (the xdist workers inherit the
    controller's environment), made once."""
    directory = os.environ.get("JAXMB_TEST_CACHE_DIR")
    if not directory:
        directory = tempfile.mkdtemp(prefix="jaxmb-test-cache-")
        os.environ["JAXMB_TEST_CACHE_DIR"] = directory
        atexit.register(shutil.rmtree, directory, True)
    return directory


os.environ["JAXMB_CACHE_DIR"] = _shared_cache_directory()
os.environ.pop("JAXMB_NO_CACHE", None)
jaxmb.enable_compilation_cache(os.environ["JAXMB_CACHE_DIR"])


@pytest.fixture
def rng():
    """A fresh, seeded NumPy generator per test, so failures are reproducible."""
    return np.random.default_rng(20261214)
