"""The four tasks of the course assignment (docs/seed.md), each in a few lines of jaxmb.

    python examples/seed_tasks.py

1. The Z-X-Z rotation matrix for phi = theta = psi = 45 deg.
2. Euler angles and Euler parameters of a rotation by pi/6 about y.
3. The total derivatives C_dot and C_ddot of the seed's constraint system (eq. 11).
4. Newton-Raphson for the r-phi system (eqs. 15-16) from r = 4, phi = pi/4.
(``jaxmb demo`` prints the same with the report's values beside them.)
"""

import jax

jax.config.update("jax_enable_x64", True)  # jaxmb follows your dtype; it never sets this itself

import numpy as np  # noqa: E402

import jaxmb  # noqa: E402
from jaxmb import rotations as rot  # noqa: E402

np.set_printoptions(precision=6, suppress=True)

# Task 1: intrinsic Z-X-Z (A = A1 A2 A3), all three angles 45 degrees
A = rot.euler_to_matrix(np.deg2rad([45.0, 45.0, 45.0]), seq="ZXZ")
print("task 1: A =\n", np.asarray(A))

# Task 2: a rotation of pi/6 about the y axis
p = rot.axis_angle_to_euler_parameters(np.array([0.0, 1.0, 0.0]), np.pi / 6)
angles = rot.euler_parameters_to_euler(p, seq="ZXZ")
print("task 2: Z-X-Z angles", np.asarray(angles), "(= [pi/2, pi/6, -pi/2])")
print("        Euler parameters [e0, e1, e2, e3] =", np.asarray(p),
      "(= [cos(pi/12), 0, sin(pi/12), 0])")

# Task 3: C_dot and C_ddot of eq. (11) at one state, by automatic differentiation
m3 = jaxmb.models.seed_task3()
q = np.array([1.2, 0.7, 2.5, 0.3, 0.4, 0.5])
q_dot = np.array([0.5, -0.3, 0.8, 1.1, -0.6, 0.9])
q_ddot = np.array([-0.2, 0.4, 0.1, 0.3, 0.7, -0.5])
t = 0.8
print("task 3: C_dot  =", np.asarray(m3.constraints.C_dot(q, q_dot, t)))
print("        C_ddot =", np.asarray(m3.constraints.C_ddot(q, q_dot, q_ddot, t)))
ref_dot, ref_ddot = jaxmb.models.seed_task3_closed_form(q, q_dot, q_ddot, t)
err = max(np.max(np.abs(m3.constraints.C_dot(q, q_dot, t) - ref_dot)),
          np.max(np.abs(m3.constraints.C_ddot(q, q_dot, q_ddot, t) - ref_ddot)))
print(f"        the hand-derived closed forms (row 2 of C_ddot corrected) agree to {err:.1e}")

# Task 4: Newton-Raphson for C1 = c^2 + h^2 - r^2, C2 = c tan(phi) - h (c = 3, h = 4)
m4 = jaxmb.models.seed_task4()
sol = jaxmb.solve(m4.constraints, m4.q0, params=m4.params)
r, phi = np.asarray(sol.q)
print(f"task 4: r = {r:.6f}, phi = {phi:.6f} rad in {int(sol.steps)} iterations,",
      jaxmb.Status(int(sol.status)).name)
