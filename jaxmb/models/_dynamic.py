"""Ready models with mass, built from :mod:`jaxmb.mechanisms`: each ``Model`` carries its
:class:`jaxmb.Dynamics` as ``model.dynamics``, a consistent ``q0`` and ``q_dot0``.

Planar bodies have their reference point at the centre of mass; angles in radians, SI units.
Each mechanism is built once (its geometry and masses read ``params``), so every model made
from it shares one :class:`jaxmb.Dynamics` and one set of compiled functions, whatever its
parameters and initial state.
"""

from __future__ import annotations

import functools

import numpy as np

from .. import rotations as rot
from ..mechanisms import Mechanism, param, planar, spatial
from ._model import Model

__all__ = ["double_pendulum", "heavy_top", "heavy_top_precession", "pendulum",
           "slider_crank_dynamics"]


def pendulum(length: float = 1.0, mass: float = 1.0, angle: float = np.pi / 2,
             gravity: float = 9.81) -> Model:
    """A point mass on a massless link of ``length``, pinned at the origin, under gravity
    along -y (the IFToMM benchmark A01 with the defaults: released at rest from the
    horizontal). One body ``bob`` (x, y, theta: theta is the direction from the pivot to the
    bob), ``angle`` its initial angle from the downward vertical.

    The period of small swings is 2 pi sqrt(length / gravity); of swings of amplitude a,
    4 sqrt(length / gravity) K(sin^2(a / 2)) (``scipy.special.ellipk``).
    """
    q0 = _at_angle(length, angle)
    params = {"L": float(length), "m": float(mass), "g": float(gravity)}
    return _mechanism("pendulum").to_model(params, q0, "point-mass pendulum on a massless link")


def _at_angle(length, angle, base=(0.0, 0.0)):
    """(x, y, theta) of a bob at ``length`` from ``base`` at ``angle`` from the downward
    vertical."""
    return np.array([base[0] + length * np.sin(angle), base[1] - length * np.cos(angle),
                     angle - np.pi / 2])


def double_pendulum(lengths=(1.0, 1.0), masses=(1.0, 1.0), angles=(np.pi / 2, np.pi / 2),
                    gravity: float = 9.81) -> Model:
    """Two point masses on massless links, the first pinned at the origin, gravity along -y.
    Bodies ``bob1`` and ``bob2``; ``angles`` from the downward vertical. Chaotic for large
    angles: its energy is conserved all the same."""
    q1 = _at_angle(lengths[0], angles[0])
    q2 = _at_angle(lengths[1], angles[1], q1[:2])
    params = {"L1": float(lengths[0]), "L2": float(lengths[1]), "m1": float(masses[0]),
              "m2": float(masses[1]), "g": float(gravity)}
    return _mechanism("double_pendulum").to_model(params, np.concatenate([q1, q2]),
                                                  "double pendulum of point masses")


def slider_crank_dynamics(driven: bool = True, crank: float = 0.2, rod: float = 0.5,
                          omega: float = 2.0, masses=(1.0, 2.0, 1.5), gravity: float = 9.81,
                          torque: float = 0.0) -> Model:
    """The slider-crank of :func:`slider_crank_built` with mass: uniform bars (mass
    ``m L^2 / 12`` about their middles) for crank and rod, a slider, gravity along -y.

    ``driven=True``: the crank turns at ``omega`` (the model is kinematically driven, for
    :func:`jaxmb.inverse_dynamics`: the driver's multiplier is minus the motor torque).
    ``driven=False``: the crank is free (one degree of freedom), with a constant ``torque``
    on it; ``q_dot0`` turns it at ``omega``.
    """
    from ._planar import slider_crank_closed_form

    mech = _mechanism("slider_crank_driven" if driven else "slider_crank_free")
    params = {"crank": float(crank), "rod": float(rod), "omega": float(omega),
              "m1": float(masses[0]), "m2": float(masses[1]), "m3": float(masses[2]),
              "g": float(gravity), "torque": float(torque)}
    q0 = slider_crank_closed_form(0.0, crank, rod)
    h = 1e-6  # the closed form's rate at theta = 0, by central differences
    q_dot0 = omega * (slider_crank_closed_form(h, crank, rod)
                      - slider_crank_closed_form(-h, crank, rod)) / (2 * h)
    model = mech.to_model(params, q0, "slider-crank with masses, "
                          + ("crank driven" if driven else "crank free"), q_dot0)
    return model


