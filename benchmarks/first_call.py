"""What the first solve_batch call of a fresh process costs: cold (an empty compilation cache)
and with a warm persistent cache (`jaxmb.enable_compilation_cache`).

Each measurement runs in a new Python process, which times its first call of solve_batch and
the best of three warm calls after it on the same guesses (`block_until_ready` on the result)
and reports the difference. For each problem: `--runs` processes with an empty cache of their
own ("cold"), one process that fills a shared cache, then `--runs` processes that find it
warm. The guesses and the solver's settings are those of `benchmarks/newton.py`.

    python benchmarks/first_call.py                       # task 4 and the slider-crank
    python benchmarks/first_call.py --problems chain10 --runs 2 --batch 10000
    python benchmarks/first_call.py --against c90dbf8 --runs 8

``--against REV`` runs the package of the working tree and that of revision REV (``git
archive`` into a temporary directory, put first on PYTHONPATH) in processes that take turns,
each version with a cache of its own, and prints both versions' medians: on a shared machine
whose speed drifts between minutes, only such turns can tell a change of a tenth of a second.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _child(key, batch, cache, threads):
    """In the new process: the first call and the best warm call, in seconds."""
    import jax
    import numpy as np
    from newton import MAX_ITER, TOL, problems

    import jaxmb

    if cache:
        jaxmb.enable_compilation_cache(cache)
    prob = problems()[key]
    q0s = jax.numpy.asarray(prob.guesses(batch, np.random.default_rng(0)))

    def run():  # the solve alone: Solution.ok would add an op-by-op compile
        start = time.perf_counter()
        sol = jaxmb.solve_batch(prob.model.constraints, q0s, prob.t, prob.model.params,
                                atol=TOL, rtol=0.0, max_steps=MAX_ITER, threads=threads)
        jax.block_until_ready(sol.q)
        return time.perf_counter() - start

    first = run()
    warm = min(run() for _ in range(3))
    print(json.dumps({"first_s": first, "warm_s": warm}))


def measure(key, batch, cache, threads, package=None):
    """The child's result; ``package``: a directory to import jaxmb from (first on
    PYTHONPATH)."""
    env = dict(os.environ)
    env.pop("JAXMB_NO_CACHE", None)
    if cache is None:
        env["JAXMB_NO_CACHE"] = "1"
    if package is not None:
        env["PYTHONPATH"] = os.pathsep.join(
            [package] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    args = [sys.executable, os.path.abspath(__file__), "--child", key, str(batch), cache or "",
            "" if threads is None else str(threads)]
    done = subprocess.run(args, env=env, check=True, capture_output=True, text=True, cwd=HERE)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _against(args):
    """Cold and warm first calls of the working tree and of ``args.against``, taking turns."""
    import statistics

    from _revision import extract_revision

    with tempfile.TemporaryDirectory() as where:
        versions = {"new": os.path.dirname(HERE),
                    args.against: extract_revision(args.against, where)}
        print(f"the working tree (new) against {args.against}, {args.runs} fresh processes "
              "each, taking turns")
        for key in args.problems:
            with tempfile.TemporaryDirectory() as caches:
                dirs = {v: os.path.join(caches, str(i)) for i, v in enumerate(versions)}
                for v, package in versions.items():  # fills each version's cache
                    measure(key, args.batch, dirs[v], args.threads, package)
                for setting in ("cold cache", "warm cache"):
                    extra = {v: [] for v in versions}
                    for i in range(args.runs):
                        for v in (list(versions) if i % 2 == 0 else list(versions)[::-1]):
                            cache = None if setting == "cold cache" else dirs[v]
                            r = measure(key, args.batch, cache, args.threads, versions[v])
                            extra[v].append(r["first_s"] - r["warm_s"])
                    line = "; ".join(f"{v} median {statistics.median(x):.3f} s "
                                     f"(min {min(x):.3f})" for v, x in extra.items())
                    print(f"  {key:>13} {setting}, first call minus warm: {line}", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", nargs="+", default=["seed_task4", "slider_crank"],
                    choices=["seed_task4", "slider_crank", "chain10", "chain30"])
    ap.add_argument("--batch", type=int, default=100_000)
    ap.add_argument("--runs", type=int, default=3, help="fresh processes per setting")
    ap.add_argument("--threads", type=int, default=None, help="solve_batch's threads=")
    ap.add_argument("--against", default=None,
                    help="a git revision whose package takes turns with the working tree's")
    args = ap.parse_args(argv)
    if args.against:
        _against(args)
        return
    print(f"B = {args.batch:,}, threads = {args.threads or 'default'}; first call minus the "
          "best warm call, each in a fresh process")
    for key in args.problems:
        cold = [measure(key, args.batch, None, args.threads) for _ in range(args.runs)]
        with tempfile.TemporaryDirectory() as cache:
            measure(key, args.batch, cache, args.threads)  # fills the cache
            warm = [measure(key, args.batch, cache, args.threads) for _ in range(args.runs)]
        for name, rows in (("cold cache", cold), ("warm cache", warm)):
            extra = ", ".join(f"{r['first_s'] - r['warm_s']:.3f}" for r in rows)
            best = min(r["warm_s"] for r in rows)
            print(f"  {key:>13} {name}: first call costs {extra} s more "
                  f"(warm call {best * 1e3:.0f} ms)")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        sys.path.insert(0, HERE)
        _, _, key, batch, cache, threads = sys.argv
        _child(key, int(batch), cache or None, int(threads) if threads else None)
    else:
        main()
