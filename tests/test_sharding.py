"""solve_batch over several devices: 4 forced CPU devices, in a separate process so the rest of
the suite keeps its single device."""

import os
import subprocess
import sys

SCRIPT = os.path.join(os.path.dirname(__file__), "scripts", "sharded_solves.py")


def test_sharded_batches_equal_single_device_runs():
    # (the suite's own XLA flags, if any, and four CPU devices)
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, SCRIPT], env=env, capture_output=True, text=True, timeout=600
    )
    lines = proc.stdout.splitlines()
    failed = [line for line in lines if line.startswith("FAIL")]
    assert proc.returncode == 0 and not failed, (
        "\n".join(failed) or proc.stdout[-3000:] + proc.stderr[-3000:]
    )
    assert sum(line.startswith("ok ") for line in lines) >= 20
