"""Time the acceleration right-hand side gamma over large batches of states, against two peers.

    python benchmarks/derivatives.py              # batches 1e4, 1e5, 1e6
    python benchmarks/derivatives.py --quick      # batches 1e3, 1e4 (a smoke run)
    python benchmarks/derivatives.py --sizes 10000 300000 --json out.json

gamma = -(C_q q_dot)_q q_dot - 2 C_qt q_dot - C_tt, for every state of a batch, three ways,
measured in the same run on the same random states:

- jaxmb: ``Constraints(fn).batched("acceleration_rhs")``, a jvp of a jvp along (q_dot, 1)
  under vmap, compiled by jaxmb as one program; on states as rows (B, n)
  and as columns (n, B) (``batch_axis=-1``); also, as a user's own code would be,
  ``jit(vmap(Constraints(fn).acceleration_rhs))`` in both layouts;
- hessian: ``jax.hessian`` of C in x = (q, t), materialised as (m, n+1, n+1) per state and
  contracted with v = (q_dot, 1), also under jit(vmap); run in chunks that keep the Hessian
  tensor under ``--hessian-mem-gb`` (a (1e6, 30, 31, 31) float64 tensor is 230 GB);
- sympy: gamma derived symbolically once (``Matrix.jacobian``), lambdified to NumPy with
  common-subexpression elimination, evaluated on whole columns of the batch (vectorised).
  The params are substituted as numbers before differentiation, sympy's best case; jaxmb and
  hessian take them as run-time arguments.

Mechanisms: a planar slider-crank (n = m = 9) and a closed planar chain of 10 links pinned to
the ground at both ends (n = m = 30: 11 revolute joints and 8 rheonomic angle drivers), both in
absolute coordinates (x, y, theta per body). Compile time is reported apart; every timing
blocks until the result is ready, after a warm-up run. Times are the best of a few repeats,
interleaved across peers (at least ``--min-time`` seconds of runs per entry). float64 throughout.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)  # a script may; the library never does

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import sympy as sp  # noqa: E402

import jaxmb  # noqa: E402

# ---------------------------------------------------------------------------------------------
# mechanisms, written once for JAX and for sympy


class _Jax:
    sin, cos = jnp.sin, jnp.cos

    @staticmethod
    def stack(xs):
        return jnp.stack(xs)


class _Sym:
    sin, cos = sp.sin, sp.cos

    @staticmethod
    def stack(xs):
        return list(xs)


def _point(lib, q, body, local_x):
    """Global position of the point at local_x along the axis of body ``body``."""
    x, y, th = q[3 * body], q[3 * body + 1], q[3 * body + 2]
    return x + local_x * lib.cos(th), y + local_x * lib.sin(th)


def slider_crank(q, t, p, lib):
    """Crank pinned at the origin, rod to the slider, slider on the x axis; crank angle
    driven as omega t. q = [x1, y1, th1, x2, y2, th2, x3, y3, th3]; n = m = 9."""
    l1, l2 = p["l1"], p["l2"]
    base, tip = _point(lib, q, 0, -l1 / 2), _point(lib, q, 0, l1 / 2)
    rod0, rod1 = _point(lib, q, 1, -l2 / 2), _point(lib, q, 1, l2 / 2)
    return lib.stack([
        base[0], base[1],
        tip[0] - rod0[0], tip[1] - rod0[1],
        rod1[0] - q[6], rod1[1] - q[7],
        q[7], q[8],
        q[2] - p["omega"] * t,
    ])


N_LINKS = 10


def closed_chain(q, t, p, lib):
    """10 links in a row, the first pinned at the origin and the last at (span, 0): 11
    revolute joints (22 equations) leave 8 degrees of freedom, taken by angle drivers
    th_k = th0_k + amp sin(omega t + k). n = m = 30."""
    lengths, span = p["lengths"], p["span"]
    eqs = []
    prev = (0.0, 0.0)
    for k in range(N_LINKS):
        start = _point(lib, q, k, -lengths[k] / 2)
        eqs += [start[0] - prev[0], start[1] - prev[1]]
        prev = _point(lib, q, k, lengths[k] / 2)
    eqs += [prev[0] - span, prev[1]]
    for k in range(N_LINKS - 2):
        eqs.append(q[3 * k + 2] - p["th0"][k] - p["amp"] * lib.sin(p["omega"] * t + k))
    return lib.stack(eqs)


MECHANISMS = {
    "slider-crank": dict(build=slider_crank, n=9,
                         params={"l1": 0.2, "l2": 0.5, "omega": 2.0}),
    "closed chain": dict(build=closed_chain, n=3 * N_LINKS,
                         params={"lengths": [0.5 + 0.05 * k for k in range(N_LINKS)],
                                 "span": 3.0, "th0": [0.1 * k for k in range(N_LINKS - 2)],
                                 "amp": 0.3, "omega": 1.7}),
}


def jax_function(build):
    def fn(q, t, params):
        return build(q, t, params, _Jax)

    fn.__name__ = build.__name__
    return fn


# ---------------------------------------------------------------------------------------------
# the three ways to compute gamma


def make_jaxmb(fn):
    cons = jaxmb.Constraints(fn)
    return jax.jit(jax.vmap(cons.acceleration_rhs, in_axes=(0, 0, 0, None)))


def make_jaxmb_batched(fn, batch_axis=0):
    return jaxmb.Constraints(fn).batched("acceleration_rhs", batch_axis=batch_axis)


def make_jaxmb_soa(fn):
    """The same, for states stored as columns: q of shape (n, B), gamma out as (m, B)."""
    cons = jaxmb.Constraints(fn)
    return jax.jit(jax.vmap(cons.acceleration_rhs, in_axes=(1, 1, 0, None), out_axes=1))


def make_hessian(fn, n):
    def gamma_one(q, qd, t, params):
        x = jnp.concatenate([q, t[None]])
        H = jax.hessian(lambda x_: fn(x_[:n], x_[n], params))(x)  # (m, n + 1, n + 1)
        v = jnp.concatenate([qd, jnp.ones((1,), q.dtype)])
        return -jnp.einsum("ijk,j,k->i", H, v, v)

    return jax.jit(jax.vmap(gamma_one, in_axes=(0, 0, 0, None)))


def make_sympy(build, n, params):
    """gamma by sympy, lambdified to NumPy; returns (f(q_cols, qd_cols, t), seconds taken)."""
    start = time.perf_counter()
    q = sp.symbols(f"q0:{n}", real=True)
    qd = sp.symbols(f"qd0:{n}", real=True)
    t = sp.Symbol("t", real=True)
    num = {k: (sp.nsimplify(v) if np.isscalar(v) else [sp.nsimplify(x) for x in v])
           for k, v in params.items()}
    C = sp.Matrix(build(list(q), t, num, _Sym))
    Q, QD = sp.Matrix(q), sp.Matrix(qd)
    Cq = C.jacobian(Q)
    Ct = C.diff(t)
    gamma = -((Cq * QD).jacobian(Q) * QD + 2 * Ct.jacobian(Q) * QD + Ct.diff(t))
    f = sp.lambdify([*q, *qd, t], list(gamma), modules="numpy", cse=True)
    m = C.shape[0]

    def evaluate(q_cols, qd_cols, ts):
        """q_cols, qd_cols: (n, B), one row per coordinate; returns gamma as (m, B)."""
        rows = f(*q_cols, *qd_cols, ts)
        out = np.empty((m, ts.shape[0]))
        for i, r in enumerate(rows):
            out[i] = r  # broadcasts rows that are constant
        return out

    return evaluate, time.perf_counter() - start


# ---------------------------------------------------------------------------------------------
# timing


def _best_times(runs, min_time, max_rounds=7):
    """Best wall time of each run() in runs (a dict), timed in interleaved rounds, so a change
    of machine load during the measurement hits every peer alike. Rounds go on until each run
    has had min_time seconds (at least two rounds, at most max_rounds)."""
    best = dict.fromkeys(runs, math.inf)
    spent = dict.fromkeys(runs, 0.0)
    for k in range(max_rounds):
        for name, run in runs.items():
            start = time.perf_counter()
            run()
            dt = time.perf_counter() - start
            best[name], spent[name] = min(best[name], dt), spent[name] + dt
        if k >= 1 and min(spent.values()) >= min_time:
            break
    return best


def _chunk_size(batch, bytes_per_state, budget_bytes):
    """The largest chunk dividing the batch (1, 2 or 5 times a power of ten, or the batch)
    whose Hessian tensors fit in the budget."""
    if batch * bytes_per_state <= budget_bytes:
        return batch
    cands = [c for e in range(0, 8) for c in (10**e, 2 * 10**e, 5 * 10**e)]
    fits = [c for c in cands if c <= batch and batch % c == 0 and c * bytes_per_state
            <= budget_bytes]
    return max(fits) if fits else 1


def bench_mechanism(name, spec, sizes, args, rng):
    n, params, build = spec["n"], spec["params"], spec["build"]
    fn = jax_function(build)
    jparams = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), params)
    m = int(jax.eval_shape(fn, jnp.zeros(n), jnp.zeros(()), jparams).shape[0])
    sym, sym_build = make_sympy(build, n, params)
    peers = dict(jaxmb=make_jaxmb(fn), jaxmb_soa=make_jaxmb_soa(fn), hessian=make_hessian(fn, n),
                 sympy=sym, batched=make_jaxmb_batched(fn),
                 batched_soa=make_jaxmb_batched(fn, batch_axis=-1))
    rows = []
    for b in sizes:
        row = bench_size(peers, b, n, m, jparams, args, rng)
        row.update(mechanism=name, sympy_build_s=sym_build)
        rows.append(row)
        _print_row(row)
    return rows


def bench_size(peers, b, n, m, jparams, args, rng):
    """Time every peer on one batch of b random states; returns a row of the table."""
    q = rng.uniform(-np.pi, np.pi, size=(b, n))
    qd = rng.normal(size=(b, n))
    t = rng.uniform(0.0, 2.0, size=b)
    # the same states as columns, the layout vectorised NumPy wants (set up untimed)
    q_cols, qd_cols = np.ascontiguousarray(q.T), np.ascontiguousarray(qd.T)
    qj, qdj, tj = (jax.device_put(a).block_until_ready() for a in (q, qd, t))
    qj_cols, qdj_cols = (jax.device_put(a).block_until_ready() for a in (q_cols, qd_cols))
    row = dict(n=n, m=m, batch=b)

    # jaxmb with states as rows (B, n), the layout jaxmb.solve_batch returns; jaxmb with
    # states as columns (n, B); sympy's NumPy on the columns
    f_rows, f_cols, sym = peers["jaxmb"], peers["jaxmb_soa"], peers["sympy"]
    start = time.perf_counter()
    f_rows.lower(qj, qdj, tj, jparams).compile()
    row["jaxmb_compile_s"] = time.perf_counter() - start
    g_ref = np.asarray(f_rows(qj, qdj, tj, jparams))  # warm-up (and the reference)
    row["max_rel_diff_soa"] = _rel_diff(np.asarray(f_cols(qj_cols, qdj_cols, tj, jparams)).T,
                                        g_ref)
    row["max_rel_diff_sympy"] = _rel_diff(sym(q_cols, qd_cols, t).T, g_ref)
    runs = {
        "jaxmb_s": lambda: f_rows(qj, qdj, tj, jparams).block_until_ready(),
        "jaxmb_soa_s": lambda: f_cols(qj_cols, qdj_cols, tj, jparams).block_until_ready(),
        "sympy_s": lambda: sym(q_cols, qd_cols, t),
    }
    # the first call compiles: untimed
    f_batched, f_batched_cols = peers["batched"], peers["batched_soa"]
    start = time.perf_counter()
    row["max_rel_diff_batched"] = _rel_diff(f_batched(qj, qdj, tj, jparams), g_ref)
    row["batched_first_call_s"] = time.perf_counter() - start
    row["max_rel_diff_batched_soa"] = _rel_diff(
        np.asarray(f_batched_cols(qj_cols, qdj_cols, tj, jparams)).T, g_ref)
    runs["batched_s"] = lambda: f_batched(qj, qdj, tj, jparams).block_until_ready()
    runs["batched_soa_s"] = lambda: f_batched_cols(qj_cols, qdj_cols, tj,
                                                   jparams).block_until_ready()
    best = _best_times(runs, args.min_time)
    row.update(best)

    # jax.hessian, materialised in chunks that keep the Hessian tensor within the budget
    hess_bytes = 8 * m * (n + 1) ** 2
    chunk = _chunk_size(b, hess_bytes, args.hessian_mem_gb * 2**30)
    timed = min(b, max(chunk, int(args.hessian_max_states)))
    timed -= timed % chunk
    f = peers["hessian"]
    qc, qdc, tc = qj[:chunk], qdj[:chunk], tj[:chunk]
    start = time.perf_counter()
    f.lower(qc, qdc, tc, jparams).compile()
    row["hessian_compile_s"] = time.perf_counter() - start
    f(qc, qdc, tc, jparams).block_until_ready()  # warm-up

    def run_hessian():
        outs = [f(qj[i:i + chunk], qdj[i:i + chunk], tj[i:i + chunk], jparams)
                for i in range(0, timed, chunk)]
        return jax.block_until_ready(outs)

    g = np.concatenate([np.asarray(o) for o in run_hessian()])
    per_state = _best_times({"h": run_hessian}, args.min_time, max_rounds=3)["h"] / timed
    row.update(hessian_s=per_state * b, hessian_chunk=chunk, hessian_timed_states=timed,
               max_rel_diff_hessian=_rel_diff(g_ref[:timed], g))
    return row


def _rel_diff(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


# ---------------------------------------------------------------------------------------------
# report

def _header():
    return (f"{'mechanism':<13} {'n':>3} {'batch':>7} | {'(B,n)':>8} {'(n,B)':>8} "
            f"{'jit(B,n)':>8} {'jit(n,B)':>8} {'sympy':>8} {'hessian':>10} | "
            f"{'sympy/jaxmb':>11} {'sympy/jit':>9} {'hessian/jaxmb':>13} | "
            f"{'compile':>7} {'first':>7} {'max rel diff':>12}")


def _ns(seconds, batch):
    return f"{1e9 * seconds / batch:8.1f}"


def _print_row(r):
    """One line: ns per state, sympy's and the Hessian's time over jaxmb's batched term, and
    sympy's over the faster plain-jit layout."""
    b = r["batch"]
    best = min(r["batched_s"], r["batched_soa_s"])
    jit_best = min(r["jaxmb_s"], r["jaxmb_soa_s"])
    star = "*" if r["hessian_timed_states"] < b else " "
    diff = max(r["max_rel_diff_sympy"], r["max_rel_diff_hessian"], r["max_rel_diff_soa"],
               r["max_rel_diff_batched"], r["max_rel_diff_batched_soa"])
    print(f"{r['mechanism']:<13} {r['n']:>3} {b:>7.0e} | {_ns(r['batched_s'], b)} "
          f"{_ns(r['batched_soa_s'], b)} {_ns(r['jaxmb_s'], b)} {_ns(r['jaxmb_soa_s'], b)} "
          f"{_ns(r['sympy_s'], b)} {1e9 * r['hessian_s'] / b:9.1f}{star} | "
          f"{r['sympy_s'] / best:10.2f}x {r['sympy_s'] / jit_best:8.2f}x "
          f"{r['hessian_s'] / best:12.1f}x | {r['jaxmb_compile_s']:6.2f}s "
          f"{r['batched_first_call_s']:6.2f}s {diff:12.1e}", flush=True)


