"""One Newton pass of a chunk, split in two, for every step solver that applies to a problem.

For each problem of ``benchmarks/newton.py`` and each solver ``jaxmb.solvers.select`` can give it
("lu" always; "band", "btf" and "gauss" where the structure allows), at the same noisy guesses
(float64): ``linearize`` (C_q in the solver's own form, with its norms) and ``solve`` (the step
from it), each compiled on its own, in microseconds per lane, best of --repeats calls after a
first call that compiles, with block_until_ready. The steps of every solver are checked against
dense LU's (the same to rounding) before anything is timed.

  python benchmarks/solvers.py                             # every problem, chunks 64 .. 4096
  python benchmarks/solvers.py --problems chain30 --chunks 128 1024
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", nargs="+",
                    default=["seed_task4", "slider_crank", "chain10", "chain30"])
    ap.add_argument("--chunks", type=int, nargs="+", default=[64, 1024, 4096])
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _problems import problems

    from jaxmb import solvers

    def best(fn, *a):
        jax.block_until_ready(fn(*a))
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*a))
            times.append(time.perf_counter() - t0)
        return min(times)

    print(f"Device: {jax.devices()[0].device_kind}; float64; us per lane (best of "
          f"{args.repeats}).\n")
    print("| problem | n | solver | chunk | linearize | solve | pass |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    probs = problems()
    for key in args.problems:
        prob = probs[key]
        model = prob.model
        n = model.q0.size
        cons = model.constraints

        def f(q, cons=cons, model=model, prob=prob):
            return cons(q, prob.t, model.params)

        q1 = jnp.asarray(model.q0)
        names = ["lu"] + [s for s in ("band", "btf", "gauss")
                          if solvers.select(cons, q1, prob.t, model.params, s).name == s]
        built = {s: solvers.select(cons, q1, prob.t, model.params, s) for s in names}
        for B in args.chunks:
            q = jnp.asarray(prob.guesses(B, np.random.default_rng(0)))
            r = jax.vmap(f)(q)
            ref = None
            for name, solver in built.items():
                lin_fn = jax.jit(lambda q_, s=solver: s.linearize(f, q_))
                step_fn = jax.jit(lambda lin, b, s=solver: s.solve(lin, b))
                lin = lin_fn(q)
                dq, singular = step_fn(lin, -r)
                if ref is None:
                    ref = (dq, singular)
                else:
                    scale = float(jnp.max(jnp.abs(ref[0])))
                    diff = float(jnp.max(jnp.abs(dq - ref[0]))) / scale
                    assert diff < 1e-9 and bool(jnp.all(singular == ref[1])), (name, diff)
                tl, ts = best(lin_fn, q), best(step_fn, lin, -r)
                print(f"| {prob.name} | {n} | {name} | {B} | {tl / B * 1e6:.3f} | "
                      f"{ts / B * 1e6:.3f} | {(tl + ts) / B * 1e6:.3f} |", flush=True)


if __name__ == "__main__":
    main()
