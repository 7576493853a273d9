"""Planar joints and drivers: each function returns a :class:`~jaxmb.mechanisms.Joint`.

Every planar body has three coordinates ``(x, y, theta)``: the global position of its reference
point and the angle of its x axis from the global x axis (radians, counter-clockwise). A
body-fixed point ``s = (s_x, s_y)`` (in the body's frame) sits at ``P = r + A(theta) s`` with
``A(theta) = [[cos, -sin], [sin, cos]]``. The ground (``mech.ground``) is the global frame:
its points are global points.

Geometric arguments (points, axes, lengths, angles) are numbers, or :func:`param` expressions /
callables of ``params``, read when the constraints are evaluated (so they can be
differentiated). Drivers take a number (a constant), a ``Param``, or a function ``f(t)`` or
``f(t, params)`` that jax can trace.

============================  =====  ============================================================
block                         rows   equations
============================  =====  ============================================================
``ground(b, x, y, theta)``    3      ``[x_b - x, y_b - y, theta_b - theta]``: b fixed in place
``revolute(i, j, s_i, s_j)``  2      ``P_i - P_j``: the two points coincide
``translational(...)``        2      ``n_i . (P_j - P_i)``, ``theta_j - theta_i - angle``
``distance(...)``             1      ``|P_j - P_i|^2 - length^2``
``point_on_line(...)``        1      ``n_i . (P_j - P_i)``: P_j on the line of axis_i through P_i
``angle_driver(b, f)``        1      ``theta_b - f(t)``
``relative_angle_driver``     1      ``theta_j - theta_i - f(t)``
``coordinate_driver(b, c, f)``1      ``q_c - f(t)`` for c in ``"x"``, ``"y"``, ``"theta"``
``distance_driver(...)``      1      ``|P_j - P_i|^2 - f(t)^2``
``translation_driver(...)``   1      ``u_i . (P_j - P_i) - f(t)``
============================  =====  ============================================================

``n_i = A_i R90 u_i`` is the unit normal of the body-fixed axis ``u_i`` of body i
(``R90 u = (-u_y, u_x)``).
"""

from __future__ import annotations

import jax.numpy as jnp

from ._assembly import (
    ForceElement,
    Joint,
    applied_function,
    body_torque,
    check_bodies,
    distance_joint,
    distance_rows,
    driver_function,
    driver_value,
    geometric_joint,
    label,
    point_force,
    scalar,
    unit_vector,
    vector,
)
from ._assembly import param as param
from ._assembly import spring_damper as _spring_damper

__all__ = [
    "angle_driver",
    "force",
    "rotational_spring_damper",
    "spring_damper",
    "torque",
    "coordinate_driver",
    "distance",
    "distance_driver",
    "ground",
    "param",
    "point",
    "point_on_line",
    "relative_angle_driver",
    "revolute",
    "translation_driver",
    "translational",
]

_COORDS = ("x", "y", "theta")


def point(qb, s):
    """Global position ``r + A(theta) s`` of the body-fixed point ``s`` of a body with
    coordinates ``qb = (x, y, theta)``."""
    x, y, th = qb[0], qb[1], qb[2]
    c, sn = jnp.cos(th), jnp.sin(th)
    return jnp.stack([x + c * s[0] - sn * s[1], y + sn * s[0] + c * s[1]])


def _rotate(qb, v):
    c, sn = jnp.cos(qb[2]), jnp.sin(qb[2])
    return jnp.stack([c * v[0] - sn * v[1], sn * v[0] + c * v[1]])


def _normal_local(u):
    return jnp.stack([-u[1], u[0]])


def _pair(builder, body_i, body_j, s_i, s_j):
    """Check two bodies for a joint and resolve its two body-fixed points."""
    check_bodies(builder, "planar", body_i, body_j)
    return vector(s_i, 2, f"{builder}: s_i"), vector(s_j, 2, f"{builder}: s_j")