_NOTES = """\
(B,n) and (n,B): jaxmb's Constraints(fn).batched("acceleration_rhs") on states as rows and
(batch_axis=-1) as columns, the layout the sympy peer gets. jit(B,n) and jit(n,B):
jax.jit(jax.vmap(cons.acceleration_rhs)) as a user would write it (the batched term is that,
compiled by jaxmb). sympy/jaxmb and hessian/jaxmb are against the faster batched layout,
sympy/jit against the faster jit layout; "compile" is jit(B,n)'s, "first" the first call of
the batched (B,n) term (its compile). hessian: jax.hessian
materialised per state, in chunks of at most --hessian-mem-gb; * = timed on the first
--hessian-max-states states only and scaled to the batch (its chunks are independent, so the
time is linear in the number of states). max rel diff: largest difference of any peer from
jaxmb, relative to max |gamma|."""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=None,
                    help="batch sizes (default 1e4 1e5 1e6; --quick: 1e3 1e4)")
    ap.add_argument("--quick", action="store_true", help="small batches, for a smoke run")
    ap.add_argument("--mechanisms", nargs="+", default=list(MECHANISMS),
                    choices=list(MECHANISMS))
    ap.add_argument("--hessian-mem-gb", type=float, default=2.0,
                    help="largest Hessian tensor the hessian peer may hold at once (chunks)")
    ap.add_argument("--hessian-max-states", type=float, default=2e4,
                    help="time the hessian peer on at most this many states of a batch and "
                         "scale (it costs ~1 ms per state for the 30-coordinate chain)")
    ap.add_argument("--min-time", type=float, default=1.0,
                    help="seconds of repeated runs per timing (best of them is reported)")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    sizes = args.sizes or ([1e3, 1e4] if args.quick else [1e4, 1e5, 1e6])
    sizes = [int(s) for s in sizes]
    if args.quick:
        args.min_time = min(args.min_time, 0.2)

    dev = jax.devices()[0]
    print(f"jax {jax.__version__} on {dev.platform} ({dev.device_kind}), "
          f"{os.cpu_count()} CPU cores, {platform.python_implementation()} "
          f"{platform.python_version()}, numpy {np.__version__}, sympy {sp.__version__}")
    print("gamma = -(C_q q_dot)_q q_dot - 2 C_qt q_dot - C_tt; times in ns per state (best of "
          "repeats, after warm-up); ratios > 1 mean jaxmb is faster")
    header = _header()
    print(header)
    print("-" * len(header))
    rng = np.random.default_rng(args.seed)
    rows = []
    for name in args.mechanisms:
        rows += bench_mechanism(name, MECHANISMS[name], sizes, args, rng)
    print(_NOTES)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(device=str(dev.device_kind), platform=dev.platform,
                           cpu_count=os.cpu_count(), jax=jax.__version__, rows=rows), fh,
                      indent=2)
    return rows


if __name__ == "__main__":
    main()
