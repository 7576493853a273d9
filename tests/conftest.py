"""Test setup: float64 everywhere, so references can be checked to 1e-12, one persistent
compilation cache for the whole run, and XLA's cheaper compile pipeline.

The library itself never touches the float64 flag; tests that check float32 behaviour pass
float32 arrays explicitly. The compilation cache (JAX's own, in a directory of this run) is
shared by the test processes and by the commands and scripts they start, so a program that
one of them compiled is loaded by the others instead of compiled again. A test that checks
the cache itself points ``JAXMB_CACHE_DIR`` somewhere else.

Compiling is most of the suite's time and the programs run briefly, so the tests (and the
processes they start, through the environment) compile with ``jax_disable_most_optimizations``
and, where the installed XLA knows the option, without XLA:CPU's MLIR fusion emitters
(``--xla_cpu_use_fusion_emitters=false``: the older emitters compile in about half the time,
and the programs run faster at this optimization level). The results are the same to rounding;
the benchmarks, the command line and users keep XLA's default pipeline, and
``tests/test_devices.py`` checks jaxmb's own XLA options under it.
"""

import atexit
import os
import shutil
import subprocess
import sys
import tempfile

os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

_CHEAP_EMITTERS = "--xla_cpu_use_fusion_emitters=false"


def _cheap_emitters():
    """Add ``_CHEAP_EMITTERS`` to ``XLA_FLAGS`` where XLA accepts it (an XLA that does not know
    a flag aborts the process, so a child process tries it first) and the flags do not set
    the option already; once per run: the test processes and the ones they start inherit the
    result."""
    if "JAXMB_TEST_XLA_FLAGS" in os.environ:
        os.environ["XLA_FLAGS"] = os.environ["JAXMB_TEST_XLA_FLAGS"]
        return
    given = os.environ.get("XLA_FLAGS", "")
    if _CHEAP_EMITTERS.split("=")[0] not in given:
        flags = (given + " " + _CHEAP_EMITTERS).strip()
        try:
            probe = subprocess.run(
                [sys.executable, "-c", "import jax; jax.numpy.zeros(1).block_until_ready()"],
                env=dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu"),
                capture_output=True, text=True, timeout=120)
            why = (probe.stderr.strip().splitlines() or [""])[-1] if probe.returncode else ""
        except (OSError, subprocess.TimeoutExpired) as err:
            why = f"{type(err).__name__}: {err}"
        if not why:
            os.environ["XLA_FLAGS"] = flags
        else:
            print(f"tests/conftest.py: XLA_FLAGS={flags!r} was refused; the tests compile "
                  f"without {_CHEAP_EMITTERS} ({why})", file=sys.stderr)
    os.environ["JAXMB_TEST_XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "")


_cheap_emitters()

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
