"""A spatial mechanism built from joints, analysed over a turn.

    python examples/spatial_slider_crank.py [--steps 120]

The spatial slider-crank of jaxmb.models.spatial_slider_crank is assembled from a revolute,
a spherical, a universal and a translational joint and a rotation driver (Euler parameters
p = [e0, e1, e2, e3], scalar first, with p^T p = 1 added for each body). The analysis is
checked against the closed-form slider position, the crank's angular velocity against its
driver, and the normalisation constraint along the way.
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxmb  # noqa: E402
from jaxmb import models, rotations  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--steps", type=int, default=120)
args = parser.parse_args()

mech = models.spatial_slider_crank_mechanism()  # the Mechanism behind the model
print(mech.describe())
m = models.spatial_slider_crank(crank=0.1, rod=0.3, offset=0.1, omega=2.0)
print("degrees of freedom at q0:", mech.degrees_of_freedom(m.q0, 0.0, m.params))

times = np.linspace(0.0, np.pi, args.steps + 1)  # one turn at omega = 2
res = jaxmb.kinematic_analysis(m.constraints, m.q0, times, m.params)
print(res.summary())

q, q_dot = np.asarray(res.q), np.asarray(res.q_dot)
ref = models.spatial_slider_crank_closed_form(2.0 * times, 0.1, 0.3, 0.1)
i = m.coordinate_names.index("x_slider")
print(f"slider x: max |jaxmb - closed form| = {np.max(np.abs(q[:, i] - ref[:, i])):.1e}")
omega = np.asarray(rotations.angular_velocity(q[:, 3:7], q_dot[:, 3:7]))
print(f"crank angular velocity: max |omega - (0, 0, 2)| = "
      f"{np.max(np.abs(omega - [0.0, 0.0, 2.0])):.1e} rad/s")
p = q.reshape(len(times), 3, 7)[..., 3:]
print(f"normalisation: max |p^T p - 1| = {np.max(np.abs(np.sum(p * p, -1) - 1)):.1e}")
