"""The Newton kernel of the working tree against that of another revision, in one process.

On a shared machine the speed drifts by tens of per cent between minutes, so two processes
run one after the other (or alternating) cannot tell a 10 % change from the drift. This script
imports a second copy of the package, as it was at ``--against`` (``git archive`` into a
temporary directory, imported as ``jaxmb_ab``), jit-compiles both kernels on the same chunk of
each problem's guesses (as many as solve_batch puts in a chunk), runs each chunk to the end,
and alternates the two (taking turns at going first) for ``--rounds`` rounds. It prints the
medians, their ratio (working tree / other), and whether the two kernels' results are the
same bits.

Usage:
  python benchmarks/ab_kernel.py --against HEAD~1
  python benchmarks/ab_kernel.py --against main --problems slider_crank --rounds 30
  python benchmarks/ab_kernel.py --against HEAD --constant-t   # t as a literal under the jit
  python benchmarks/ab_kernel.py --against c90dbf8 --compile --method handoff --rounds 24

On Linux the script runs itself again with glibc's malloc told to keep freed memory
(GLIBC_TUNABLES mmap_threshold and trim_threshold at 1 and 4 GiB): two executables taking
turns otherwise move glibc's dynamic mmap threshold back and forth, and one of them can land
in a mode where its temporary buffers are mapped afresh at every call. Without it two copies
of the same code differed by up to 1.6x on the slider-crank; with it by 0-4 % (13 % once on
the 10-link loop).

``--constant-t`` closes over t instead of passing it as an argument, as a user's jit around
solve_batch with a literal time does; C's transcendental functions are then not buffered
(see jaxmb/newton/_program.py). ``--batch B`` times whole ``solve_batch`` calls on B guesses
instead (with ``--threads``; the scheduler, host work included), each package's own.
``--compile`` times tracing, lowering and compiling each kernel from nothing instead (JAX's
caches cleared before each), taking turns. Needs git and a checkout of the repository.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _problems import problems  # noqa: E402
from _revision import extract_revision  # noqa: E402

PROBLEMS = ("seed_task4", "slider_crank", "chain10", "chain30")
COPY = "jaxmb_ab"
WORKING = "jaxmb_wt"


def import_revision(rev: str, where: str):
    """The package as it was at ``rev``, imported under the name jaxmb_ab."""
    extract_revision(rev, where)
    os.rename(os.path.join(where, "jaxmb"), os.path.join(where, COPY))
    return importlib.import_module(COPY)


def import_working_tree(where: str):
    """The working tree's package, copied and imported under the name jaxmb_wt, so that both
    kernels come from copies imported the same way."""
    import shutil

    shutil.copytree(os.path.join(os.path.dirname(HERE), "jaxmb"), os.path.join(where, WORKING),
                    ignore=shutil.ignore_patterns("__pycache__"))
    return importlib.import_module(WORKING)


def _run_lanes(pkg, model, q0s, t, method):
    """``pkg``'s kernel as a function of (state, t) that runs a chunk to the end, and the state
    of the chunk ``q0s``."""
    K = importlib.import_module(pkg.__name__ + ".newton._kernel")
    cons, params = model.constraints, model.params
    solver = pkg.solvers.select(cons, q0s[0], t, params)
    opts = K.Options(max_iter=50, method=method)
    atol, rtol = K.resolve_tolerances(q0s.dtype, 1e-10, 0.0)

    def run(st, t_):
        return K.run_lanes(cons, solver, opts, st, t_, params, atol, rtol, 0)

    return run, K.init_state(q0s, opts)


def kernel(pkg, model, q0s, t, method, constant_t):
    """A call of ``pkg``'s kernel running the chunk ``q0s`` to the end, and the arrays of its
    result to compare."""
    run, state = _run_lanes(pkg, model, q0s, t, method)
    if constant_t:
        fn = jax.jit(lambda st: run(st, t))
        return lambda: fn(state)[:-1]
    fn = jax.jit(run)
    t_arg = jnp.asarray(t, q0s.dtype)
    return lambda: fn(state, t_arg)[:-1]


def compile_time(pkg, model, q0s, t, method):
    """A function that traces, lowers and compiles ``pkg``'s kernel for the chunk ``q0s`` from
    nothing (JAX's caches cleared, a new jit, the package's compiler options) and returns
    (seconds to trace and lower, seconds to compile)."""
    C = importlib.import_module(pkg.__name__ + "._compile")
    run, state = _run_lanes(pkg, model, q0s, t, method)
    t_arg = jnp.asarray(t, q0s.dtype)

    def once():
        jax.clear_caches()
        fn = jax.jit(lambda st, t_: run(st, t_), compiler_options=C.kernel_options())
        start = time.perf_counter()
        lowered = fn.lower(state, t_arg)
        mid = time.perf_counter()
        lowered.compile()
        return mid - start, time.perf_counter() - mid

    return once


def batch(pkg, model, q0s, t, method, threads):
    """A ``solve_batch`` call of ``pkg`` on the host array ``q0s``, and its result's arrays."""
    method = "auto" if method == "handoff" else method

    def call():
        sol = pkg.solve_batch(model.constraints, q0s, t, model.params, method=method,
                              threads=threads)
        return sol.q, sol.status, sol.iterations, sol.residual_norm

    return call


