"""Batched Newton-Raphson: jaxmb against the alternatives a user would pick, in one run.

Peers, all held to the same stopping rule (max|C| <= 1e-10) and at most 50 iterations:
  scipy     scipy.optimize.root(method="hybr", jac=True) in a Python loop over the guesses, on a
            subsample of the batch; its rate is extrapolated to the whole batch (said so).
  numpy     a hand-vectorised NumPy Newton with a hand-derived Jacobian; it keeps an active set,
            so finished guesses cost nothing.
  optx      optimistix.root_find(optimistix.Newton) under jax.vmap and jax.jit.
  naive     jax.vmap of a lax.while_loop with jax.jacfwd and jnp.linalg.solve.
  numba     the code an expert writes when speed is all that matters: one Newton loop per
            guess that stops when it converges, with a hand-derived Jacobian and the step
            solved the way its structure allows, by hand (task 4's Jacobian is diagonal, the
            slider-crank's block triangular, the loop's a chain closed by one 2x2 system),
            no allocation inside the loop, compiled by numba and run over the cores with
            numba.prange over the guesses (benchmarks/_numba_peer.py; task 4, the
            slider-crank and the 10-link loop; skipped, with a note, when numba is missing).
  jaxmb     jaxmb.solve_batch on one device, its chunks on one host thread per core.
  jaxmb_1   the same with threads=1: one chunk at a time (XLA:CPU then keeps about one core
            busy).
  jaxmb_all jaxmb.solve_batch(devices="all") in a child process started with
            XLA_FLAGS=--xla_force_host_platform_device_count=<2 x cores>, so every core works;
            its compile time includes the child's start.

Every guess's result is checked independently with the NumPy residual; "conv" is the fraction
of guesses at which max|C| <= 1e-9 and the solver itself reported success. Compile time (the
first call) is reported apart from run time: the best of --repeats runs (block_until_ready),
the peers' runs taking turns, so that a change of machine load hits them alike.

Usage:
  python benchmarks/newton.py                 # all four problems
  python benchmarks/newton.py --quick         # small batches, a minute or so
  python benchmarks/newton.py --problems seed_task4 --batch 1000000
Writes benchmarks/results/newton.json and newton.md (override with --out).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _problems import problems  # noqa: E402

import jaxmb  # noqa: E402

TOL = 1e-10
CHECK = 1e-9
MAX_ITER = 50
DEFAULT_BATCH = {"seed_task4": 100_000, "slider_crank": 100_000, "chain10": 10_000,
                 "chain30": 10_000}
QUICK_BATCH = {"seed_task4": 20_000, "slider_crank": 20_000, "chain10": 2_000, "chain30": 500}
ALL_PEERS = ["scipy", "numpy", "optx", "naive", "numba", "jaxmb", "jaxmb_1", "jaxmb_all"]
SCIPY_SAMPLE = {"seed_task4": 2000, "slider_crank": 1000, "chain10": 300, "chain30": 100}


# ----------------------------------------------------------------------------------- peers


def numpy_newton(fn, q0s, t):
    q = np.array(q0s, dtype=np.float64)
    ok = np.zeros(len(q), bool)
    active = np.arange(len(q))
    for k in range(MAX_ITER + 1):
        if active.size == 0:
            break
        C, J = fn(q[active], t)
        rn = np.max(np.abs(C), axis=1)
        finite = np.isfinite(rn) & np.all(np.isfinite(J), axis=(1, 2))
        conv = finite & (rn <= TOL)
        ok[active[conv]] = True
        go = finite & ~conv
        if k == MAX_ITER or not go.any():
            break
        idx = active[go]
        try:
            dq = np.linalg.solve(J[go], C[go][..., None])[..., 0]
        except np.linalg.LinAlgError:  # a singular matrix somewhere: fall back one by one
            dq = np.zeros((go.sum(), q.shape[1]))
            keep = np.ones(go.sum(), bool)
            for i, (Ji, Ci) in enumerate(zip(J[go], C[go], strict=True)):
                try:
                    dq[i] = np.linalg.solve(Ji, Ci)
                except np.linalg.LinAlgError:
                    keep[i] = False
            idx, dq = idx[keep], dq[keep]
        q[idx] -= dq
        active = idx
    return q, ok


def scipy_loop(fn, q0s, t):
    from scipy.optimize import root

    def single(x):
        C, J = fn(x[None, :], t)
        return C[0], J[0]

    qs = np.empty_like(q0s)
    ok = np.zeros(len(q0s), bool)
    for i, x0 in enumerate(q0s):
        with np.errstate(all="ignore"):
            res = root(single, x0, jac=True, method="hybr", options={"xtol": 1e-13})
        qs[i] = res.x
        ok[i] = bool(res.success)
    return qs, ok


def make_optimistix(model, t):
    import optimistix as optx

    cons = model.constraints

    def fn(y, args):
        return cons(y, t, args)

    solver = optx.Newton(rtol=TOL, atol=TOL)

    @jax.jit
    def run(q0s, params):
        def one(y0):
            sol = optx.root_find(fn, solver, y0, params, max_steps=MAX_ITER, throw=False)
            return sol.value, sol.result == optx.RESULTS.successful

        return jax.vmap(one)(q0s)

    return run


def make_naive(model, t):
    cons = model.constraints

    @jax.jit
    def run(q0s, params):
        def one(q0):
            f = lambda q: cons(q, t, params)  # noqa: E731

            def cond(s):
                q, k = s
                return (jnp.max(jnp.abs(f(q))) > TOL) & (k < MAX_ITER)

            def body(s):
                q, k = s
                return q - jnp.linalg.solve(jax.jacfwd(f)(q), f(q)), k + 1

            q, _ = jax.lax.while_loop(cond, body, (q0, 0))
            return q, jnp.max(jnp.abs(f(q))) <= TOL

        return jax.vmap(one)(q0s)

    return run


def jaxmb_all_cores(key, B, seed, repeats):
    """Run the jaxmb peer in a child process that sees one XLA device per half core."""
    import subprocess

    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"--xla_force_host_platform_device_count={2 * (os.cpu_count() or 1)}")
    cmd = [sys.executable, os.path.abspath(__file__), "--child", key, "--batch", str(B),
           "--seed", str(seed), "--repeats", str(repeats)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])


def _child(key, B, seed, repeats):
    prob = problems()[key]
    q0s = prob.guesses(B, np.random.default_rng(seed))

    def run(q0s_, params):
        sols = jaxmb.solve_batch(prob.model.constraints, q0s_, prob.t, params, atol=TOL,
                                 rtol=0.0, max_steps=MAX_ITER, devices="all")
        return sols.q, sols.ok

    q, ok, wall, comp = time_jax(run, q0s, prob.model.params, repeats)
    print(json.dumps(dict(solves_per_s=B / wall, wall_s=wall, compile_s=comp,
                          converged=verified(prob, q, ok),
                          note=f"{len(jax.devices())} CPU devices")))


def make_jaxmb(model, t, threads=None):
    def run(q0s, params):
        sols = jaxmb.solve_batch(model.constraints, q0s, t, params, atol=TOL, rtol=0.0,
                                 max_steps=MAX_ITER, threads=threads)
        return sols.q, sols.ok

    return run


# --------------------------------------------------------------------------------- timing


def _block(x):
    return jax.block_until_ready(x)


def time_jax(run, q0s, params, repeats):
    t0 = time.perf_counter()
    _block(run(q0s, params))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = _block(run(q0s, params))
        best = min(best, time.perf_counter() - t0)
    q, ok = out
    return np.asarray(q), np.asarray(ok), best, max(first - best, 0.0)


def in_turns(calls, repeats):
    """Each of ``calls`` (name -> a call returning its result, computed when it returns) once per
    round for ``repeats`` rounds, taking turns, so that a change of the machine's load during
    the measurement hits them alike: the best time of each, and the last result of each."""
    best = dict.fromkeys(calls, np.inf)
    outs = {}
    for _ in range(repeats):
        for name, call in calls.items():
            t0 = time.perf_counter()
            outs[name] = call()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best, outs


def time_host(run, fn, q0s, t, repeats):
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = run(fn, q0s, t)
        best = min(best, time.perf_counter() - t0)
    return out[0], out[1], best, 0.0


def verified(prob, q, ok):
    C, _ = prob.residual_jacobian(np.asarray(q, np.float64), prob.t)
    good = np.all(np.isfinite(C), axis=1) & (np.max(np.abs(C), axis=1) <= CHECK)
    return float(np.mean(good & ok))


def bench_problem(key, prob, B, repeats, peers, seed, straggler):
    q0s = prob.guesses(B, np.random.default_rng(seed))
    params = prob.model.params
    rows = {}
    timed = {}  # peer -> a call of the whole batch returning (q, ok), timed below
    first = {}  # peer -> the time of its first call (JAX peers: compile and run)
    for peer in peers:
        if peer == "scipy":
            S = min(SCIPY_SAMPLE[key], B)
            q, ok, wall, comp = time_host(scipy_loop, prob.residual_jacobian, q0s[:S], prob.t, 1)
            rate = S / wall
            rows[peer] = dict(solves_per_s=rate, wall_s=B / rate, compile_s=0.0,
                              converged=verified(prob, q, ok), note=f"{S} guesses, extrapolated")
        elif peer == "jaxmb_all":
            rows[peer] = jaxmb_all_cores(key, B, seed, repeats)
        elif peer == "numba":
            import _numba_peer

            if not _numba_peer.available() or key not in _numba_peer.KEYS:
                why = "numba is not installed" if not _numba_peer.available() else \
                    "no hand-written Jacobian for this problem"
                print(f"  {prob.name:>24}  numba: skipped ({why})", flush=True)
                continue
            run = _numba_peer.make(key, prob.model.params)
            run(q0s[:8], prob.t)  # compile outside the timing
            timed[peer] = lambda run=run: run(q0s, prob.t)
        elif peer == "numpy":
            timed[peer] = lambda: numpy_newton(prob.residual_jacobian, q0s, prob.t)
        else:
            run = {"optx": make_optimistix, "naive": make_naive, "jaxmb": make_jaxmb,
                   "jaxmb_1": lambda m, t: make_jaxmb(m, t, threads=1)}[peer](prob.model, prob.t)
            x = jnp.asarray(q0s)
            timed[peer] = lambda run=run, x=x: _block(run(x, params))
            t0 = time.perf_counter()
            timed[peer]()
            first[peer] = time.perf_counter() - t0
    best, outs = in_turns(timed, repeats)
    for peer in timed:
        q, ok = (np.asarray(x) for x in outs[peer])
        rows[peer] = dict(solves_per_s=B / best[peer], wall_s=best[peer],
                          compile_s=max(first.get(peer, best[peer]) - best[peer], 0.0),
                          converged=verified(prob, q, ok), note="")
    rows = {p: rows[p] for p in peers if p in rows}  # in the order asked for
    result = dict(problem=prob.name, n=prob.n, batch=B, peers=rows)
    if straggler:
        bad = q0s.copy()
        bad[B // 2] = _pathological(key, prob)
        strag = {}
        for peer in [p for p in peers if p in ("jaxmb", "naive", "numpy")]:
            if peer == "numpy":
                calls = {name: (lambda x=x: numpy_newton(prob.residual_jacobian, x, prob.t))
                         for name, x in (("clean", q0s), ("slow", bad))}
            else:
                run = {"naive": make_naive, "jaxmb": make_jaxmb}[peer](prob.model, prob.t)
                calls = {name: (lambda x=x, run=run: _block(run(x, params)))
                         for name, x in (("clean", jnp.asarray(q0s)), ("slow", jnp.asarray(bad)))}
                for call in calls.values():  # compile outside the timing
                    call()
            best, _ = in_turns(calls, max(repeats, 3))
            strag[peer] = dict(clean_s=best["clean"], straggler_s=best["slow"],
                               ratio=best["slow"] / best["clean"])
        result["straggler"] = strag
    return result


def _pathological(key, prob):
    """A guess that runs to max_iter: for task 4, r0 = 1e30 halves 50 times and is still far."""
    if key == "seed_task4":
        return np.array([1e30, 0.5])
    q = prob.model.q0.copy()
    q[::3] += 1e30
    return q


# --------------------------------------------------------------------------------- report


def markdown(results, device):
    peers = [p for p in ALL_PEERS if any(p in r["peers"] for r in results)]
    # ratios of each jaxmb configuration that ran, against the peers the targets name
    pairs = [(j, p) for j in ("jaxmb", "jaxmb_all") if j in peers
             for p in ("numba", "numpy", "optx", "scipy") if p in peers]
    lines = [f"Device: {device}. Solves per second (converged fraction); compile time apart.",
             "", "| problem | n | B | " + " | ".join(peers) + "".join(
                 f" | {j} / {p}" for j, p in pairs) + " |",
             "|" + " --- |" * (3 + len(peers) + len(pairs))]
    for r in results:
        cells = []
        for p in peers:
            row = r["peers"].get(p)
            cells.append("" if row is None else
                         f"{_si(row['solves_per_s'])} ({100 * row['converged']:.1f}%)")

        def ratio(a, b, peers=r["peers"]):
            if a not in peers or b not in peers:
                return ""
            x = peers[a]['solves_per_s'] / peers[b]['solves_per_s']
            return f"{x:.2f}x" if x < 1 else f"{x:.1f}x"  # 0.46x must not print as 0.5x

        lines.append(f"| {r['problem']} | {r['n']} | {r['batch']:,} | " + " | ".join(cells)
                     + "".join(f" | {ratio(j, p)}" for j, p in pairs) + " |")
    strag = [r for r in results if "straggler" in r]
    if strag:
        lines += ["", "One pathological guess (runs to max_iter) in the batch: time with it / "
                  "time without.", "", "| problem | B | " + " | ".join(
                      strag[0]["straggler"]) + " |", "|" + " --- |" * (2 + len(
                          strag[0]["straggler"]))]
        for r in strag:
            lines.append(f"| {r['problem']} | {r['batch']:,} | " + " | ".join(
                f"{v['ratio']:.2f}x" for v in r["straggler"].values()) + " |")
    comp = ", ".join(f"{r['problem']}: jaxmb {r['peers']['jaxmb']['compile_s']:.2f} s"
                     for r in results if "jaxmb" in r["peers"])
    lines += ["", f"Compile (first call minus best run): {comp}.",
              "scipy runs a subsample of the batch in a Python loop; its rate is extrapolated."]
    return "\n".join(lines)


def _si(x):
    return f"{x / 1e6:.2f}M" if x >= 1e6 else f"{x / 1e3:.1f}k" if x >= 1e3 else f"{x:.0f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", nargs="+", default=list(DEFAULT_BATCH),
                    choices=list(DEFAULT_BATCH))
    ap.add_argument("--peers", nargs="+", default=ALL_PEERS, choices=ALL_PEERS)
    ap.add_argument("--batch", type=int, help="one batch size for every problem")
    ap.add_argument("--quick", action="store_true", help="small batches")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-straggler", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _child(args.child, args.batch, args.seed, args.repeats)

    device = f"{jax.devices()[0].device_kind} ({jax.devices()[0].platform}), " \
             f"{os.cpu_count()} CPU cores, {platform.processor() or platform.machine()}"
    print(f"jax {jax.__version__}, jaxmb {jaxmb.__version__}; {device}; float64")
    probs = problems()
    results = []
    for key in args.problems:
        B = args.batch or (QUICK_BATCH if args.quick else DEFAULT_BATCH)[key]
        strag = not args.no_straggler and key in ("seed_task4", "chain30")
        r = bench_problem(key, probs[key], B, args.repeats, args.peers, args.seed, strag)
        results.append(r)
        for p, row in r["peers"].items():
            print(f"  {r['problem']:>24} {p:>6}: {_si(row['solves_per_s']):>8} solves/s, "
                  f"conv {100 * row['converged']:5.1f}%, compile {row['compile_s']:.2f} s "
                  f"{row['note']}", flush=True)
        for p, row in r.get("straggler", {}).items():
            print(f"  {r['problem']:>24} {p:>6}: one straggler costs {row['ratio']:.2f}x")
    md = markdown(results, device)
    print()
    print(md)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "newton.json"), "w") as fh:
        json.dump(dict(device=device, jax=jax.__version__, results=results), fh, indent=2)
    with open(os.path.join(args.out, "newton.md"), "w") as fh:
        fh.write(md + "\n")


if __name__ == "__main__":
    main()
