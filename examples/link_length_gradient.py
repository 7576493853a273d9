"""Gradient of a trajectory with respect to a link length, through the kinematic analysis.

    python examples/link_length_gradient.py [--steps 120]

d x3(t) / d rod of the slider-crank, by forward-mode autodiff (jax.jacfwd) through
jaxmb.kinematic_analysis (implicit function theorem at each time), against the closed form
rod / sqrt(rod^2 - crank^2 sin^2(theta)) and central finite differences; then jax.grad of a
scalar design objective: the mean squared slider speed over a turn.
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxmb  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--steps", type=int, default=120)
args = parser.parse_args()

m = jaxmb.models.slider_crank()  # crank 0.2, rod 0.5, omega 2
crank, omega = m.params["crank"], m.params["omega"]
times = np.linspace(0.0, 2 * np.pi / omega, args.steps + 1)
i = m.coordinate_names.index("x3")


def analysis(rod):
    return jaxmb.kinematic_analysis(m.constraints, m.q0, times, dict(m.params, rod=rod))


def slider_x(rod):
    return analysis(rod).q[:, i]


rod = 0.5
dx_drod = jax.jacfwd(slider_x)(rod)
exact = rod / np.sqrt(rod**2 - (crank * np.sin(omega * times)) ** 2)
eps = 1e-6
fd = (slider_x(rod + eps) - slider_x(rod - eps)) / (2 * eps)
print(f"d x3 / d rod over a turn: {float(dx_drod.min()):.6f} .. {float(dx_drod.max()):.6f}")
print(f"  max |autodiff - closed form|        = {np.max(np.abs(dx_drod - exact)):.1e}")
print(f"  max |autodiff - finite differences| = {np.max(np.abs(dx_drod - fd)):.1e}")


def mean_square_speed(rod):
    return jnp.mean(analysis(rod).q_dot[:, i] ** 2)


g = jax.grad(mean_square_speed)(rod)
fd_g = (mean_square_speed(rod + eps) - mean_square_speed(rod - eps)) / (2 * eps)
print(f"mean slider speed^2 = {float(mean_square_speed(rod)):.6f} m^2/s^2, "
      f"d/d rod = {float(g):.6f} (finite differences {float(fd_g):.6f})")