TUNABLES = "glibc.malloc.mmap_threshold=1073741824:glibc.malloc.trim_threshold=4294967296"


def main(argv=None):
    if sys.platform.startswith("linux") and "GLIBC_TUNABLES" not in os.environ:
        os.execve(sys.executable, [sys.executable, *sys.argv],
                  dict(os.environ, GLIBC_TUNABLES=TUNABLES))
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", required=True, help="the git revision to compare with")
    ap.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=PROBLEMS)
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--method", default="newton", choices=("newton", "handoff", "lm"))
    ap.add_argument("--constant-t", action="store_true")
    ap.add_argument("--batch", type=int, default=0,
                    help="time solve_batch on this many guesses instead of one chunk")
    ap.add_argument("--threads", type=int, default=None, help="solve_batch's threads")
    ap.add_argument("--compile", action="store_true",
                    help="time tracing, lowering and compiling the kernels instead")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as where:
        sys.path.insert(0, where)
        other = import_revision(args.against, where)
        jaxmb = import_working_tree(where)
        from jaxmb_wt.newton._scheduler import DEFAULT_MEMORY, lanes_per_chunk

        what = ("trace, lower and compile of the kernel" if args.compile
                else f"solve_batch of {args.batch:,} guesses, threads={args.threads}"
                if args.batch else "the chunk run to the end")
        print(f"working tree against {args.against}; {args.rounds} rounds, {what}")
        for key in args.problems:
            prob = problems(jaxmb)[key]
            if args.batch:
                lanes = args.batch
                q0s = np.asarray(prob.guesses(lanes, np.random.default_rng(0)))
                calls = {name: batch(pkg, problems(pkg)[key].model, q0s, prob.t, args.method,
                                     args.threads)
                         for name, pkg in (("new", jaxmb), ("old", other))}
            else:
                solver = jaxmb.solvers.select(prob.model.constraints,
                                              jnp.asarray(prob.model.q0), prob.t,
                                              prob.model.params)
                lanes = lanes_per_chunk(solver, 8, DEFAULT_MEMORY)  # solve_batch's chunk size
                q0s = jnp.asarray(prob.guesses(lanes, np.random.default_rng(0)))
                if args.compile:
                    _compare_compiles(prob.name, lanes, args.rounds, {
                        name: compile_time(pkg, problems(pkg)[key].model, q0s, prob.t,
                                           args.method)
                        for name, pkg in (("new", jaxmb), ("old", other))})
                    continue
                calls = {name: kernel(pkg, problems(pkg)[key].model, q0s, prob.t,
                                      args.method, args.constant_t)
                         for name, pkg in (("new", jaxmb), ("old", other))}
            outs = {name: jax.block_until_ready(call()) for name, call in calls.items()}
            same = all(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
                       for a, b in zip(jax.tree_util.tree_leaves(outs["new"]),
                                       jax.tree_util.tree_leaves(outs["old"]), strict=True))
            times = {name: [] for name in calls}
            for i in range(args.rounds):
                for name in (("new", "old") if i % 2 == 0 else ("old", "new")):
                    call = calls[name]
                    t0 = time.perf_counter()
                    jax.block_until_ready(call())
                    times[name].append(time.perf_counter() - t0)
            new, old = (float(np.median(times[n])) for n in ("new", "old"))
            size = f"{lanes:,} guesses" if args.batch else f"{lanes} lanes"
            print(f"  {prob.name:>24} ({size}): new {new * 1e3:7.2f} ms, "
                  f"old {old * 1e3:7.2f} ms, new / old {new / old:.2f}; "
                  f"results {'bitwise the same' if same else 'DIFFER'}", flush=True)


def _compare_compiles(name, lanes, rounds, fns):
    """Medians and minima of both kernels' trace+lower and compile times (``fns``: new and
    old, see :func:`compile_time`), taking turns."""
    times = {side: [] for side in fns}
    for i in range(rounds):
        for side in (("new", "old") if i % 2 == 0 else ("old", "new")):
            times[side].append(fns[side]())
    out = []
    for side in ("new", "old"):
        a = np.asarray(times[side])
        out.append(f"{side} trace+lower {np.median(a[:, 0]):.3f} s (min {a[:, 0].min():.3f}), "
                   f"compile {np.median(a[:, 1]):.3f} s (min {a[:, 1].min():.3f})")
    print(f"  {name:>24} ({lanes} lanes): " + "; ".join(out), flush=True)


if __name__ == "__main__":
    main()