def _moving(builder, body):
    check_bodies(builder, "planar", body)
    if body.is_ground:
        raise ValueError(f"{builder} drives a moving body; the ground does not move")


def ground(body, x=0.0, y=0.0, theta=0.0) -> Joint:
    """Fix a body in place: ``[x_b - x, y_b - y, theta_b - theta]`` (3 rows).

    For models that treat the ground as a body in q (as many textbooks do); otherwise use
    ``mech.ground``, which has no coordinates.
    """
    _moving("ground", body)
    rx, ry, rt = scalar(x, "ground: x"), scalar(y, "ground: y"), scalar(theta, "ground: theta")
    return geometric_joint(label("ground", body), (body,), _ground_rows, (rx, ry, rt),
                           ("x", "y", "theta"), "planar")


def _ground_rows(coords, geo, dtype):
    (qb,) = coords
    return qb - jnp.stack([jnp.asarray(v, dtype) for v in geo])


def revolute(body_i, body_j, s_i=(0.0, 0.0), s_j=(0.0, 0.0)) -> Joint:
    """Revolute (pin) joint: point ``s_i`` of body i and ``s_j`` of body j coincide.

    ``P_i - P_j`` (2 rows). For a pin to the ground, pass ``mech.ground`` with ``s`` the
    global position of the pin.
    """
    ri, rj = _pair("revolute", body_i, body_j, s_i, s_j)
    return geometric_joint(label("revolute", body_i, body_j), (body_i, body_j), _revolute_rows,
                           (ri, rj), ("x", "y"), "planar", ((body_i, ri), (body_j, rj)))


def _revolute_rows(coords, geo, dtype):
    (qi, qj), (si, sj) = coords, geo
    return point(qi, si) - point(qj, sj)


def translational(body_i, body_j, s_i=(0.0, 0.0), s_j=(0.0, 0.0), axis_i=(1.0, 0.0),
                  angle=0.0) -> Joint:
    """Translational (prismatic) joint: body j slides along the axis ``axis_i`` of body i.

    Rows: ``n_i . (P_j - P_i)`` (point ``s_j`` of j stays on the line through ``s_i`` along
    ``axis_i``; ``n_i`` its unit normal) and ``theta_j - theta_i - angle`` (no relative
    rotation; ``angle`` is the fixed relative angle, default 0).
    """
    ri, rj = _pair("translational", body_i, body_j, s_i, s_j)
    u = unit_vector(axis_i, 2, "translational: axis_i")
    a0 = scalar(angle, "translational: angle")
    return geometric_joint(label("translational", body_i, body_j), (body_i, body_j),
                           _translational_rows, (ri, rj, u, a0), ("normal", "angle"), "planar",
                           ((body_i, ri), (body_j, rj)))


def _translational_rows(coords, geo, dtype):
    (qi, qj), (si, sj, u, a0) = coords, geo
    d = point(qj, sj) - point(qi, si)
    n = _rotate(qi, _normal_local(u))
    return jnp.stack([n @ d, qj[2] - qi[2] - a0])


def distance(body_i, body_j, s_i=(0.0, 0.0), s_j=(0.0, 0.0), length=1.0) -> Joint:
    """Distance constraint (a massless link between two pins): ``|P_j - P_i|^2 - length^2``.

    One row; the squared form is smooth everywhere, but its gradient vanishes where the two
    points coincide, so it suits lengths well above zero.
    """
    return distance_joint("planar", _distance_rows, 2, body_i, body_j, s_i, s_j, length)


_distance_rows = distance_rows(point)


def point_on_line(body_i, body_j, s_i=(0.0, 0.0), s_j=(0.0, 0.0), axis_i=(1.0, 0.0)) -> Joint:
    """Point ``s_j`` of body j stays on the line of body i through ``s_i`` along ``axis_i``:
    ``n_i . (P_j - P_i)`` (one row; body j may rotate freely, unlike :func:`translational`)."""
    ri, rj = _pair("point_on_line", body_i, body_j, s_i, s_j)
    u = unit_vector(axis_i, 2, "point_on_line: axis_i")
    return geometric_joint(label("point_on_line", body_i, body_j), (body_i, body_j),
                           _point_on_line_rows, (ri, rj, u), ("normal",), "planar",
                           ((body_i, ri), (body_j, rj)))


