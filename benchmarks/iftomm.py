"""The IFToMM multibody benchmark problems (the A series), simulated by jaxmb, in one table.

Each problem runs in its own Python process with JAX's persistent compilation cache off, over
the benchmark's specified time span, with 101 equally spaced outputs, at jaxmb's default
tolerances (rtol 1e-8, atol 1e-10), float64:

  A01  simple pendulum          jaxmb.models.pendulum(): a point mass on a 1 m link, released
                                from the horizontal; 10 s.
  A02  N-four-bar mechanism     jaxmb.models.n_four_bar(): N = 2, B0 starting at 1 m/s; 10 s;
                                redundant=True (the augmented Lagrangian solve takes it through
                                the horizontal, singular configurations).
  A03  Andrews' mechanism       jaxmb.models.andrews_squeezer(driven=False); 0.05 s.
  A04  Bricard's mechanism      jaxmb.models.bricard(): five rods, one redundant constraint;
                                10 s; redundant=True.
  A05  flyball governor         jaxmb.models.flyball_governor(): stiff spring-dampers in place
                                of the coupler rods; 10 s; rtol = atol = 1e-6 (see below), by
                                method="generalized-alpha" and by dopri5, one row each.

Per problem: accepted and rejected steps; the compile time (the first call's wall time minus
a warm one's); the warm wall time (median of three calls, each ended by block_until_ready);
the energy balance, max |E(t) - E(0) - W(t)| over the outputs, with E = T + V and W the work
of the driving torque (A03: tau (beta - beta0)) and of the dampers (A05: the integral of the
dampers' power, -q_dot . Q_damping with Q_damping the forces the damping coefficient gives, by
Simpson's rule over 1001 outputs, which A05 takes for it); no other problem has
a driver or a damper;
the constraint drift max|C|; and the error against a reference:
  A01  the exact solution, sin(theta / 2) = k sn(K(k) - t sqrt(g / L), k), k = sin(theta0 / 2)
       (scipy.special.ellipj): the largest distance of the bob from it;
  A02  the exact one-degree-of-freedom motion (jaxmb.models.n_four_bar_reference): of B0;
  A03  the published solution of the Test Set for IVP Solvers at t = 0.03 s: the largest
       error of the seven angles;
  A04  jaxmb itself at rtol 1e-11, atol 1e-13 (generalized-alpha does not take redundant
       constraints): of the point P3, the far end of rod 3;
  A05  dopri5 at rtol 1e-10, atol 1e-10 (the other method for the generalized-alpha row,
       itself for the dopri5 row): of s, the slider's height.
A05 runs at rtol = atol = 1e-6: at the default 1e-8 a second-order method needs about as many
steps as dopri5, whose steps the dampers' stiffness bounds at any tolerance.
OpenSim's published wall times (Intel i5-4570, OpenSim 3.2, their own tolerances: see the
specifications in github.com/RehabEngGroup/MBSbenchmarksInOpenSim) stand beside them.

    python benchmarks/iftomm.py                # all problems
    python benchmarks/iftomm.py A04            # some of them

Writes benchmarks/results/iftomm.json and iftomm.md (override with --out).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

OPENSIM_S = {"A01": 0.637, "A02": 0.455, "A03": 0.384, "A04": 0.258, "A05": 0.233}
NAMES = {"A01": "simple pendulum", "A02": "N-four-bar (N = 2)", "A03": "Andrews' mechanism",
         "A04": "Bricard's mechanism", "A05": "flyball governor"}

_CHILD = r"""
import json, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
import jaxmb
from jaxmb import models
from jaxmb.mechanisms import spatial

name, method = sys.argv[1], sys.argv[2]
redundant = None
tol = dict(rtol=1e-8, atol=1e-10)
outputs = 101
if name == "A01":
    m, T = models.pendulum(), 10.0
elif name == "A02":
    m, T, redundant = models.n_four_bar(), 10.0, True
elif name == "A03":
    m, T = models.andrews_squeezer(driven=False), 0.05
elif name == "A04":
    m, T, redundant = models.bricard(), 10.0, True
elif name == "A05":
    m, T, tol, outputs = models.flyball_governor(), 10.0, dict(rtol=1e-6, atol=1e-6), 1001
times = np.linspace(0.0, T, outputs)

def run(rtol=tol["rtol"], atol=tol["atol"], method=method):
    t0 = time.perf_counter()
    sim = jax.block_until_ready(jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, times, m.params,
                                               method=method, rtol=rtol, atol=atol,
                                               redundant=redundant))
    return time.perf_counter() - t0, sim

first, sim = run()
warm = sorted(run()[0] for _ in range(3))[1]
q, q_dot = np.asarray(sim.q), np.asarray(sim.q_dot)
reached = bool(np.isfinite(q).all())

def energy(qk, vk):
    if m.mechanism is not None:
        T_, V_ = m.mechanism.energy(qk, vk, m.params)
        return T_ + V_
    # Andrews: the kinetic energy, the spring's potential and minus the motor's work
    p = m.params
    ga = qk[2]
    xd = p["sd"] * jnp.cos(ga) + p["sc"] * jnp.sin(ga) + p["xb"]
    yd = p["sd"] * jnp.sin(ga) - p["sc"] * jnp.cos(ga) + p["yb"]
    length = jnp.sqrt((xd - p["xc"]) ** 2 + (yd - p["yc"]) ** 2)
    return (m.dynamics.kinetic_energy(qk, vk, p) + 0.5 * p["c0"] * (length - p["l0"]) ** 2
            - p["mom"] * (qk[0] - m.q0[0]))

