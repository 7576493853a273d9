"""Andrews' squeezing mechanism: seven planar bodies in relative angles (the "seven body
mechanism" of Hairer and Wanner, Solving ODEs II, sec. VII.7, and problem ``andrews`` of the
Test Set for IVP Solvers of Mazzia and Magherini, whose constants and reference solution are
used here).

The coordinates are q = (beta, Theta, gamma, Phi, delta, Omega, epsilon), seven angles; six
constraints close the mechanism's two loops. A motor turns the crank (beta) with a constant
torque against a spring, which makes it a standard stiff test of multibody integrators.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..constraints import Constraints
from ..dynamics import Dynamics
from ._model import Model

# the test set's constants (geometry in m, masses in kg, inertias in kg m^2)
CONSTANTS = dict(
    m1=0.04325, m2=0.00365, m3=0.02373, m4=0.00706, m5=0.07050, m6=0.00706, m7=0.05498,
    i1=2.194e-6, i2=4.410e-7, i3=5.255e-6, i4=5.667e-7, i5=1.169e-5, i6=5.667e-7,
    i7=1.912e-5,
    xa=-0.06934, ya=-0.00227, xb=-0.03635, yb=0.03273, xc=0.014, yc=0.072,
    d=28e-3, da=115e-4, e=2e-2, ea=1421e-5, rr=7e-3, ra=92e-5,
    ss=35e-3, sa=1874e-5, sb=1043e-5, sc=18e-3, sd=2e-2, ta=2308e-5, tb=916e-5,
    u=4e-2, ua=1228e-5, ub=449e-5, zf=2e-2, zt=4e-2, fa=1421e-5,
    c0=4530.0, l0=7785e-5, mom=33e-3,
)

# the consistent initial configuration at t = 0 (the test set's y(1..7)); velocities are zero
Q0 = np.array([-0.0617138900142764496358948458001, 0.0, 0.455279819163070380255912382449,
               0.222668390165885884674473185609, 0.487364979543842550225598953530,
               -0.222668390165885884674473185609, 1.23054744454982119249735015568])

COORDINATES = ("beta", "Theta", "gamma", "Phi", "delta", "Omega", "epsilon")


def loop_constraints(q, p):
    """The six closure equations g(q) = 0 of the two loops (the test set's g)."""
    be, th, ga, ph, de, om, ep = (q[i] for i in range(7))
    rr, d, ss, e, zt, zf, u = p["rr"], p["d"], p["ss"], p["e"], p["zt"], p["zf"], p["u"]
    crank_x = rr * jnp.cos(be) - d * jnp.cos(be + th)
    crank_y = rr * jnp.sin(be) - d * jnp.sin(be + th)
    return jnp.stack([
        crank_x - ss * jnp.sin(ga) - p["xb"],
        crank_y + ss * jnp.cos(ga) - p["yb"],
        crank_x - e * jnp.sin(ph + de) - zt * jnp.cos(de) - p["xa"],
        crank_y + e * jnp.cos(ph + de) - zt * jnp.sin(de) - p["ya"],
        crank_x - zf * jnp.cos(om + ep) - u * jnp.sin(ep) - p["xa"],
        crank_y - zf * jnp.sin(om + ep) + u * jnp.cos(ep) - p["ya"],
    ])


def mass_matrix(q, p):
    """The test set's 7 x 7 mass matrix (symmetric; the bodies' masses and inertias)."""
    th, ph, om = q[1], q[3], q[5]
    m2, da, rr, e, ea, zt = p["m2"], p["da"], p["rr"], p["e"], p["ea"], p["zt"]
    m4, m6, zf, fa, u = p["m4"], p["m6"], p["zf"], p["fa"], p["u"]
    i2, i4, i6 = p["i2"], p["i4"], p["i6"]
    coth, siph, siom = jnp.cos(th), jnp.sin(ph), jnp.sin(om)
    ee, zz = e - ea, zf - fa
    m11 = p["m1"] * p["ra"] ** 2 + m2 * (rr**2 - 2 * da * rr * coth + da**2) + p["i1"] + i2
    m21 = m2 * (da**2 - da * rr * coth) + i2
    m22 = m2 * da**2 + i2
    m33 = p["m3"] * (p["sa"] ** 2 + p["sb"] ** 2) + p["i3"]
    m44 = m4 * ee**2 + i4
    m54 = m4 * (ee**2 + zt * ee * siph) + i4
    m55 = (m4 * (zt**2 + 2 * zt * ee * siph + ee**2) + p["m5"] * (p["ta"] ** 2 + p["tb"] ** 2)
           + i4 + p["i5"])
    m66 = m6 * zz**2 + i6
    m76 = m6 * (zz**2 - u * zz * siom) + i6
    m77 = m6 * (zz**2 - 2 * u * zz * siom + u**2) + p["m7"] * (p["ua"] ** 2 + p["ub"] ** 2) \
        + i6 + p["i7"]
    z = jnp.zeros_like(m11)
    return jnp.stack([
        jnp.stack([m11, m21, z, z, z, z, z]),
        jnp.stack([m21, m22, z, z, z, z, z]),
        jnp.stack([z, z, m33, z, z, z, z]),
        jnp.stack([z, z, z, m44, m54, z, z]),
        jnp.stack([z, z, z, m54, m55, z, z]),
        jnp.stack([z, z, z, z, z, m66, m76]),
        jnp.stack([z, z, z, z, z, m76, m77]),
    ])


def forces(q, q_dot, t, p):
    """The test set's applied forces: the motor torque ``mom`` on the crank, the spring
    (stiffness c0, free length l0) between the triangle's point D and the ground point C, and
    the bodies' quadratic-velocity terms in these relative angles."""
    th, ga, ph, om = q[1], q[2], q[3], q[5]
    bep, thp, php, dep, omp, epp = q_dot[0], q_dot[1], q_dot[3], q_dot[4], q_dot[5], q_dot[6]
    coga, siga = jnp.cos(ga), jnp.sin(ga)
    sd, sc = p["sd"], p["sc"]
    xd = sd * coga + sc * siga + p["xb"]
    yd = sd * siga - sc * coga + p["yb"]
    dx, dy = xd - p["xc"], yd - p["yc"]
    lang = jnp.sqrt(dx**2 + dy**2)
    force = -p["c0"] * (lang - p["l0"]) / lang
    fx, fy = force * dx, force * dy
    m2da_rr = p["m2"] * p["da"] * p["rr"]
    ee, zz = p["e"] - p["ea"], p["zf"] - p["fa"]
    return jnp.stack([
        p["mom"] - m2da_rr * thp * (thp + 2 * bep) * jnp.sin(th),
        m2da_rr * bep**2 * jnp.sin(th),
        fx * (sc * coga - sd * siga) + fy * (sd * coga + sc * siga),
        p["m4"] * p["zt"] * ee * dep**2 * jnp.cos(ph),
        -p["m4"] * p["zt"] * ee * php * (php + 2 * dep) * jnp.cos(ph),
        -p["m6"] * p["u"] * zz * epp**2 * jnp.cos(om),
        p["m6"] * p["u"] * zz * omp * (omp + 2 * epp) * jnp.cos(om),
    ])


def _loops(q, t, p):
    return loop_constraints(q, p)


_LOOPS = Constraints(_loops, name="andrews_squeezer_loops")
DYNAMICS = Dynamics(_LOOPS, mass_matrix, forces, name="andrews_squeezer")

# the test set's reference solution at t = 0.03 (PSIDE, rtol = atol = 1e-14)
REFERENCE_T = 0.03
REFERENCE_Q = np.array([0.1581077119629904e2, -0.1575637105984298e2, 0.4082224013073101e-1,
                        -0.5347301163226948, 0.5244099658805304, 0.5347301163226948,
                        0.1048080741042263e1])
REFERENCE_Q_DOT = np.array([0.1139920302151208e4, -0.1424379294994111e4, 0.1103291221937134e2,
                            0.1929337464421385e2, 0.5735699284790808, -0.1929337464421385e2,
                            0.3231791658026955])


def _driven(q, t, p):
    # the six closures and a driver that sets the crank angle: beta = beta0 + omega t
    return jnp.concatenate([loop_constraints(q, p), (q[0] - p["beta0"] - p["omega"] * t)[None]])


_DRIVEN = Constraints(_driven, name="andrews_squeezer")


def andrews_squeezer(driven: bool = True, beta0: float = float(Q0[0]),
                     omega: float = 0.0) -> Model:
    """Andrews' squeezing mechanism, seven angles (radians).

    ``driven=True`` (kinematics): the six closure equations and the crank angle
    ``beta = beta0 + omega t``, 7 equations. ``driven=False`` (dynamics): the six closures
    alone, one degree of freedom, with the test set's masses, spring and motor torque as
    ``model.dynamics`` and ``q_dot0`` = 0; integrated from ``q0`` to t = 0.03 it should give the
    published reference solution, :func:`andrews_squeezer_reference`.

    ``q0`` is the test set's consistent configuration at t = 0 (beta = -0.0617 rad); the
    mechanism has other assembly modes, which random guesses find. ``params`` hold the test
    set's constants (``CONSTANTS``), with ``beta0`` and ``omega`` when driven.
    """
    if not driven:
        return Model(_LOOPS, Q0.copy(), COORDINATES, dict(CONSTANTS),
                     "Andrews' squeezing mechanism: seven bodies in relative angles, driven "
                     "by a motor torque against a spring", DYNAMICS, np.zeros(7))
    params = dict(CONSTANTS, beta0=float(beta0), omega=float(omega))
    return Model(_DRIVEN, Q0.copy(), COORDINATES, params,
                 "Andrews' squeezing mechanism: seven bodies in relative angles, crank driven")


def andrews_squeezer_reference():
    """The Test Set for IVP Solvers' reference solution of Andrews' squeezer:
    ``(t, q, q_dot)`` at t = 0.03 s, from ``andrews_squeezer(driven=False)``'s ``q0`` at rest
    (computed there with PSIDE at rtol = atol = 1e-14). NumPy arrays of shape (7,), in the
    order of the model's coordinates."""
    return REFERENCE_T, REFERENCE_Q.copy(), REFERENCE_Q_DOT.copy()