def _point_on_line_rows(coords, geo, dtype):
    (qi, qj), (si, sj, u) = coords, geo
    d = point(qj, sj) - point(qi, si)
    return jnp.stack([_rotate(qi, _normal_local(u)) @ d])


def angle_driver(body, f) -> Joint:
    """Absolute angle driver: ``theta_b - f(t)`` (e.g. ``lambda t: omega * t``)."""
    _moving("angle_driver", body)
    g = driver_function(f, "angle_driver")

    def fn(coords, t, params, dtype):
        (qb,) = coords
        return jnp.stack([qb[2] - driver_value(g, t, params, dtype)])

    return Joint(label("angle_driver", body), (body,), 1, fn, ("driver",), "planar")


def relative_angle_driver(body_i, body_j, f) -> Joint:
    """Relative angle driver: ``theta_j - theta_i - f(t)`` (a motor at a revolute joint)."""
    check_bodies("relative_angle_driver", "planar", body_i, body_j)
    g = driver_function(f, "relative_angle_driver")

    def fn(coords, t, params, dtype):
        qi, qj = coords
        return jnp.stack([qj[2] - qi[2] - driver_value(g, t, params, dtype)])

    return Joint(label("relative_angle_driver", body_i, body_j), (body_i, body_j), 1, fn,
                 ("driver",), "planar")


def coordinate_driver(body, coordinate, f) -> Joint:
    """Coordinate driver: ``q_c - f(t)`` for ``coordinate`` ``"x"``, ``"y"`` or ``"theta"``
    (or its index 0, 1, 2) of the body's reference point / angle."""
    _moving("coordinate_driver", body)
    k = _coordinate_index(coordinate, _COORDS, "coordinate_driver")
    g = driver_function(f, "coordinate_driver")

    def fn(coords, t, params, dtype):
        (qb,) = coords
        return jnp.stack([qb[k] - driver_value(g, t, params, dtype)])

    return Joint(f"coordinate_driver({body.name}.{_COORDS[k]})", (body,), 1, fn, ("driver",),
                 "planar")


def distance_driver(body_i, body_j, s_i=(0.0, 0.0), s_j=(0.0, 0.0), f=1.0) -> Joint:
    """Distance driver (a linear actuator between two pins): ``|P_j - P_i|^2 - f(t)^2``."""
    ri, rj = _pair("distance_driver", body_i, body_j, s_i, s_j)
    g = driver_function(f, "distance_driver")

    def fn(coords, t, params, dtype):
        qi, qj = coords
        d = point(qj, rj(params, dtype)) - point(qi, ri(params, dtype))
        ell = driver_value(g, t, params, dtype)
        return jnp.stack([d @ d - ell * ell])

    return Joint(label("distance_driver", body_i, body_j), (body_i, body_j), 1, fn, ("driver",),
                 "planar", points=((body_i, ri), (body_j, rj)))


def translation_driver(body_i, body_j, s_i=(0.0, 0.0), s_j=(0.0, 0.0), axis_i=(1.0, 0.0),
                       f=0.0) -> Joint:
    """Translation driver along a slide: ``u_i . (P_j - P_i) - f(t)``, with ``u_i`` the unit
    axis ``axis_i`` of body i (drives the stroke of a :func:`translational` joint)."""
    ri, rj = _pair("translation_driver", body_i, body_j, s_i, s_j)
    u = unit_vector(axis_i, 2, "translation_driver: axis_i")
    g = driver_function(f, "translation_driver")

    def fn(coords, t, params, dtype):
        qi, qj = coords
        d = point(qj, rj(params, dtype)) - point(qi, ri(params, dtype))
        return jnp.stack([_rotate(qi, u(params, dtype)) @ d
                          - driver_value(g, t, params, dtype)])

    return Joint(label("translation_driver", body_i, body_j), (body_i, body_j), 1, fn,
                 ("driver",), "planar",
                 points=((body_i, ri), (body_j, rj)))


