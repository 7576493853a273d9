"""Throughput of jaxmb.solve_batch against the number of devices and the batch size.

The system is the seed's task 4 (n = 2) from uniform random guesses (r in [-10, 10],
phi in [-pi, pi]), float64, default tolerances.

  python benchmarks/scaling.py                      # devices 1, 2, 4 (forced CPU devices) and
                                                    # batch sizes 1e3 .. 1e7 on one device
  python benchmarks/scaling.py --devices 1 2 --sizes 1e3 1e5
  python benchmarks/scaling.py --platform gpu       # the real devices of this machine

On a CPU host, "devices" are XLA's forced host devices (--xla_force_host_platform_device_count),
so each count runs in a fresh process; they share the host's cores, which bounds the speed-up
by the number of cores. Compile time (the first call) is reported apart; every timing is the
best of --repeats calls with block_until_ready.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def _worker(args):
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import jaxmb

    m = jaxmb.models.seed_task4()
    devices = jax.devices()
    if args.n_devices:
        devices = devices[: args.n_devices]
    rows = []
    for B in args.sizes:
        B = int(float(B))
        rng = np.random.default_rng(0)
        q0s = np.column_stack([rng.uniform(-10, 10, B), rng.uniform(-np.pi, np.pi, B)])

        def run(q0s=q0s):
            s = jaxmb.solve_batch(m.constraints, q0s, params=m.params,
                                  devices=devices if len(devices) > 1 else None)
            jax.block_until_ready(s.q)
            return s

        t0 = time.perf_counter()
        run()
        first = time.perf_counter() - t0
        best = float("inf")
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            s = run()
            best = min(best, time.perf_counter() - t0)
        rows.append(dict(devices=len(devices), batch=B, wall_s=best,
                         compile_s=max(first - best, 0.0), solves_per_s=B / best,
                         converged=float(np.mean(np.asarray(s.ok)))))
        print(json.dumps(rows[-1]), flush=True)
    kind = f"{devices[0].device_kind} ({devices[0].platform})"
    print("RESULT " + json.dumps(dict(device=kind, rows=rows)), flush=True)


def _spawn(n_devices, sizes, repeats, platform):
    env = dict(os.environ)
    if platform == "cpu":
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                            f" --xla_force_host_platform_device_count={n_devices}").strip()
        env["JAX_PLATFORMS"] = "cpu"
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--n-devices", str(n_devices),
           "--repeats", str(repeats), "--sizes", *map(str, sizes)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    line = [ln for ln in out.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def _fmt(x):
    return f"{x / 1e6:.2f}M" if x >= 1e6 else f"{x / 1e3:.1f}k"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", nargs="+", type=int, default=[1, 2, 4])
    ap.add_argument("--device-batch", type=float, default=1e6,
                    help="batch size for the device sweep (default 1e6)")
    ap.add_argument("--sizes", nargs="+", default=["1e3", "1e4", "1e5", "1e6", "1e7"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--platform", default="cpu", choices=["cpu", "gpu"])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--n-devices", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return _worker(args)

    dev_rows = []
    device = None
    for d in args.devices:
        res = _spawn(d, [args.device_batch], args.repeats, args.platform)
        device = res["device"]
        dev_rows += res["rows"]
    size_res = _spawn(1, args.sizes, args.repeats, args.platform)
    lines = [f"Device: {device}, {os.cpu_count()} CPU cores. Seed task 4 (n = 2), float64.", "",
             f"Throughput against devices (B = {int(args.device_batch):,}):", "",
             "| devices | solves/s | speed-up | converged | compile s |",
             "| --- | --- | --- | --- | --- |"]
    base = dev_rows[0]["solves_per_s"] if dev_rows else 1.0
    for r in dev_rows:
        lines.append(f"| {r['devices']} | {_fmt(r['solves_per_s'])} | "
                     f"{r['solves_per_s'] / base:.2f}x | {100 * r['converged']:.2f}% | "
                     f"{r['compile_s']:.2f} |")
    lines += ["", "Throughput against batch size (1 device):", "",
              "| batch | wall s | solves/s | converged | compile s |",
              "| --- | --- | --- | --- | --- |"]
    for r in size_res["rows"]:
        lines.append(f"| {r['batch']:,} | {r['wall_s']:.3f} | {_fmt(r['solves_per_s'])} | "
                     f"{100 * r['converged']:.2f}% | {r['compile_s']:.2f} |")
    md = "\n".join(lines)
    print(md)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "scaling.json"), "w") as fh:
        json.dump(dict(device=device, devices=dev_rows, sizes=size_res["rows"]), fh, indent=2)
    with open(os.path.join(args.out, "scaling.md"), "w") as fh:
        fh.write(md + "\n")


if __name__ == "__main__":
    main()