E = np.asarray(jax.vmap(energy)(jnp.asarray(q), jnp.asarray(q_dot)))
if name == "A05":  # plus the work the dampers took out: their power is -q_dot . Q_damping,
    # Q_damping the part of the model's forces that its damping parameter c gives
    from scipy.integrate import cumulative_simpson
    undamped = dict(m.params, c=0.0)

    def damper_power(qk, vk):
        return -vk @ (m.dynamics.Q(qk, vk, 0.0, m.params) - m.dynamics.Q(qk, vk, 0.0, undamped))

    P = np.asarray(jax.vmap(damper_power)(jnp.asarray(q), jnp.asarray(q_dot)))
    E = E + np.concatenate([[0.0], cumulative_simpson(P, x=times)])
balance = float(np.nanmax(np.abs(E - E[0])))
if name == "A01":
    from scipy.special import ellipj, ellipk
    L, g = m.params["L"], m.params["g"]
    k = np.sin(np.pi / 4)
    sn = ellipj(ellipk(k * k) - times * np.sqrt(g / L), k * k)[0]
    angle = 2 * np.arcsin(k * sn)
    exact = np.stack([L * np.sin(angle), -L * np.cos(angle)], axis=1)
    error = float(np.nanmax(np.linalg.norm(q[:, :2] - exact, axis=1)))
elif name == "A02":
    phi, _ = models.n_four_bar_reference(times)
    B0 = q[:, :2] + 0.5 * np.stack([np.cos(q[:, 2]), np.sin(q[:, 2])], axis=1)
    error = float(np.nanmax(np.linalg.norm(B0 - np.stack([np.sin(phi), np.cos(phi)], 1), axis=1)))
elif name == "A03":
    t_ref, q_ref, _ = models.andrews_squeezer_reference()
    k = int(np.argmin(np.abs(times - t_ref)))
    error = float(np.max(np.abs(q[k] - q_ref)))
elif name == "A05":
    _, tight = run(1e-10, 1e-10, "dopri5")
    iz = m.coordinate_names.index("z_slider")
    error = float(np.nanmax(np.abs(q[:, iz] - np.asarray(tight.q)[:, iz])))
else:
    _, tight = run(1e-11, 1e-13)
    def p3(qs):
        return np.stack([np.asarray(spatial.point(jnp.asarray(r[14:21]), (0.0, 0.0, 0.5)))
                         for r in qs])
    error = float(np.nanmax(np.linalg.norm(p3(q) - p3(np.asarray(tight.q)), axis=1)))
n = int(m.q0.shape[0])
mm = int(np.asarray(m.constraints(m.q0, 0.0, m.params)).shape[0])
print(json.dumps(dict(n=n, m=mm, T=T, reached=reached, steps=int(sim.steps),
                      rejected=int(sim.rejected), first=first, compile=first - warm, warm=warm,
                      balance=balance, drift=float(np.nanmax(np.asarray(sim.drift))),
                      error=error, status=sim.summary().splitlines()[0])))
"""


def _child(name, method="dopri5"):
    env = dict(os.environ, JAXMB_NO_CACHE="1")
    out = subprocess.run([sys.executable, "-c", _CHILD, name, method], capture_output=True,
                         text=True,
                         env=env, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"{name} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _table(rows, device):
    lines = [f"Device: {device}. jaxmb dopri5, rtol 1e-8, atol 1e-10, float64, 101 outputs "
             f"(A05: rtol = atol = 1e-6, 1001 outputs, by each method); OpenSim 3.2 on an "
             f"Intel i5-4570 as published.", "",
             "| problem | n, m | span | steps (rejected) | compile | warm | OpenSim | "
             "energy balance | error vs reference | max\\|C\\| |",
             "| --- | --- | --: | --: | --: | --: | --: | --: | --: | --: |"]
    for label, r in rows.items():
        key, _, method = label.partition(" ")
        stopped = "" if r["reached"] else " (stopped early)"
        self_ref = " (self)" if key == "A04" or label == "A05 dopri5" else ""
        name = NAMES[key] + (f", {method}" if method else "")
        lines.append(
            f"| {key} {name} | {r['n']}, {r['m']} | {r['T']:g} s | {r['steps']}{stopped} "
            f"({r['rejected']}) | {r['compile']:.1f} s | {r['warm'] * 1e3:.0f} ms | "
            f"{OPENSIM_S[key]} s | {r['balance']:.1e} J | {r['error']:.1e}{self_ref} | "
            f"{r['drift']:.1e} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("problems", nargs="*", default=list(NAMES), metavar="A0k")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "iftomm"))
    args = ap.parse_args()
    unknown = [p for p in args.problems if p not in NAMES]
    if unknown:
        ap.error(f"unknown problems {unknown}; choose from {list(NAMES)}")
    device = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores (CPU)"
    rows = {}
    for key in args.problems:
        for method in ("generalized-alpha", "dopri5") if key == "A05" else ("dopri5",):
            label = f"{key} {method}" if key == "A05" else key
            rows[label] = _child(key, method)
            print(label, rows[label], flush=True)
    text = _table(rows, device)
    print(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(dict(device=device, rows=rows), indent=1))
    out.with_suffix(".md").write_text(text + "\n")


if __name__ == "__main__":
    main()
