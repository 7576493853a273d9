"""Kinematic analysis of the slider-crank over one crank turn, checked and plotted.

    python examples/slider_crank_analysis.py [--steps 200] [--out slider_crank.png]

Positions, velocities and accelerations of all nine coordinates come from one jit-compiled
scan (jaxmb.kinematic_analysis); the slider's are compared with the closed form
x3 = r cos(theta) + sqrt(l^2 - r^2 sin^2(theta)) and its derivatives, then plotted
(matplotlib, from the `plot` extra).
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxmb  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--steps", type=int, default=200)
parser.add_argument("--out", default="slider_crank.png", help="PNG file for the plot")
args = parser.parse_args()

crank, rod, omega = 0.2, 0.5, 2.0
m = jaxmb.models.slider_crank(crank, rod, omega)
times = np.linspace(0.0, 2 * np.pi / omega, args.steps + 1)
res = jaxmb.kinematic_analysis(m.constraints, m.q0, times, m.params)
print(res.summary())

th = omega * times
s = np.sqrt(rod**2 - (crank * np.sin(th)) ** 2)
x3 = crank * np.cos(th) + s
v3 = -crank * omega * np.sin(th) * (1 + crank * np.cos(th) / s)
a3 = -crank * omega**2 * (np.cos(th) + crank * (np.cos(2 * th) * s**2
                                                + (crank * np.sin(th) * np.cos(th)) ** 2)
                          / s**3)
i = m.coordinate_names.index("x3")
for label, ours, exact in (("x3", res.q[:, i], x3), ("x3_dot", res.q_dot[:, i], v3),
                           ("x3_ddot", res.q_ddot[:, i], a3)):
    print(f"{label:8s} max |jaxmb - closed form| = {np.max(np.abs(ours - exact)):.1e}")

try:
    from matplotlib.figure import Figure
except ImportError:
    raise SystemExit("the plot needs matplotlib: pip install 'jaxmb[plot]'") from None
fig = Figure(figsize=(7, 7), layout="constrained")
axes = fig.subplots(3, 1, sharex=True)
for ax, data, ylabel in zip(axes, (res.q, res.q_dot, res.q_ddot),
                            ("slider x3 [m]", "velocity [m/s]", "acceleration [m/s²]"),
                            strict=True):
    ax.plot(times, data[:, i])
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
axes[-1].set_xlabel("time t [s]")
fig.suptitle(f"slider-crank, crank {crank} m, rod {rod} m, {omega} rad/s")
fig.savefig(args.out, dpi=100)
print("wrote", args.out)