def _coordinate_index(coordinate, names, builder):
    if isinstance(coordinate, str):
        if coordinate not in names:
            raise ValueError(f"{builder}: coordinate must be one of {names}, got {coordinate!r}")
        return names.index(coordinate)
    if isinstance(coordinate, int) and not isinstance(coordinate, bool) and \
            0 <= coordinate < len(names):
        return coordinate
    raise ValueError(f"{builder}: coordinate must be one of {names} or an index 0..{len(names) - 1}"
                     f", got {coordinate!r}")


# --------------------------------------------------------------------------------------------
# applied forces (see Mechanism.add; gravity is Mechanism(..., gravity=(0, -9.81)))


def force(body, f, s=(0.0, 0.0)) -> ForceElement:
    """A force with global components ``f`` (shape (2,)) at the body-fixed point ``s``: a
    constant, a :func:`param`, or a function ``f(t)``, ``f(t, params)`` or
    ``f(q, q_dot, t, params)`` of the whole mechanism's state."""
    return point_force("planar", point, 2, body, f, s)


def torque(body, tau) -> ForceElement:
    """A torque ``tau`` (a scalar, counter-clockwise; constant or function as for
    :func:`force`) on a body."""
    return body_torque("planar", lambda qb, T: jnp.stack([0.0 * T, 0.0 * T, T]), (), body,
                       tau)


def spring_damper(body_i, body_j, s_i=(0.0, 0.0), s_j=(0.0, 0.0), stiffness=0.0, damping=0.0,
                  length=0.0, actuator=0.0) -> ForceElement:
    """A translational spring-damper-actuator between point ``s_i`` of body i and ``s_j`` of
    body j: the tension ``stiffness (l - length) + damping dl/dt + actuator`` pulls the points
    together along the line between them (``actuator``: a constant or a function as for
    :func:`force`; negative pushes apart). Stores the energy ``stiffness (l - length)^2 / 2``.
    """
    return _spring_damper("planar", point, 2, body_i, body_j, s_i, s_j, stiffness, damping,
                          length, actuator)


def rotational_spring_damper(body_i, body_j, stiffness=0.0, damping=0.0, angle=0.0,
                             actuator=0.0) -> ForceElement:
    """A rotational spring-damper-actuator between bodies i and j (at a revolute joint, say):
    with ``phi = theta_j - theta_i - angle``, the torque ``-(stiffness phi + damping phi_dot) +
    actuator`` acts on j and its opposite on i. Stores ``stiffness phi^2 / 2``."""
    check_bodies("rotational_spring_damper", "planar", body_i, body_j)
    k = scalar(stiffness, "rotational_spring_damper: stiffness")
    c = scalar(damping, "rotational_spring_damper: damping")
    a0 = scalar(angle, "rotational_spring_damper: angle")
    fa = applied_function(actuator, "rotational_spring_damper: actuator")

    def fn(coords, rates, q, q_dot, t, params, dtype):
        (qi, qj), (vi, vj) = coords, rates
        phi = qj[2] - qi[2] - a0(params, dtype)
        tau = (-(k(params, dtype) * phi + c(params, dtype) * (vj[2] - vi[2]))
               + jnp.asarray(fa(q, q_dot, t, params), dtype))
        unit = jnp.zeros(3, dtype).at[2].set(1.0)
        return -tau * unit, tau * unit

    def potential(coords, params, dtype):
        qi, qj = coords
        phi = qj[2] - qi[2] - a0(params, dtype)
        return 0.5 * k(params, dtype) * phi * phi

    return ForceElement(label("rotational_spring_damper", body_i, body_j), (body_i, body_j), fn,
                        potential, "planar")
