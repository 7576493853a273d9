"""Convergence from poor guesses: jaxmb's methods against scipy and optimistix, in one run.

Each mechanism gets uniform random guesses in a box around the origin, as a new user would
throw at it. Peers:
  jaxmb:newton  jaxmb.solve_batch(method="newton")
  jaxmb:damped  the same with damped=True (Armijo backtracking)
  jaxmb:auto    method="auto", the default: Newton, then Levenberg-Marquardt for the guesses
                Newton gives up on
  jaxmb:lm      method="lm": Levenberg-Marquardt from the start
  scipy:hybr    scipy.optimize.root(method="hybr"), analytic Jacobian (C and jacfwd, each
                jit-compiled), in a Python loop over the first --scipy guesses
  scipy:lm      the same with method="lm" (MINPACK's lmder)
  optx:lm       optimistix.root_find with optimistix.LevenbergMarquardt under jax.vmap and
                jax.jit, max_steps as jaxmb's max_iter

A guess counts as converged when max|C| at the returned point is below 1e-9, checked here for
every peer alike (scipy's "success" and optimistix's "successful" also cover stalls at a local
minimum of |C|), and for jaxmb also its own status says CONVERGED. Times are the best of
--repeats runs after a first run that compiles (reported apart), with block_until_ready;
"conv/s" is converged guesses per second of that time. jaxmb and optimistix solve the whole
batch, scipy its first --scipy guesses (its rates are per guess, so they compare directly).

  python benchmarks/robustness.py                 # four mechanisms, 20,000 guesses each
  python benchmarks/robustness.py --quick         # 2,000 guesses, scipy on 100
Writes benchmarks/results/robustness.json and robustness.md (override with --out).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxmb  # noqa: E402

CHECK = 1e-9
MAX_ITER = 100
PEERS = ["jaxmb:newton", "jaxmb:damped", "jaxmb:auto", "jaxmb:lm", "scipy:hybr", "scipy:lm",
         "optx:lm"]


def mechanisms():
    """(name, model, half-width of the box of guesses)."""
    return [
        ("four-bar", jaxmb.models.four_bar(), 4.0),
        ("slider-crank", jaxmb.models.slider_crank(), 2.0),
        ("spatial slider-crank", jaxmb.models.spatial_slider_crank(), 1.5),
        ("Andrews' squeezer (7 bodies, relative angles)", jaxmb.models.andrews_squeezer(),
         np.pi),
    ]


def residual_max(model, q):
    C = jax.jit(jax.vmap(lambda x: model.constraints(x, 0.0, model.params)))(jnp.asarray(q))
    C = np.asarray(C)
    return np.where(np.all(np.isfinite(C), axis=1), np.max(np.abs(C), axis=1), np.inf)


def run_jaxmb(model, q0s, peer):
    method = peer.split(":")[1]
    kwargs = dict(method="newton", damped=True) if method == "damped" else dict(method=method)
    sols = jaxmb.solve_batch(model.constraints, q0s, 0.0, model.params, max_steps=MAX_ITER,
                             **kwargs)
    sols.q.block_until_ready()
    return np.asarray(sols.q), np.asarray(sols.ok)


def make_scipy(model, method):
    from scipy.optimize import root

    f = jax.jit(lambda q: model.constraints(q, 0.0, model.params))
    J = jax.jit(jax.jacfwd(lambda q: model.constraints(q, 0.0, model.params)))

    def fun(x):
        return np.asarray(f(x)), np.asarray(J(x))

    fun(np.asarray(model.q0))  # compile outside the timing

    def run(q0s):
        q = np.empty_like(q0s)
        for i, x0 in enumerate(q0s):
            with np.errstate(all="ignore"):
                q[i] = root(fun, x0, jac=True, method=method).x
        return q, np.ones(len(q0s), bool)

    return run


def make_optimistix(model):
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)

    def fn(y, args):
        return model.constraints(y, 0.0, args)

    @jax.jit
    def run(q0s, params):
        def one(y0):
            return optx.root_find(fn, solver, y0, params, max_steps=MAX_ITER, throw=False).value

        return jax.vmap(one)(q0s)

    return lambda q0s: (np.asarray(jax.block_until_ready(run(jnp.asarray(q0s),
                                                              model.params))),
                        np.ones(len(q0s), bool))


def timed(run, q0s, repeats):
    t0 = time.perf_counter()
    run(q0s)
    first = time.perf_counter() - t0
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = run(q0s)
        best = min(best, time.perf_counter() - t0)
    return out, best, max(first - best, 0.0)


def bench(name, model, width, B, S, peers, repeats, seed):
    q0s = np.random.default_rng(seed).uniform(-width, width, (B, len(model.q0)))
    rows = {}
    for peer in peers:
        if peer.startswith("scipy"):
            run = make_scipy(model, peer.split(":")[1])
            guesses, reps = q0s[:S], 1
        elif peer == "optx:lm":
            run = make_optimistix(model)
            guesses, reps = q0s, repeats
        else:
            def run(x, peer=peer):
                return run_jaxmb(model, x, peer)

            guesses, reps = q0s, repeats
        (q, ok), wall, compile_s = timed(run, guesses, reps)
        conv = ok & (residual_max(model, q) < CHECK)
        rows[peer] = dict(guesses=len(guesses), converged=float(conv.mean()),
                          wall_s=wall, compile_s=compile_s,
                          converged_per_s=float(conv.sum() / wall))
        print(f"  {name[:28]:>28} {peer:>13}: {100 * conv.mean():5.1f}% converged of "
              f"{len(guesses):,}, {conv.sum() / wall:10,.0f} converged/s, compile "
              f"{compile_s:.2f} s", flush=True)
    return dict(mechanism=name, n=len(model.q0), width=width, batch=B, peers=rows)


def markdown(results, device):
    peers = [p for p in PEERS if any(p in r["peers"] for r in results)]
    lines = [f"Device: {device}. Converged fraction (max|C| < 1e-9) and converged solves per "
             f"second from uniform random guesses; max {MAX_ITER} iterations.", "",
             "| mechanism | n | guesses | " + " | ".join(peers)
             + " | best jaxmb / scipy lm | auto / scipy lm | speed: best jaxmb / best scipy "
               "| speed: auto / optx |",
             "|" + " --- |" * (3 + len(peers) + 4)]
    for r in results:
        P = r["peers"]
        cells = [f"{100 * P[p]['converged']:.1f}% ({_rate(P[p]['converged_per_s'])}/s)"
                 if p in P else "" for p in peers]
        jx = [p for p in P if p.startswith("jaxmb")]
        sc = [p for p in P if p.startswith("scipy")]
        best = max(jx, key=lambda p: P[p]["converged"]) if jx else None

        def pts(a, b, P=P):
            return f"{100 * (P[a]['converged'] - P[b]['converged']):+.1f} pt" \
                if a in P and b in P else ""

        def speed(a, b, P=P):
            return f"{P[a]['converged_per_s'] / P[b]['converged_per_s']:.1f}x" \
                if a in P and b in P and P[b]["converged_per_s"] > 0 else ""

        best_sc = max(sc, key=lambda p: P[p]["converged_per_s"]) if sc else None
        lines.append(f"| {r['mechanism']} | {r['n']} | {r['batch']:,} | " + " | ".join(cells)
                     + f" | {pts(best, 'scipy:lm') if best else ''} | "
                     f"{pts('jaxmb:auto', 'scipy:lm')} | "
                     f"{speed(best, best_sc) if best and best_sc else ''} | "
                     f"{speed('jaxmb:auto', 'optx:lm')} |")
    lines += ["", "scipy runs the first guesses of each batch in a Python loop; jaxmb and "
              "optimistix the whole batch. Compile times are in the JSON file."]
    return "\n".join(lines)


def _rate(x):
    return f"{x / 1e3:.1f}k" if x >= 1e3 else f"{x:.0f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=20_000)
    ap.add_argument("--scipy", type=int, default=300, help="guesses for the scipy peers")
    ap.add_argument("--peers", nargs="+", default=PEERS, choices=PEERS)
    ap.add_argument("--quick", action="store_true", help="2,000 guesses, scipy on 100")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args(argv)
    B, S = (2_000, 100) if args.quick else (args.batch, args.scipy)
    device = f"{jax.devices()[0].device_kind} ({jax.devices()[0].platform}), " \
             f"{os.cpu_count()} CPU cores, {platform.processor() or platform.machine()}"
    print(f"jax {jax.__version__}, jaxmb {jaxmb.__version__}; {device}; float64")
    results = [bench(name, model, width, B, min(S, B), args.peers, args.repeats, args.seed)
               for name, model, width in mechanisms()]
    md = markdown(results, device)
    print()
    print(md)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "robustness.json"), "w") as fh:
        json.dump(dict(device=device, jax=jax.__version__, results=results), fh, indent=2)
    with open(os.path.join(args.out, "robustness.md"), "w") as fh:
        fh.write(md + "\n")


if __name__ == "__main__":
    main()
