"""What each of jaxmb's speed devices pays: solve_batch with the device on and off, in one run.

A speed device (see jaxmb/_speed.py and docs/performance.md) is code that exists only for speed
and never changes a result. For each problem of benchmarks/newton.py this script runs the same
batch with the device on and with it off (``JAXMB_DISABLE=<device>``), the two taking turns for
``--rounds`` rounds (after one untimed call of each, which compiles it), and prints the median
time of each, their ratio (off / on: what the device pays; above 1 it pays) and how the
results agree: the same bits, or the same statuses and iteration counts with q within so many
units of rounding, or DIFFER. ``all`` turns every device off
at once. The ``queue`` device works over several devices: it is measured in a child process
that sees four forced CPU devices (XLA_FLAGS=--xla_force_host_platform_device_count=4) with
``solve_batch(devices="all")``.

Usage:
  python benchmarks/devices.py                       # every device, every problem
  python benchmarks/devices.py --devices buffering --problems seed_task4 --rounds 21
  python benchmarks/devices.py --quick               # small batches, a minute or so

On Linux the script runs itself again with glibc's malloc told to keep freed memory
(GLIBC_TUNABLES, as benchmarks/ab_solve.py does): two programs taking turns otherwise move
glibc's mmap threshold back and forth, which made two copies of the same code differ by up to
1.6x.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

TUNABLES = "glibc.malloc.mmap_threshold=1073741824:glibc.malloc.trim_threshold=4294967296"
HERE = os.path.dirname(os.path.abspath(__file__))
PROBLEMS = ("seed_task4", "slider_crank", "chain10", "chain30")
BATCH = {"seed_task4": 100_000, "slider_crank": 100_000, "chain10": 10_000, "chain30": 10_000}
QUICK = {"seed_task4": 20_000, "slider_crank": 20_000, "chain10": 2_000, "chain30": 1_000}
ONE_DEVICE = ("buffering", "threads", "xla_options", "all")
DEVICES = ONE_DEVICE + ("queue",)


def _measure(key, device, B, rounds, devices_arg):
    """(median time on, median time off, agreement) for one problem and device."""
    import jax
    import numpy as np

    sys.path.insert(0, HERE)
    from _problems import problems

    import jaxmb

    prob = problems()[key]
    q0s = prob.guesses(B, np.random.default_rng(0))

    def call(disable):
        os.environ["JAXMB_DISABLE"] = disable
        try:
            return jax.block_until_ready(jaxmb.solve_batch(
                prob.model.constraints, q0s, prob.t, prob.model.params, atol=1e-10, rtol=0.0,
                max_steps=50, devices=devices_arg))
        finally:
            os.environ["JAXMB_DISABLE"] = ""

    variants = {"on": "", "off": device}
    outs = {name: call(d) for name, d in variants.items()}  # compiles each
    times = {name: [] for name in variants}
    for r in range(rounds):
        order = list(variants) if r % 2 == 0 else list(variants)[::-1]
        for name in order:
            t0 = time.perf_counter()
            outs[name] = call(variants[name])
            times[name].append(time.perf_counter() - t0)
    return float(np.median(times["on"])), float(np.median(times["off"])), \
        _agreement(outs["on"], outs["off"])


def _agreement(a, b):
    """How the two results agree: "bits" when every field is the same, else the largest
    difference in q in units of rounding (where statuses and iteration counts are equal), or
    "DIFFER" when a status or an iteration count differs."""
    import numpy as np

    if not (np.array_equal(np.asarray(a.status), np.asarray(b.status))
            and np.array_equal(np.asarray(a.steps), np.asarray(b.steps))):
        return "DIFFER"
    qa, qb = np.asarray(a.q), np.asarray(b.q)
    if np.array_equal(qa, qb, equal_nan=True):
        return "bits"
    ok = np.isfinite(qa) & np.isfinite(qb)
    ulps = np.abs(qa - qb)[ok] / (np.finfo(qa.dtype).eps * np.maximum(1.0, np.abs(qa[ok])))
    return f"q to {float(ulps.max()):.2g} ulp"


def _child(args):
    out = {}
    for key in args.problems:
        B = (QUICK if args.quick else BATCH)[key]
        out[key] = _measure(key, "queue", B, args.rounds, "all")
    print(json.dumps(out))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=PROBLEMS)
    ap.add_argument("--devices", nargs="+", default=list(DEVICES), choices=DEVICES)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--quick", action="store_true", help="small batches, 5 rounds")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.quick:
        args.rounds = min(args.rounds, 5)
    if sys.platform.startswith("linux") and "GLIBC_TUNABLES" not in os.environ:
        os.execve(sys.executable, [sys.executable, *sys.argv],
                  dict(os.environ, GLIBC_TUNABLES=TUNABLES))
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.child:
        return _child(args)
    from importlib.metadata import version

    print(f"jax {jax.__version__}, jaxlib {version('jaxlib')}; {jax.devices()[0].platform}, "
          f"{os.cpu_count()} CPU cores; float64; median of {args.rounds} rounds taking turns",
          flush=True)
    rows = []
    for device in args.devices:
        if device == "queue":
            env = dict(os.environ, JAX_PLATFORMS="cpu",
                       XLA_FLAGS="--xla_force_host_platform_device_count=4")
            cmd = [sys.executable, os.path.abspath(__file__), "--child", "--rounds",
                   str(args.rounds), "--problems", *args.problems] + (
                ["--quick"] if args.quick else [])
            res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            got = json.loads(res.stdout.strip().splitlines()[-1])
            for key in args.problems:
                rows.append((device, key, *got[key]))
                _print(rows[-1])
            continue
        for key in args.problems:
            B = (QUICK if args.quick else BATCH)[key]
            rows.append((device, key, *_measure(key, device, B, args.rounds, None)))
            _print(rows[-1])
    print()
    print("| device | problem | on (ms) | off (ms) | off / on | results |")
    print("| --- | --- | --: | --: | --: | --- |")
    for device, key, on, off, same in rows:
        print(f"| {device} | {key} | {1e3 * on:.1f} | {1e3 * off:.1f} | {off / on:.2f}x | "
              f"{same} |")


def _print(row):
    device, key, on, off, same = row
    print(f"  {device:>12} {key:>13}: on {1e3 * on:8.1f} ms, off {1e3 * off:8.1f} ms, "
          f"off/on {off / on:.2f}x, results: {same}", flush=True)


if __name__ == "__main__":
    main()
