"""Batched forward dynamics: jaxmb.simulate_batch against scipy's solve_ivp, in one run.

The problem: B = 1,000 trajectories of the double pendulum (jaxmb.models.double_pendulum: two
point masses of 1 kg on massless 1 m links, absolute coordinates, n = 6 coordinates and m = 4
constraints), released from rest with both angles drawn uniformly in [-1.2, 1.2] rad (large,
nonlinear swings whose errors still grow smoothly with the tolerance: not chaotic), each
initial state put on C = 0 and C_dot = 0 by jaxmb.consistent_initial_state, and integrated
over 10 s with outputs at 101 equally spaced times.

Peers, all at the same rtol and atol (default 1e-8 and 1e-10):
  jaxmb     jaxmb.simulate_batch on all B trajectories at once (Dormand-Prince 5(4), q and
            q_dot projected onto the constraints after every step); also at rtol / 10 and
            atol / 10 ("jaxmb tight"), so that it can be compared at equal accuracy.
  DOP853    scipy.integrate.solve_ivp(method="DOP853") on the same index-1 equations: y =
            (q, q_dot), y' = (q_dot, q_ddot), q_ddot from the saddle-point system, by a
            jit-compiled JAX function of y (jaxmb.forward_accelerations under jax.jit) called
            with numpy in and out. No projection: its constraint drift grows.
  Radau     the same with method="Radau" and the Jacobian of that right-hand side (jax.jit of
            jax.jacfwd), as a careful user would pass it.
  diffrax   what a JAX user would otherwise write (skipped, and said so, where diffrax is not
            installed: pip install diffrax): diffrax.diffeqsolve under jax.jit of jax.vmap
            over the trajectories, on the same index-1 equations, the saddle-point system
            [M C_q^T; C_q 0] solved by jnp.linalg.solve from jaxmb's M, Q, C_q and gamma;
            PIDController at the same rtol and atol, SaveAt at the output times. "diffrax
            Tsit5" (explicit) runs all B, "diffrax Kvaerno5" (implicit, ESDIRK) the
            --sample. No projection.
scipy runs the first --sample trajectories (Radau the first --radau-sample) in a Python loop;
all rates are per trajectory, so they compare directly.

Accuracy, over the scipy subsample for every peer: the largest error of q at the output times
against a reference from DOP853 at rtol 1e-13, atol 1e-15 (itself checked against jaxmb at
rtol 1e-12, atol 1e-14, unless --quick), the largest constraint violation max|C| at the outputs
(the model's constraints evaluated on each peer's q), and the largest relative energy drift
|E(t) - E(0)| / |E(0)| (E = T + V of Mechanism.energy). jaxmb's drift over all B is in the JSON.

Timing: jaxmb's is the best of --repeats runs after a first run that compiles (its excess is
reported as compile time), each ended by block_until_ready; scipy's the best of --repeats loops
over its subsample (Radau: one loop), after one call of each jit-compiled function. Steps are
accepted steps per trajectory (scipy's counted by a subclass of its solver); jaxmb's cost per
step is the wall time over the steps that all trajectories took, rejected ones included.

The target: jaxmb at least 20x the fastest scipy method per trajectory, at equal or better
accuracy (its largest error of q no larger than that method's). The run that counts is jaxmb
at the common tolerance if it is as accurate, else jaxmb tight if that is.

Sections:
  --breakdown  where jaxmb's time goes, on the first 200 trajectories (--quick: 50): the same
               call; with outputs only at the two ends (what writing 101 outputs costs inside
               the step loop); jax.lax.map over chunks of 50 (25) trajectories, each chunk a
               vmap, so that a chunk waits only for its own slowest trajectory; one trajectory
               at a time (jaxmb.simulate); and in a child process that sees two XLA CPU
               devices, simulate_batch(devices="all") and jax.jit(jax.vmap(jaxmb.simulate))
               with the batch sharded over both devices.
  --stiff      a stiff case: the pendulum with its rod replaced by a spring (stiffness k,
               critically damped: c = 2 sqrt(k m)) between the ground and a bob, gravity along
               -y, no joints (3 coordinates, 0 constraints), released from the horizontal;
               1 s at rtol 1e-6, atol 1e-8: steps and time of jaxmb.simulate by dopri5
               (explicit) and by generalized-alpha (implicit) against scipy Radau
               (implicit, with the Jacobian), DOP853 (explicit) and diffrax Kvaerno5
               (implicit), for k = 1e4, 1e6 and 1e8 N/m, with the error of the final q
               against jaxmb dopri5 at rtol 1e-11.

Usage:
  python benchmarks/dynamics.py                    # 1,000 trajectories, scipy on 20 (Radau 5)
  python benchmarks/dynamics.py --quick            # 100, scipy on 5 (Radau 1), one timed run
  python benchmarks/dynamics.py --breakdown --stiff
Writes benchmarks/results/dynamics.json and dynamics.md (override with --out).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxmb  # noqa: E402

T_END = 10.0
N_OUT = 101
ANGLE = 1.2  # initial angles uniform in [-ANGLE, ANGLE] rad
RTOL, ATOL = 1e-8, 1e-10
REF_RTOL, REF_ATOL = 1e-13, 1e-15  # the DOP853 reference
CHECK_RTOL, CHECK_ATOL = 1e-12, 1e-14  # jaxmb's check of that reference
TARGET = 20.0
STIFF_K = (1e4, 1e6, 1e8)
STIFF_RTOL, STIFF_ATOL = 1e-6, 1e-8
MAX_STEPS = 1_000_000
EVALS_PER_STEP = 7  # jaxmb's saddle solves per attempted step: seven stages, the first at the state


# --------------------------------------------------------------------------------- problem


def problem(B, seed):
    """The double pendulum model and B consistent initial states (q0s, q_dot0s)."""
    model = jaxmb.models.double_pendulum()
    angles = np.random.default_rng(seed).uniform(-ANGLE, ANGLE, (B, 2))
    q0s = np.stack([jaxmb.models.double_pendulum(angles=tuple(a)).q0 for a in angles])
    consistent = jax.jit(jax.vmap(lambda q, v: jaxmb.consistent_initial_state(
        model.dynamics, q, v, 0.0, model.params)[:2]))
    q0s, q_dot0s = consistent(jnp.asarray(q0s), jnp.zeros_like(jnp.asarray(q0s)))
    return model, np.asarray(q0s), np.asarray(q_dot0s)


def checks(model):
    """jit-compiled (max|C| per trajectory, relative energy drift per trajectory) of (S, N, n)
    positions and velocities at the output times."""
    mech, P = model.mechanism, model.params

    def one(q, qd, t):
        T, V = mech.energy(q, qd, P)
        return jnp.max(jnp.abs(model.constraints(q, t, P))), T + V

    @jax.jit
    def run(q, qd, times):
        c, E = jax.vmap(jax.vmap(one, in_axes=(0, 0, 0)), in_axes=(0, 0, None))(q, qd, times)
        return jnp.max(c, axis=1), jnp.max(jnp.abs(E - E[:, :1]), axis=1) / jnp.abs(E[:, 0])

    return run


# ----------------------------------------------------------------------------------- peers


def run_jaxmb(model, q0s, q_dot0s, times, rtol, atol, repeats, compile_run=True):
    """(Simulation, best wall time, compile time) of simulate_batch on the whole batch."""
    def call():
        return jax.block_until_ready(jaxmb.simulate_batch(
            model.dynamics, q0s, q_dot0s, times, model.params, rtol=rtol, atol=atol,
            max_steps=MAX_STEPS))

    first = 0.0
    if compile_run:
        t0 = time.perf_counter()
        call()
        first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        sim = call()
        best = min(best, time.perf_counter() - t0)
    return sim, best, max(first - best, 0.0) if compile_run else 0.0


def saddle_rhs(model):
    """The index-1 right-hand side y' = (q_dot, q_ddot) as a JAX user writes it for an ODE
    library, rhs(t, y, params): the saddle-point system by jnp.linalg.solve."""
    dyn = model.dynamics
    cons, n = dyn.constraints, len(model.q0)

    def rhs(t, y, P):
        q, v = y[:n], y[n:]
        J = cons.C_q(q, t, P)
        m = J.shape[0]
        A = jnp.block([[dyn.M(q, P), J.T], [J, jnp.zeros((m, m), y.dtype)]])
        b = jnp.concatenate([dyn.Q(q, v, t, P), cons.acceleration_rhs(q, v, t, P)])
        return jnp.concatenate([v, jnp.linalg.solve(A, b)[:n]])

    return rhs


def have_diffrax():
    try:
        import diffrax  # noqa: F401
    except ImportError:
        print("  diffrax is not installed (pip install diffrax): its peers are skipped",
              flush=True)
        return False
    return True


def diffrax_solver(model, times, rtol, atol, solver_name):
    """jit(vmap(diffeqsolve)) of the trajectories, run(y0s, params) -> (ys, accepted steps,
    rejected, ok); the params are an argument, so one compile serves every parameter set."""
    import diffrax

    solver = {"Tsit5": diffrax.Tsit5(), "Kvaerno5": diffrax.Kvaerno5()}[solver_name]
    term = diffrax.ODETerm(saddle_rhs(model))
    controller = diffrax.PIDController(rtol=rtol, atol=atol)
    ts = jnp.asarray(times)

    @jax.jit
    def run(y0s, P):
        def one(y0):
            sol = diffrax.diffeqsolve(term, solver, ts[0], ts[-1], None, y0, args=P,
                                      saveat=diffrax.SaveAt(ts=ts),
                                      stepsize_controller=controller, max_steps=100_000,
                                      throw=False)
            return (sol.ys, sol.stats["num_accepted_steps"], sol.stats["num_rejected_steps"],
                    sol.result == diffrax.RESULTS.successful)

        return jax.vmap(one)(y0s)

    return run


def run_diffrax(model, q0s, q_dot0s, times, rtol, atol, solver_name, repeats):
    """(q, q_dot, best wall time, compile time, accepted steps, rejected, failures)."""
    run = diffrax_solver(model, times, rtol, atol, solver_name)
    y0s = jnp.concatenate([jnp.asarray(q0s), jnp.asarray(q_dot0s)], axis=1)
    out, wall, comp = _timed(lambda: run(y0s, model.params), repeats)
    n = q0s.shape[1]
    ys, steps, rej, ok = (np.asarray(a) for a in out)
    return ys[..., :n], ys[..., n:], wall, comp, steps, rej, int((~ok).sum())


def scipy_rhs(model):
    """(fun, jac) for solve_ivp: jit-compiled JAX functions of (t, y), numpy in and out,
    compiled here."""
    dyn, P, n = model.dynamics, model.params, len(model.q0)

    def rhs(t, y):
        q_ddot = jaxmb.forward_accelerations(dyn, y[:n], y[n:], t, P).q_ddot
        return jnp.concatenate([y[n:], q_ddot])

    f = jax.jit(rhs)
    J = jax.jit(jax.jacfwd(rhs, argnums=1))

    # solve_ivp passes t as a float and as a numpy float64: one type, one compiled program
    def fun(t, y):
        return np.asarray(f(np.float64(t), y))

    def jac(t, y):
        return np.asarray(J(np.float64(t), y))

    y0 = np.concatenate([model.q0, np.zeros(n)])
    fun(0.0, y0)
    jac(0.0, y0)
    return fun, jac


def counting(base):
    """A subclass of a scipy OdeSolver that counts its accepted steps (in .count[0])."""
    count = [0]

    class Counted(base):
        def _step_impl(self):
            out = super()._step_impl()
            count[0] += bool(out[0])
            return out

    Counted.count = count
    Counted.__name__ = base.__name__
    return Counted


def run_scipy(method, fun, jac, q0s, q_dot0s, times, rtol, atol, repeats):
    """(q, q_dot, best wall time, accepted steps, nfev, njev, failures) of solve_ivp over the
    trajectories one after another."""
    from scipy.integrate import DOP853, Radau, solve_ivp

    cls = counting({"DOP853": DOP853, "Radau": Radau}[method])
    kw = dict(jac=jac) if method == "Radau" else {}
    S, n = q0s.shape
    best = np.inf
    for _ in range(repeats):
        qs, qds = np.full((S, len(times), n), np.nan), np.full((S, len(times), n), np.nan)
        steps, nfev, njev, fails = np.zeros(S, int), np.zeros(S, int), np.zeros(S, int), 0
        t0 = time.perf_counter()
        for i in range(S):
            cls.count[0] = 0
            sol = solve_ivp(fun, (times[0], times[-1]), np.concatenate([q0s[i], q_dot0s[i]]),
                            method=cls, t_eval=times, rtol=rtol, atol=atol, **kw)
            k = sol.y.shape[1]
            qs[i, :k], qds[i, :k] = sol.y[:n].T, sol.y[n:].T
            steps[i], nfev[i], njev[i] = cls.count[0], sol.nfev, sol.njev
            fails += sol.status != 0
        best = min(best, time.perf_counter() - t0)
    return qs, qds, best, steps, nfev, njev, int(fails)


# ---------------------------------------------------------------------------------- report


def _si(x):
    return f"{x / 1e3:.1f}k" if x >= 1e3 else f"{x:.1f}" if x >= 10 else f"{x:.2f}"


def main_table(res):
    c = res["config"]
    lines = [f"Device: {res['device']}. Double pendulum (n = 6, m = 4), {c['batch']:,} "
             f"trajectories released from rest at angles uniform in [-{ANGLE}, {ANGLE}] rad, "
             f"{c['t_end']:g} s, {c['outputs']} outputs; rtol {c['rtol']:g}, atol "
             f"{c['atol']:g} unless said. Errors and drifts over the scipy subsample.", "",
             "| peer | trajectories | traj/s | compile s | steps / traj | f evals / traj "
             "| max err q | max\\|C\\| | energy drift | speed vs fastest scipy |",
             "|" + " --- |" * 10]
    best = res["fastest_scipy"]
    for name, r in res["peers"].items():
        ratio = r["traj_per_s"] / res["peers"][best]["traj_per_s"]
        lines.append(
            f"| {name} | {r['trajectories']:,} | {_si(r['traj_per_s'])} | "
            f"{r['compile_s']:.1f} | {r['steps_mean']:.0f} | {r['nfev_mean']:.0f} | "
            f"{r['err_q']:.1e} | {r['drift_C']:.1e} | {r['energy_drift']:.1e} | "
            f"{ratio:.{1 if ratio >= 1 else 2}f}x |")
    lines += ["", res["target"]["line"], "", res["notes"]]
    return "\n".join(lines)


def breakdown_table(rows, device):
    lines = ["", f"Where jaxmb's time goes ({device}); steps: accepted + rejected, per "
             "trajectory; us/step: wall time over all trajectories' steps.", "",
             "| configuration | trajectories | traj/s | us/step | lanes busy | compile s |",
             "|" + " --- |" * 6]
    for r in rows:
        lines.append(f"| {r['name']} | {r['trajectories']:,} | {_si(r['traj_per_s'])} | "
                     f"{r['us_per_step']:.1f} | "
                     + ("-" if r["busy"] is None else f"{100 * r['busy']:.0f}%")
                     + f" | {r['compile_s']:.1f} |")
    return "\n".join(lines)


def stiff_table(st):
    lines = ["", "Stiff case: a bob on a critically damped spring (no constraints), 1 s from the "
             f"horizontal, rtol {STIFF_RTOL:g}, atol {STIFF_ATOL:g}; err: max |q(1 s) - "
             "q_ref| (jaxmb at rtol 1e-11).", "",
             "| k (N/m) | method | steps (rejected) | ms | err |", "|" + " --- |" * 5]
    names = {"jaxmb": "jaxmb dopri5", "jaxmb GA": "jaxmb generalized-alpha"}
    for r in st["rows"]:
        for key, v in r.items():
            if not isinstance(v, dict):
                continue
            rej = v.get("rejected", v.get("njev"))
            what = "jac" if "njev" in v else "rej."
            lines.append(f"| {r['k']:.0e} | {names.get(key, key)} | {v['steps']} ({rej} {what}) "
                         f"| {1e3 * v['wall_s']:.1f} | {v['err']:.1e} |")
    lines += ["", f"jaxmb compile: dopri5 {st['compile_s']:.1f} s, generalized-alpha "
              f"{st['compile_ga_s']:.1f} s (one for all k: k is a parameter).", "",
              st["verdict"]]
    return "\n".join(lines)


# ------------------------------------------------------------------------------- main part


def bench(args, device):
    B = args.batch
    S = min(args.sample, B)
    SR = min(args.radau_sample, S)
    times = np.linspace(0.0, T_END, N_OUT)
    model, q0s, q_dot0s = problem(B, args.seed)
    check = checks(model)
    peers, raw = {}, {}

    print(f"jaxmb on {B:,} trajectories ...", flush=True)
    for name, tol in (("jaxmb", 1.0), ("jaxmb tight", 0.1)):
        sim, wall, comp = run_jaxmb(model, q0s, q_dot0s, times, RTOL * tol, ATOL * tol,
                                    args.repeats, compile_run=(tol == 1.0))
        status = np.asarray(sim.status)
        ok = np.all(np.asarray(sim.ok), axis=1)  # OK or REDUNDANT at every time
        steps, rej = np.asarray(sim.steps), np.asarray(sim.rejected)
        total = steps + rej
        c_all, e_all = check(sim.q, sim.q_dot, times)
        raw[name] = (np.asarray(sim.q)[:S], np.asarray(sim.q_dot)[:S])
        peers[name] = dict(
            trajectories=B, rtol=RTOL * tol, atol=ATOL * tol, wall_s=wall,
            traj_per_s=B / wall, compile_s=comp, steps_mean=float(steps.mean()),
            steps_max=int(steps.max()), rejected_mean=float(rej.mean()),
            nfev_mean=float(EVALS_PER_STEP * total.mean() + N_OUT + 1),
            failed=int((~ok).sum()), statuses=sorted({int(s) for s in status[~ok, -1]}),
            drift_C_all=float(np.nanmax(c_all)), energy_drift_all=float(np.nanmax(e_all)),
            drift_reported=float(np.nanmax(np.asarray(sim.drift))),
            us_per_step=1e6 * wall / total.sum(), us_per_lane_step=1e6 * wall / (B * total.max()),
            busy=float(total.mean() / total.max()))
        p = peers[name]
        print(f"  {name:>12} (rtol {RTOL * tol:.0e}): {p['traj_per_s']:.1f} traj/s, "
              f"{wall:.2f} s, compile {comp:.1f} s, steps {p['steps_mean']:.0f} mean "
              f"{p['steps_max']} max, {p['rejected_mean']:.0f} rejected; {p['failed']} failed; "
              f"{p['us_per_step']:.1f} us/step, lanes busy {100 * p['busy']:.0f}%", flush=True)

    fun, jac = scipy_rhs(model)
    y0 = np.concatenate([q0s[0], q_dot0s[0]])
    lat = {}
    for label, fn, k in (("rhs", fun, 2000), ("jacobian", jac, 200)):
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(k):
                fn(np.float64(0.5), y0)
            best = min(best, (time.perf_counter() - t0) / k)
        lat[label] = 1e6 * best
    print(f"scipy right-hand side: {lat['rhs']:.1f} us a call, Jacobian {lat['jacobian']:.1f} "
          f"us a call (jit-compiled JAX, numpy in and out)", flush=True)

    for method, count, reps in (("DOP853", S, args.repeats), ("Radau", SR, 1)):
        print(f"scipy {method} on {count} ...", flush=True)
        q, qd, wall, steps, nfev, njev, fails = run_scipy(
            method, fun, jac, q0s[:count], q_dot0s[:count], times, RTOL, ATOL, reps)
        raw[method] = (q, qd)
        peers[method] = dict(trajectories=count, rtol=RTOL, atol=ATOL, wall_s=wall,
                             traj_per_s=count / wall, compile_s=0.0,
                             steps_mean=float(steps.mean()), steps_max=int(steps.max()),
                             nfev_mean=float(nfev.mean()), njev_mean=float(njev.mean()),
                             failed=fails)
        print(f"  {method:>12}: {count / wall:.2f} traj/s, {wall / count:.3f} s each, steps "
              f"{steps.mean():.0f}, nfev {nfev.mean():.0f}, njev {njev.mean():.0f}, "
              f"{fails} failed", flush=True)

    if have_diffrax():
        for solver_name, count in (("Tsit5", B), ("Kvaerno5", S)):
            name = f"diffrax {solver_name}"
            print(f"{name} on {count} ...", flush=True)
            q, qd, wall, comp, steps, rej, fails = run_diffrax(
                model, q0s[:count], q_dot0s[:count], times, RTOL, ATOL, solver_name,
                args.repeats)
            raw[name] = (q[:S], qd[:S])
            peers[name] = dict(trajectories=count, rtol=RTOL, atol=ATOL, wall_s=wall,
                               traj_per_s=count / wall, compile_s=comp,
                               steps_mean=float(steps.mean()), steps_max=int(steps.max()),
                               rejected_mean=float(rej.mean()),
                               nfev_mean=float(np.nan), failed=fails)
            print(f"  {name:>16}: {count / wall:.2f} traj/s, compile {comp:.1f} s, steps "
                  f"{steps.mean():.0f} ({rej.mean():.0f} rejected), {fails} failed", flush=True)

    print(f"reference: DOP853 at rtol {REF_RTOL:g} on {S} ...", flush=True)
    q_ref, _, ref_wall, *_ = run_scipy("DOP853", fun, jac, q0s[:S], q_dot0s[:S], times,
                                       REF_RTOL, REF_ATOL, 1)
    ref = dict(method="DOP853", rtol=REF_RTOL, atol=REF_ATOL, trajectories=S, wall_s=ref_wall)
    if not args.quick:
        sim, _, _ = run_jaxmb(model, q0s[:S], q_dot0s[:S], times, CHECK_RTOL, CHECK_ATOL, 1,
                              compile_run=False)
        ref["check"] = f"jaxmb at rtol {CHECK_RTOL:g}, atol {CHECK_ATOL:g}"
        ref["check_diff_q"] = float(np.nanmax(np.abs(np.asarray(sim.q) - q_ref)))
        print(f"  reference against jaxmb at rtol {CHECK_RTOL:g}: max |dq| "
              f"{ref['check_diff_q']:.1e}", flush=True)

    for name, (q, qd) in raw.items():
        k = len(q)
        c, e = check(q, qd, times)
        peers[name].update(err_q=float(np.nanmax(np.abs(q - q_ref[:k]))),
                           drift_C=float(np.nanmax(c)), energy_drift=float(np.nanmax(e)),
                           accuracy_over=k)
        p = peers[name]
        print(f"  {name:>12}: max err q {p['err_q']:.2e} over {k}, max|C| {p['drift_C']:.1e}, "
              f"energy drift {p['energy_drift']:.1e}", flush=True)

    fastest = max(("DOP853", "Radau"), key=lambda p: peers[p]["traj_per_s"])
    target = judge(peers, fastest)
    if "diffrax Tsit5" in peers:
        d = peers["diffrax Tsit5"]
        for name in ("jaxmb", "jaxmb tight"):
            j = peers[name]
            if j["err_q"] <= d["err_q"] and j["failed"] == 0:
                target["diffrax"] = (
                    f"Against diffrax Tsit5 (the fastest JAX peer; rtol {d['rtol']:g}, max err "
                    f"q {d['err_q']:.1e}): {name} (max err q {j['err_q']:.1e}) is "
                    f"{j['traj_per_s'] / d['traj_per_s']:.1f}x per trajectory.")
                break
        else:
            target["diffrax"] = "No jaxmb run is as accurate as diffrax Tsit5."
        target["line"] += " " + target["diffrax"]
    notes = (f"scipy runs the first {S} trajectories (Radau the first {SR}) in a Python loop; "
             f"jaxmb all {B:,} (its errors over the same first {S}). f evals: scipy's nfev "
             f"(Radau's counts its Newton iterations too; its Jacobians come on top), jaxmb's "
             f"saddle-point solves ({EVALS_PER_STEP} per attempted step, one per output). "
             f"scipy's right-hand side costs {lat['rhs']:.0f} us a call, the Jacobian "
             f"{lat['jacobian']:.0f} us. "
             f"jaxmb: {peers['jaxmb']['us_per_step']:.1f} us per step of a trajectory, "
             f"{peers['jaxmb']['us_per_lane_step']:.1f} us per step of the slowest times "
             f"{B:,} lanes (lanes busy {100 * peers['jaxmb']['busy']:.0f}%); "
             f"{sum(peers[p]['failed'] for p in peers)} runs failed. Reference: DOP853 at "
             f"rtol {REF_RTOL:g}" + (f", within {ref['check_diff_q']:.0e} of {ref['check']}."
                                     if "check_diff_q" in ref else "."))
    return dict(config=dict(batch=B, sample=S, radau_sample=SR, t_end=T_END, outputs=N_OUT,
                            angles=[-ANGLE, ANGLE], rtol=RTOL, atol=ATOL, seed=args.seed,
                            repeats=args.repeats),
                device=device, peers=peers, fastest_scipy=fastest, target=target,
                reference=ref, latency_us=lat, notes=notes)


def judge(peers, fastest):
    sc = peers[fastest]
    line = None
    for name in ("jaxmb", "jaxmb tight"):
        j = peers[name]
        if j["err_q"] <= sc["err_q"] and j["failed"] == 0:
            ratio = j["traj_per_s"] / sc["traj_per_s"]
            met = ratio >= TARGET
            line = (f"Target (jaxmb >= {TARGET:g}x the fastest scipy method, {fastest}, per "
                    f"trajectory at equal or better accuracy): {'MET' if met else 'NOT MET'}: "
                    f"{name} (rtol {j['rtol']:g}, max err q {j['err_q']:.1e}) is {ratio:.1f}x "
                    f"{fastest} (rtol {sc['rtol']:g}, max err q {sc['err_q']:.1e}).")
            return dict(met=bool(met), ratio=ratio, jaxmb_run=name, scipy=fastest, line=line)
    j = peers["jaxmb tight"]
    ratio = j["traj_per_s"] / sc["traj_per_s"]
    line = (f"Target NOT MET: no jaxmb run is as accurate as {fastest} (max err q "
            f"{sc['err_q']:.1e}; jaxmb tight {j['err_q']:.1e}, {ratio:.1f}x as fast).")
    return dict(met=False, ratio=ratio, jaxmb_run=None, scipy=fastest, line=line)


# ------------------------------------------------------------------------------- breakdown


def _row(name, B, wall, comp, steps, lanes=True):
    """A breakdown row; ``lanes``: the trajectories run as lanes of one vmap (busy: the mean
    over the most steps), else one after another (busy does not apply)."""
    steps = np.asarray(steps)
    return dict(name=name, trajectories=B, traj_per_s=B / wall, wall_s=wall, compile_s=comp,
                us_per_step=1e6 * wall / steps.sum(),
                busy=float(steps.mean() / steps.max()) if lanes else None)


def _timed(call, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(call())
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(call())
        best = min(best, time.perf_counter() - t0)
    return out, best, max(first - best, 0.0)


def breakdown(args, device):
    B = 50 if args.quick else 200
    chunk = B // 4
    model, q0s, q_dot0s = problem(B, args.seed)
    dyn, P = model.dynamics, model.params
    times = np.linspace(0.0, T_END, N_OUT)
    rows = []

    def batch(ts):
        return lambda: jaxmb.simulate_batch(dyn, q0s, q_dot0s, ts, P, rtol=RTOL, atol=ATOL,
                                            max_steps=MAX_STEPS)

    for name, ts in (("simulate_batch, 101 outputs", times),
                     ("simulate_batch, outputs at 0 and 10 s only", times[[0, -1]])):
        sim, wall, comp = _timed(batch(ts), args.repeats)
        rows.append(_row(name, B, wall, comp, np.asarray(sim.steps) + np.asarray(sim.rejected)))
        print(f"  {name}: {B / wall:.1f} traj/s", flush=True)

    def one(x):
        return jaxmb.simulate(dyn, x[0], x[1], jnp.asarray(times), P, rtol=RTOL, atol=ATOL,
                              max_steps=MAX_STEPS)

    chunked = jax.jit(lambda a, b: jax.lax.map(one, (a, b), batch_size=chunk))
    sim, wall, comp = _timed(lambda: chunked(q0s, q_dot0s), args.repeats)
    name = f"jax.lax.map over chunks of {chunk} (vmap inside)"
    rows.append(_row(name, B, wall, comp, np.asarray(sim.steps) + np.asarray(sim.rejected)))
    print(f"  {name}: {B / wall:.1f} traj/s", flush=True)

    k = 5
    single = jax.jit(lambda a, b: one((a, b)))
    jax.block_until_ready(single(q0s[0], q_dot0s[0]))
    best, steps = np.inf, []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        steps = []
        for i in range(k):
            s = jax.block_until_ready(single(q0s[i], q_dot0s[i]))
            steps.append(int(s.steps) + int(s.rejected))
        best = min(best, time.perf_counter() - t0)
    rows.append(_row("jaxmb.simulate, one trajectory at a time", k, best, 0.0, steps,
                     lanes=False))
    print(f"  one at a time: {k / best:.1f} traj/s", flush=True)

    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")
    cmd = [sys.executable, os.path.abspath(__file__), "--child", "--batch", str(B),
           "--seed", str(args.seed), "--repeats", str(args.repeats)]
    try:
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
        rows += json.loads([ln for ln in out.splitlines() if ln.startswith("[")][-1])
    except subprocess.CalledProcessError as err:
        print(f"  the child process with {os.cpu_count()} devices failed:\n{err.stderr[-2000:]}")
    return rows


def _child(args):
    """In a process that sees one XLA CPU device per core: devices="all", and a vmap whose
    batch is sharded over the devices."""
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as Spec

    B = args.batch
    model, q0s, q_dot0s = problem(B, args.seed)
    dyn, P = model.dynamics, model.params
    times = np.linspace(0.0, T_END, N_OUT)
    D = len(jax.devices())
    rows = []
    sim, wall, comp = _timed(lambda: jaxmb.simulate_batch(
        dyn, q0s, q_dot0s, times, P, rtol=RTOL, atol=ATOL, max_steps=MAX_STEPS,
        devices="all"), args.repeats)
    rows.append(_row(f"simulate_batch(devices='all'), {D} CPU devices (one trajectory after "
                     "another on each)", B, wall, comp,
                     np.asarray(sim.steps) + np.asarray(sim.rejected), lanes=False))
    sharding = NamedSharding(Mesh(np.array(jax.devices()), ("batch",)), Spec("batch"))
    run = jax.jit(jax.vmap(lambda q, v: jaxmb.simulate(dyn, q, v, jnp.asarray(times), P,
                                                       rtol=RTOL, atol=ATOL,
                                                       max_steps=MAX_STEPS)))
    a, b = jax.device_put(q0s, sharding), jax.device_put(q_dot0s, sharding)
    sim, wall, comp = _timed(lambda: run(a, b), args.repeats)
    rows.append(_row(f"jit(vmap(simulate)), batch sharded over {D} CPU devices", B, wall, comp,
                     np.asarray(sim.steps) + np.asarray(sim.rejected)))
    print(json.dumps(rows))


# ----------------------------------------------------------------------------------- stiff


def spring_pendulum():
    """The pendulum of jaxmb.models.pendulum with its rod replaced by a spring-damper of
    stiffness k and damping c from the pivot to the bob (mass m; a rotary inertia I, so that
    the bob's angle, which nothing drives, has mass): 3 coordinates, no constraints."""
    from jaxmb.mechanisms import Mechanism, param, planar

    mech = Mechanism("planar", name="spring_pendulum", gravity=(0.0, -param("g")))
    bob = mech.add_body("bob", mass=param("m"), inertia=param("I"))
    mech.add(planar.spring_damper(mech.ground, bob, (0.0, 0.0), (0.0, 0.0),
                                  stiffness=param("k"), damping=param("c"), length=param("L")))
    params = {"m": 1.0, "I": 1.0, "g": 9.81, "L": 1.0, "k": 1e6, "c": 2e3}
    return mech.to_model(params, np.array([1.0, 0.0, 0.0]), "bob on a spring-damper", None)


def stiff(args, device):
    from scipy.integrate import DOP853, Radau, solve_ivp

    model = spring_pendulum()
    dyn = model.dynamics
    q0, qd0 = model.q0, np.zeros(3)
    times = np.linspace(0.0, 1.0, 11)
    q0, qd0 = (np.asarray(x) for x in jaxmb.consistent_initial_state(
        dyn, q0, qd0, 0.0, model.params)[:2])

    def jx(P, rtol, atol, method="dopri5"):
        return jax.block_until_ready(jaxmb.simulate(dyn, q0, qd0, times, P, rtol=rtol,
                                                    atol=atol, max_steps=MAX_STEPS,
                                                    method=method))

    def params(k):
        m = model.params["m"]
        return dict(model.params, k=float(k), c=float(2.0 * np.sqrt(k * m)))

    t0 = time.perf_counter()
    jx(params(STIFF_K[0]), STIFF_RTOL, STIFF_ATOL)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jx(params(STIFF_K[0]), STIFF_RTOL, STIFF_ATOL, "generalized-alpha")
    first_ga = time.perf_counter() - t0
    diffrax = have_diffrax()
    if diffrax:  # (one compile for all k, as jaxmb's)
        kvaerno = diffrax_solver(model, times, STIFF_RTOL, STIFF_ATOL, "Kvaerno5")
    rows, comp, comp_ga = [], None, None
    for k in STIFF_K:
        P = params(k)
        ref = np.asarray(jx(P, 1e-11, 1e-13).q[-1])
        best = np.inf
        for _ in range(max(args.repeats, 3)):
            t0 = time.perf_counter()
            sim = jx(P, STIFF_RTOL, STIFF_ATOL)
            best = min(best, time.perf_counter() - t0)
        comp = max(first - best, 0.0) if comp is None else comp
        row = dict(k=k, c=P["c"], jaxmb=dict(
            steps=int(sim.steps), rejected=int(sim.rejected), wall_s=best,
            err=float(np.max(np.abs(np.asarray(sim.q[-1]) - ref))),
            ok=bool(np.all(np.asarray(sim.status) == 0))))
        best = np.inf
        for _ in range(max(args.repeats, 3)):
            t0 = time.perf_counter()
            sim = jx(P, STIFF_RTOL, STIFF_ATOL, "generalized-alpha")
            best = min(best, time.perf_counter() - t0)
        comp_ga = max(first_ga - best, 0.0) if comp_ga is None else comp_ga
        row["jaxmb GA"] = dict(
            steps=int(sim.steps), rejected=int(sim.rejected), wall_s=best,
            err=float(np.max(np.abs(np.asarray(sim.q[-1]) - ref))),
            ok=bool(np.all(np.asarray(sim.status) == 0)))
        if diffrax:
            y0 = jnp.concatenate([jnp.asarray(q0), jnp.asarray(qd0)])[None]
            out, wall, comp_d = _timed(lambda y0=y0, P=P: kvaerno(y0, P), max(args.repeats, 3))
            row["diffrax Kvaerno5"] = dict(
                steps=int(out[1][0]), rejected=int(out[2][0]), wall_s=wall, compile_s=comp_d,
                err=float(np.max(np.abs(np.asarray(out[0][0, -1, :3]) - ref))),
                ok=bool(out[3][0]))
        m_k = spring_model_rhs(dyn, P)
        for name, base in (("Radau", Radau), ("DOP853", DOP853)):
            cls = counting(base)
            kw = dict(jac=m_k[1]) if name == "Radau" else {}
            best = np.inf
            for _ in range(args.repeats):
                cls.count[0] = 0
                t0 = time.perf_counter()
                sol = solve_ivp(m_k[0], (0.0, 1.0), np.concatenate([q0, qd0]), method=cls,
                                t_eval=times, rtol=STIFF_RTOL, atol=STIFF_ATOL, **kw)
                best = min(best, time.perf_counter() - t0)
            row[name] = dict(steps=cls.count[0], nfev=int(sol.nfev), njev=int(sol.njev),
                             wall_s=best, err=float(np.max(np.abs(sol.y[:3, -1] - ref))),
                             ok=sol.status == 0)
        rows.append(row)
        print("  k " + f"{k:.0e}: " + "; ".join(
            f"{name} {row[name]['steps']} steps {1e3 * row[name]['wall_s']:.1f} ms err "
            f"{row[name]['err']:.1e}" for name in row if isinstance(row[name], dict)),
            flush=True)
    parts = [f"k {r['k']:.0e}: {r['jaxmb']['steps'] / r['Radau']['steps']:.1f}x Radau's "
             f"steps, {r['Radau']['wall_s'] / r['jaxmb']['wall_s']:.1f}x faster"
             for r in rows]
    verdict = ("jaxmb dopri5's explicit steps grow about as sqrt(k) (the step is held at the "
               "stability limit of the radial mode), Radau's far less: "
               + "; ".join(parts) + " (Radau's time is mostly scipy's per-step work in Python)."
               " jaxmb generalized-alpha: " + "; ".join(
                   f"k {r['k']:.0e}: {r['jaxmb GA']['steps']} steps, "
                   f"{r['jaxmb']['wall_s'] / r['jaxmb GA']['wall_s']:.1f}x faster than dopri5"
                   for r in rows) + ".")
    return dict(rows=rows, compile_s=comp, compile_ga_s=comp_ga, rtol=STIFF_RTOL,
                atol=STIFF_ATOL, device=device, verdict=verdict)


def spring_model_rhs(dyn, P):
    """(fun, jac) for solve_ivp of the spring pendulum, as scipy_rhs."""
    def rhs(t, y):
        q_ddot = jaxmb.forward_accelerations(dyn, y[:3], y[3:], t, P).q_ddot
        return jnp.concatenate([y[3:], q_ddot])

    f, J = jax.jit(rhs), jax.jit(jax.jacfwd(rhs, argnums=1))
    y0 = np.zeros(6)
    f(np.float64(0.0), y0)
    J(np.float64(0.0), y0)
    return (lambda t, y: np.asarray(f(np.float64(t), y))), \
        (lambda t, y: np.asarray(J(np.float64(t), y)))


# ------------------------------------------------------------------------------------ main


def _commit():
    """The jaxmb checkout's commit, with "+changes" when its package files differ from it."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, text=True,
                              capture_output=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "jaxmb"], cwd=root, text=True,
                               capture_output=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("+changes" if dirty else "")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, help="trajectories for jaxmb (default 1,000)")
    ap.add_argument("--sample", type=int, help="trajectories for scipy DOP853 (default 20)")
    ap.add_argument("--radau-sample", type=int, help="trajectories for scipy Radau (default 5)")
    ap.add_argument("--quick", action="store_true",
                    help="100 trajectories, scipy on 5, Radau on 1, one timed run")
    ap.add_argument("--breakdown", action="store_true", help="where jaxmb's time goes")
    ap.add_argument("--stiff", action="store_true", help="the stiff spring pendulum")
    ap.add_argument("--only", action="store_true",
                    help="skip the main comparison (with --breakdown or --stiff)")
    ap.add_argument("--sync-dispatch", action="store_true",
                    help="jax_cpu_enable_async_dispatch=False: small computations (scipy's "
                    "right-hand side) run inline, without a hand-over to another thread")
    ap.add_argument("--repeats", type=int, help="timed runs after the first (default 2; "
                    "--quick 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    quick = dict(batch=100, sample=5, radau_sample=1, repeats=1)
    full = dict(batch=1000, sample=20, radau_sample=5, repeats=2)
    for key, value in (quick if args.quick else full).items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.sync_dispatch:
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    if args.child:
        return _child(args)

    device = f"{jax.devices()[0].device_kind} ({jax.devices()[0].platform}), " \
             f"{os.cpu_count()} CPU cores, {platform.processor() or platform.machine()}"
    print(f"jax {jax.__version__}, jaxmb {jaxmb.__version__}; {device}; float64")
    result = dict(device=device, jax=jax.__version__, jaxmb=jaxmb.__version__,
                  jaxmb_commit=_commit(), sync_dispatch=args.sync_dispatch)
    md = []
    if not args.only:
        res = bench(args, device)
        result["main"] = res
        md.append(main_table(res))
    if args.breakdown:
        print("breakdown ...", flush=True)
        rows = breakdown(args, device)
        result["breakdown"] = rows
        md.append(breakdown_table(rows, device))
    if args.stiff:
        print("stiff case ...", flush=True)
        st = stiff(args, device)
        result["stiff"] = st
        md.append(stiff_table(st))
    md = "\n".join(md)
    print()
    print(md)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "dynamics.json"), "w") as fh:
        json.dump(result, fh, indent=2, default=float)
    with open(os.path.join(args.out, "dynamics.md"), "w") as fh:
        fh.write(md + "\n")


if __name__ == "__main__":
    main()
