"""The four-bar's two assembly modes: found from random guesses, then each followed in time.

    python examples/four_bar_assembly_modes.py [--guesses 2000] [--steps 120]

At a given crank angle a four-bar closes in two ways, "open" and "crossed" (mirror images
across the line from the crank tip to the rocker pivot). Newton from many random guesses
finds both; kinematic analysis started from each (one vmap over the two initial
configurations) stays on its mode for a whole crank turn. Both are checked against the
closed form.
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxmb  # noqa: E402
from jaxmb import models  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--guesses", type=int, default=2000)
parser.add_argument("--steps", type=int, default=120)
args = parser.parse_args()

m = models.four_bar()  # crank 1, coupler 3, rocker 2.5, ground 3; theta1 = pi/3 + t
geometry = {k: m.params[k] for k in ("crank", "coupler", "rocker", "ground")}
rng = np.random.default_rng(0)
guesses = rng.uniform(-4, 4, size=(args.guesses, 9))
guesses[:, 2] = m.params["theta0"]  # the crank angle is driven; the rest is random
sols = jaxmb.solve_batch(m.constraints, guesses, 0.0, m.params, damped=True)
print(sols.summary())
configs, counts = jaxmb.unique_solutions(sols, atol=1e-6, angles=[2, 5, 8])
print(f"{len(counts)} distinct configurations:")
exact = {mode: models.four_bar_closed_form(m.params["theta0"], mode=mode, **geometry)
         for mode in ("open", "crossed")}
wrap = np.zeros(9, bool)
wrap[[2, 5, 8]] = True
for q, c in zip(configs, counts, strict=True):
    def dist(ref, q=q):
        d = q - ref
        d[wrap] = (d[wrap] + np.pi) % (2 * np.pi) - np.pi
        return np.max(np.abs(d))

    mode = min(exact, key=lambda k: dist(exact[k]))
    print(f"  {mode:8s} reached by {c:5d} guesses, |q - closed form| = {dist(exact[mode]):.1e}")

times = np.linspace(0.0, 2 * np.pi, args.steps + 1)  # omega = 1: one crank turn
q0s = jnp.stack([exact["open"], exact["crossed"]])
res = jax.vmap(lambda q0: jaxmb.kinematic_analysis(m.constraints, q0, times, m.params))(q0s)
print(res.summary())
for lane, mode in enumerate(("open", "crossed")):
    ref = models.four_bar_closed_form(m.params["theta0"] + times, mode=mode, **geometry)
    d = np.asarray(res.q[lane]) - ref
    d[:, wrap] = (d[:, wrap] + np.pi) % (2 * np.pi) - np.pi
    lo, hi = np.degrees(ref[:, 8].min()), np.degrees(ref[:, 8].max())
    print(f"  {mode:8s} over a turn: max |q - closed form| = {np.max(np.abs(d)):.1e}, "
          f"rocker angle {lo:.1f} .. {hi:.1f} deg")
