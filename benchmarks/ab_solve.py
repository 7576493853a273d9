"""solve_batch of the working tree against that of another revision, in one process.

On a shared machine the speed drifts by tens of per cent between minutes, so two processes
run one after the other (or alternating) cannot tell a 10 % change from the drift. This script
imports a second copy of the package, as it was at ``--against`` (``git archive`` into a
temporary directory, imported as ``jaxmb_ab``), beside a copy of the working tree (as
``jaxmb_wt``), calls both copies' ``solve_batch`` on the same guesses of each problem of
benchmarks/newton.py (its batch sizes, default options, ``atol=1e-10``, ``rtol=0``,
``max_iter=50``), once untimed (the compile) and then taking turns (each going first in every
other round) for ``--rounds`` rounds. It prints the medians, their ratio (working tree /
other: below 1 the working tree is faster) and whether the two results are the same bits.
Only the public API is used, so any two revisions compare.

Usage:
  python benchmarks/ab_solve.py --against HEAD~1
  python benchmarks/ab_solve.py --against main --problems slider_crank --rounds 30
  python benchmarks/ab_solve.py --against a30801f --threads 1
  python benchmarks/ab_solve.py --against a30801f --devices 4   # over 4 forced CPU devices

On Linux the script runs itself again with glibc's malloc told to keep freed memory
(GLIBC_TUNABLES mmap_threshold and trim_threshold at 1 and 4 GiB): two programs taking turns
otherwise move glibc's dynamic mmap threshold back and forth, and one of them can land in a
mode where its temporary buffers are mapped afresh at every call. Without it two copies of the
same code differed by up to 1.6x on the slider-crank; with it by 0-4 %. Check the tool on your
machine with ``--against HEAD`` (no change) first. Needs git and a checkout of the repository.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import os
import shutil
import sys
import tempfile
import time

TUNABLES = "glibc.malloc.mmap_threshold=1073741824:glibc.malloc.trim_threshold=4294967296"
HERE = os.path.dirname(os.path.abspath(__file__))
PROBLEMS = ("seed_task4", "slider_crank", "chain10", "chain30")
BATCH = {"seed_task4": 100_000, "slider_crank": 100_000, "chain10": 10_000, "chain30": 10_000}


def main(argv=None):
    if sys.platform.startswith("linux") and "GLIBC_TUNABLES" not in os.environ:
        os.execve(sys.executable, [sys.executable, *sys.argv],
                  dict(os.environ, GLIBC_TUNABLES=TUNABLES))
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", required=True, help="the git revision to compare with")
    ap.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=PROBLEMS)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--batch", type=int, default=None, help="one batch size for every problem")
    ap.add_argument("--threads", type=int, default=None, help="solve_batch's threads")
    ap.add_argument("--devices", type=int, default=None,
                    help="solve_batch(devices='all') over this many forced CPU devices")
    args = ap.parse_args(argv)
    if args.devices:
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"
        os.environ["JAX_PLATFORMS"] = "cpu"

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    sys.path.insert(0, HERE)
    from _problems import problems
    from _revision import extract_revision

    with tempfile.TemporaryDirectory() as where:
        sys.path.insert(0, where)
        extract_revision(args.against, where)
        os.rename(os.path.join(where, "jaxmb"), os.path.join(where, "jaxmb_ab"))
        shutil.copytree(os.path.join(os.path.dirname(HERE), "jaxmb"),
                        os.path.join(where, "jaxmb_wt"),
                        ignore=shutil.ignore_patterns("__pycache__"))
        packages = {"new": importlib.import_module("jaxmb_wt"),
                    "old": importlib.import_module("jaxmb_ab")}
        print(f"jax {jax.__version__}; working tree against {args.against}; solve_batch, "
              f"threads={args.threads}; median of {args.rounds} rounds taking turns",
              flush=True)
        for key in args.problems:
            B = args.batch or BATCH[key]
            probs = {side: problems(pkg)[key] for side, pkg in packages.items()}
            q0s = np.asarray(probs["new"].guesses(B, np.random.default_rng(0)))

            def call(side, probs=probs, q0s=q0s):
                prob, pkg = probs[side], packages[side]
                # the limit's keyword and the count's field as each side spells them
                limit = "max_steps" if "max_steps" in inspect.signature(
                    pkg.solve_batch).parameters else "max_iter"
                sol = pkg.solve_batch(prob.model.constraints, q0s, prob.t, prob.model.params,
                                      atol=1e-10, rtol=0.0, threads=args.threads,
                                      devices="all" if args.devices else None, **{limit: 50})
                return jax.block_until_ready((sol.q, sol.status, sol[2]))

            outs = {side: call(side) for side in packages}
            same = all(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
                       for a, b in zip(outs["new"], outs["old"], strict=True))
            times = {side: [] for side in packages}
            for i in range(args.rounds):
                for side in (("new", "old") if i % 2 == 0 else ("old", "new")):
                    t0 = time.perf_counter()
                    call(side)
                    times[side].append(time.perf_counter() - t0)
            new, old = (float(np.median(times[s])) for s in ("new", "old"))
            print(f"  {probs['new'].name:>24} ({B:,} guesses): new {new * 1e3:8.2f} ms, "
                  f"old {old * 1e3:8.2f} ms, new / old {new / old:.2f}; results "
                  f"{'bitwise the same' if same else 'DIFFER'}", flush=True)


if __name__ == "__main__":
    main()