def heavy_top(mass: float = 1.0, distance: float = 0.05, inertia=(4e-3, 4e-3, 8e-3),
              tilt: float = 0.3, spin: float = 60.0, gravity: float = 9.81,
              precession: float | None = None) -> Model:
    """A heavy symmetric top on a fixed point: one spatial body (x, y, z and Euler parameters
    p = [e0, e1, e2, e3], scalar first) with a spherical joint at the origin, its centre of
    mass ``distance`` along its symmetry axis (body z), principal inertias ``inertia`` about
    the centre of mass (body x, y, z), gravity along -z.

    It starts tilted by ``tilt`` from the vertical (a rotation about x) with spin component
    ``spin`` about its axis (omega . axis) and precession rate ``precession`` about the
    vertical; ``None`` takes the slow rate of steady precession
    (:func:`heavy_top_precession`), at which the tilt stays constant.
    """
    I1, _, I3 = (float(v) for v in inertia)
    if precession is None:
        precession = heavy_top_precession(mass, distance, I1, I3, tilt, spin, gravity)
    mech = _mechanism("heavy_top")
    p = np.asarray(rot.axis_angle_to_euler_parameters(np.array([1.0, 0.0, 0.0]), tilt))
    A = np.asarray(rot.euler_parameters_to_matrix(p))
    axis = A[:, 2]
    r = distance * axis
    omega = precession * np.array([0.0, 0.0, 1.0]) + (spin - precession * axis[2]) * axis
    r_dot = np.cross(omega, r)
    p_dot = np.asarray(rot.euler_parameter_rates(p, omega))
    params = {"m": float(mass), "l": float(distance), "I1": I1, "I3": I3, "g": float(gravity)}
    return mech.to_model(params, np.concatenate([r, p]), "heavy symmetric top on a fixed "
                         "point, Euler parameters", np.concatenate([r_dot, p_dot]))


def heavy_top_precession(mass, distance, I1, I3, tilt, spin, gravity=9.81):
    """The slow rate of steady precession of a heavy symmetric top: the smaller root Omega of
    ``(I1 + m l^2) cos(tilt) Omega^2 - I3 spin Omega + m g l = 0`` (I1, I3 about the centre of
    mass, ``spin`` the angular velocity's component along the axis)."""
    a = (I1 + mass * distance**2) * np.cos(tilt)
    b = I3 * spin
    c = mass * gravity * distance
    disc = b * b - 4 * a * c
    if disc < 0:
        raise ValueError("this top spins too slowly for steady precession at this tilt")
    return (b - np.sqrt(disc)) / (2 * a) if abs(a) > 1e-300 else c / b


def _omega_t(t, p):
    return p["omega"] * t


@functools.cache
def _mechanism(name: str) -> Mechanism:
    """The mechanism of one ready model, built once: its geometry and masses are params."""
    if name == "pendulum":
        mech = Mechanism("planar", name="pendulum", gravity=(0.0, -param("g")))
        bob = mech.add_body("bob", mass=param("m"))
        mech.add(planar.revolute(mech.ground, bob, (0.0, 0.0), (-param("L"), 0.0)))
    elif name == "double_pendulum":
        mech = Mechanism("planar", name="double_pendulum", gravity=(0.0, -param("g")))
        b1 = mech.add_body("bob1", mass=param("m1"))
        b2 = mech.add_body("bob2", mass=param("m2"))
        mech.add(planar.revolute(mech.ground, b1, (0.0, 0.0), (-param("L1"), 0.0)),
                 planar.revolute(b1, b2, (0.0, 0.0), (-param("L2"), 0.0)))
    elif name in ("slider_crank_driven", "slider_crank_free"):
        mech = Mechanism("planar", name="slider_crank_dynamics", gravity=(0.0, -param("g")))
        L1, L2 = param("crank"), param("rod")
        m1, m2, m3 = param("m1"), param("m2"), param("m3")
        crank_b = mech.add_body("crank", mass=m1, inertia=m1 * L1 * L1 / 12)
        rod_b = mech.add_body("rod", mass=m2, inertia=m2 * L2 * L2 / 12)
        slider = mech.add_body("slider", mass=m3)
        mech.add(planar.revolute(crank_b, mech.ground, (-L1 / 2, 0), (0, 0)),
                 planar.revolute(crank_b, rod_b, (L1 / 2, 0), (-L2 / 2, 0)),
                 planar.revolute(rod_b, slider, (L2 / 2, 0), (0, 0)),
                 planar.translational(mech.ground, slider, axis_i=(1, 0)))
        if name == "slider_crank_driven":
            mech.add(planar.angle_driver(crank_b, _omega_t))
        else:
            mech.add(planar.torque(crank_b, param("torque")))
    elif name == "heavy_top":
        mech = Mechanism("spatial", name="heavy_top", gravity=(0.0, 0.0, -param("g")))
        top = mech.add_body("top", mass=param("m"),
                            inertia=(param("I1"), param("I1"), param("I3")))
        mech.add(spatial.spherical(mech.ground, top, (0.0, 0.0, 0.0),
                                   (0.0, 0.0, -param("l"))))
    else:
        raise KeyError(name)
    return mech
