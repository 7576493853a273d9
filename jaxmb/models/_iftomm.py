"""Ready models of the IFToMM multibody benchmark problems (the A series of the library of
Gonzalez, Dopico, Lugris and Cuadrado, Multibody System Dynamics 16, 2006), with their
specified geometry, masses and initial states."""

from __future__ import annotations

import functools

import numpy as np

from ..mechanisms import Mechanism, param, spatial
from ._model import Model

__all__ = ["bricard"]

# Bricard's mechanism: the six joint points and axes (global, at the initial configuration,
# for unit rods) and the axis each rod lies along
_BRICARD_POINTS = np.array([[0, 0, 0], [1, 0, 0], [1, -1, 0], [1, -1, 1], [0, -1, 1],
                            [0, 0, 1]], dtype=np.float64)
_BRICARD_AXES = ((0, 1, 0), (0, 0, 1), (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 0, 0))
_BRICARD_ALONG = (0, 1, 2, 0, 1)


def bricard(length: float = 1.0, mass: float = 1.0, side: float = 0.1,
            gravity: float = 9.81) -> Model:
    """Bricard's mechanism, IFToMM benchmark A04: five rods of ``length`` and ``mass`` (square
    cross-section of ``side``) joined end to end by six revolute joints, the two ends pinned
    to the ground, gravity along -y, released at rest.

    The joints are at P0 = (0, 0, 0), P1 = (L, 0, 0), P2 = (L, -L, 0), P3 = (L, -L, L),
    P4 = (0, -L, L), P5 = (0, 0, L), each axis perpendicular to the two rods it joins (y, z,
    x, y, z, x). Grübler's count gives no degree of freedom (30 joint equations for five
    bodies); the joint axes give one, so C_q has one dependent row at every configuration
    (``jaxmb.degrees_of_freedom`` shows it): simulate it with ``redundant=True``.

    Bodies ``rod1`` .. ``rod5`` (spatial: x, y, z at the rod's centre and Euler parameters),
    35 coordinates and 35 equations. The benchmark runs 10 s and follows P3, the far end of
    ``rod3`` (``model.mechanism`` and ``jaxmb.mechanisms.spatial.point``); its mechanical
    energy is conserved.
    """
    L = float(length)
    centres = (_BRICARD_POINTS[:-1] + _BRICARD_POINTS[1:]) / 2 * L
    q0 = np.concatenate([np.concatenate([c, [1.0, 0.0, 0.0, 0.0]]) for c in centres])
    params = {"L": L, "m": float(mass), "a": float(side), "g": float(gravity)}
    return _mechanism("bricard").to_model(
        params, q0, "Bricard's mechanism (IFToMM A04): five rods, six revolute joints, one "
        "redundant constraint")


@functools.cache
def _mechanism(name: str) -> Mechanism:
    """The mechanism of one ready model, built once: its geometry and masses are params."""
    if name != "bricard":
        raise KeyError(name)
    mech = Mechanism("spatial", name="bricard", gravity=(0.0, -param("g"), 0.0))
    L, m, a = param("L"), param("m"), param("a")
    across, along = m * (L * L + a * a) / 12, m * a * a / 6
    rods = []
    for k, axis in enumerate(_BRICARD_ALONG):
        centre = (_BRICARD_POINTS[k] + _BRICARD_POINTS[k + 1]) / 2
        inertia = tuple(along if i == axis else across for i in range(3))
        rods.append(mech.add_body(f"rod{k + 1}", x=centre[0], y=centre[1], z=centre[2],
                                  mass=m, inertia=inertia))

    def half(k, end):  # the end of rod k at joint point ``end``, in the rod's frame
        d = (_BRICARD_POINTS[end] - (_BRICARD_POINTS[k] + _BRICARD_POINTS[k + 1]) / 2)
        return tuple(float(v) * L for v in d)

    P = _BRICARD_POINTS
    mech.add(spatial.revolute(mech.ground, rods[0], tuple(L * v for v in P[0]), half(0, 0),
                              _BRICARD_AXES[0]))
    for k in range(4):
        mech.add(spatial.revolute(rods[k], rods[k + 1], half(k, k + 1), half(k + 1, k + 1),
                                  _BRICARD_AXES[k + 1]))
    mech.add(spatial.revolute(rods[4], mech.ground, half(4, 5), tuple(L * v for v in P[5]),
                              _BRICARD_AXES[5]))
    return mech
