"""Spatial joints and drivers: each function returns a :class:`~jaxmb.mechanisms.Joint`.

Every spatial body has seven coordinates ``(x, y, z, e0, e1, e2, e3)``: the global position
``r`` of its reference point and its Euler parameters ``p = [e0, e1, e2, e3]`` (scalar first).
A body-fixed point ``s`` sits at ``P = r + A(p) s`` and a body-fixed direction ``v`` points
along ``A(p) v``, with ``A(p)`` from :func:`jaxmb.rotations.euler_parameters_to_matrix`. The
:class:`~jaxmb.mechanisms.Mechanism` adds each body's normalisation constraint
``p^T p - 1 = 0``, so the joints below hold only the joint equations. The ground
(``mech.ground``) is the global frame.

Notation (Haug, *Computer-Aided Kinematics and Dynamics of Mechanical Systems*, 1989): for a
joint axis ``u_i`` of body i, ``h1_i, h2_i`` are two unit vectors of body i perpendicular to it
and to each other (``h1 = unit(u x e_k)`` with ``e_k`` the coordinate axis least aligned with
``u``, ``h2 = u x h1``); ``d = P_j - P_i``.

=============================  =====  ==========================================================
block                          rows   equations
=============================  =====  ==========================================================
``spherical(i, j, s_i, s_j)``  3      ``P_i - P_j``
``revolute(...)``              5      spherical, ``(A_i h1_i).(A_j u_j)``, ``(A_i h2_i).(A_j u_j)``
``universal(...)``             4      spherical, ``(A_i u_i).(A_j u_j)`` (the two cross axes
                                      stay perpendicular)
``cylindrical(...)``           4      the two axis rows of ``revolute``, ``(A_i h1_i).d``,
                                      ``(A_i h2_i).d`` (P_j on the axis line through P_i)
``translational(...)``         5      cylindrical, ``(A_i f_i).(A_j f_j)`` (no twist)
``distance(...)``              1      ``d.d - length^2``
``ground(b, r, p)``            6      ``r_b - r``, vector part of ``conj(p) * p_b``
``coordinate_driver(b, c, f)`` 1      ``x``/``y``/``z`` of b minus ``f(t)``
``rotation_driver(...)``       1      ``sin(phi - f(t))``: phi the angle of j about ``u_i``
``translation_driver(...)``    1      ``(A_i u_i).d - f(t)``
=============================  =====  ==========================================================

Geometric arguments are numbers or :func:`param` expressions / callables of ``params``;
drivers take a number, a ``Param``, or ``f(t)`` / ``f(t, params)``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import rotations as rot
from ._assembly import (
    ForceElement,
    Frame,
    Joint,
    _is_symbolic,
    as_frame,
    body_torque,
    check_bodies,
    distance_joint,
    distance_rows,
    driver_function,
    driver_value,
    geometric_joint,
    label,
    point_force,
    unit_vector,
    vector,
)
from ._assembly import param as param
from ._assembly import spring_damper as _spring_damper

__all__ = [
    "force",
    "spring_damper",
    "torque",
    "Frame",
    "as_frame",
    "coordinate_driver",
    "cylindrical",
    "distance",
    "ground",
    "param",
    "perpendicular_basis",
    "point",
    "direction",
    "revolute",
    "rotation_driver",
    "spherical",
    "translation_driver",
    "translational",
    "universal",
]

_COORDS = ("x", "y", "z")
_Z = (0.0, 0.0, 1.0)


def _matrix(frame):
    return frame.A


# Products of 3-vectors and 3x3 matrices are written out elementwise: XLA fuses them into a few
# kernels, where ``@`` on such small shapes makes one dot kernel each and compiles far slower.
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _apply(A, v):
    return A[:, 0] * v[0] + A[:, 1] * v[1] + A[:, 2] * v[2]


def point(body, s):
    """Global position ``r + A(p) s`` of the body-fixed point ``s``; ``body`` is a body's
    coordinates ``(x, y, z, e0, e1, e2, e3)`` or its :class:`Frame`."""
    f = as_frame(body)
    return f.q[:3] + _apply(f.A, s)


def direction(body, v):
    """Global components ``A(p) v`` of the body-fixed vector ``v`` (``body`` as in
    :func:`point`)."""
    return _apply(as_frame(body).A, v)


def perpendicular_basis(u):
    """Two unit vectors ``(h1, h2)`` perpendicular to the unit vector ``u`` and to each other,
    with ``(h1, h2, u)`` right-handed: ``h1 = unit(u x e_k)`` for the coordinate axis ``e_k``
    least aligned with ``u`` (the first such axis on a tie), ``h2 = u x h1``."""
    u = jnp.asarray(u)
    k = jnp.argmin(jnp.abs(u))
    e = jnp.eye(3, dtype=u.dtype)[k]
    h1 = jnp.cross(u, e)
    h1 = h1 / jnp.sqrt(_dot(h1, h1))
    return h1, jnp.cross(u, h1)


def _basis_resolver(axis, what):
    """Resolver of ``(u, h1, h2)`` for an axis argument; constant axes are computed once."""
    if not _is_symbolic(axis):
        unit_vector(axis, 3, what)  # checks shape, finiteness, nonzero
        u = np.asarray(axis, dtype=np.float64)
        u = u / np.linalg.norm(u)
        k = int(np.argmin(np.abs(u)))
        h1 = np.cross(u, np.eye(3)[k])
        h1 = h1 / np.linalg.norm(h1)
        h2 = np.cross(u, h1)
        return lambda params, dtype: tuple(np.asarray(v, dtype) for v in (u, h1, h2))
    resolve = unit_vector(axis, 3, what)

    def basis(params, dtype):
        u = resolve(params, dtype)
        h1, h2 = perpendicular_basis(u)
        return u, h1, h2

    return basis


def _pair(builder, body_i, body_j, s_i, s_j):
    check_bodies(builder, "spatial", body_i, body_j)
    return vector(s_i, 3, f"{builder}: s_i"), vector(s_j, 3, f"{builder}: s_j")


def _moving(builder, body):
    check_bodies(builder, "spatial", body)
    if body.is_ground:
        raise ValueError(f"{builder} acts on a moving body; the ground does not move")


def spherical(body_i, body_j, s_i=(0.0, 0.0, 0.0), s_j=(0.0, 0.0, 0.0)) -> Joint:
    """Spherical (ball) joint: points ``s_i`` of body i and ``s_j`` of body j coincide,
    ``P_i - P_j`` (3 rows)."""
    ri, rj = _pair("spherical", body_i, body_j, s_i, s_j)
    return geometric_joint(label("spherical", body_i, body_j), (body_i, body_j), _spherical_rows,
                           (ri, rj), ("x", "y", "z"), "spatial", ((body_i, ri), (body_j, rj)))


def _spherical_rows(coords, geo, dtype):
    (qi, qj), (si, sj) = coords, geo
    return point(qi, si) - point(qj, sj)


def revolute(body_i, body_j, s_i=(0.0, 0.0, 0.0), s_j=(0.0, 0.0, 0.0), axis_i=_Z,
             axis_j=None) -> Joint:
    """Revolute (hinge) joint about the axis ``axis_i`` of body i, which is ``axis_j`` of
    body j (default: the same body-fixed components). 5 rows: the spherical rows and
    ``(A_i h1_i).(A_j u_j) = (A_i h2_i).(A_j u_j) = 0`` (the axes stay parallel)."""
    ri, rj = _pair("revolute", body_i, body_j, s_i, s_j)
    bi = _basis_resolver(axis_i, "revolute: axis_i")
    bj = _basis_resolver(axis_i if axis_j is None else axis_j, "revolute: axis_j")

    return geometric_joint(label("revolute", body_i, body_j), (body_i, body_j), _revolute_rows,
                           (ri, rj, bi, bj), ("x", "y", "z", "axis1", "axis2"), "spatial",
                           ((body_i, ri), (body_j, rj)))


def _revolute_rows(coords, geo, dtype):
    (qi, qj), (si, sj, (_, h1, h2), (uj_local, _, _)) = coords, geo
    uj = direction(qj, uj_local)
    Ai = _matrix(qi)
    pos = point(qi, si) - point(qj, sj)
    axis_rows = jnp.stack([_dot(_apply(Ai, h1), uj), _dot(_apply(Ai, h2), uj)])
    return jnp.concatenate([pos, axis_rows])


def universal(body_i, body_j, s_i=(0.0, 0.0, 0.0), s_j=(0.0, 0.0, 0.0), axis_i=(1.0, 0.0, 0.0),
              axis_j=(0.0, 1.0, 0.0)) -> Joint:
    """Universal (Hooke) joint: the spherical rows and ``(A_i u_i).(A_j u_j) = 0``, where
    ``axis_i`` of body i and ``axis_j`` of body j are the two arms of the cross (4 rows)."""
    ri, rj = _pair("universal", body_i, body_j, s_i, s_j)
    ui = unit_vector(axis_i, 3, "universal: axis_i")
    uj = unit_vector(axis_j, 3, "universal: axis_j")

    return geometric_joint(label("universal", body_i, body_j), (body_i, body_j),
                           _universal_rows, (ri, rj, ui, uj), ("x", "y", "z", "cross"),
                           "spatial", ((body_i, ri), (body_j, rj)))


def _universal_rows(coords, geo, dtype):
    (qi, qj), (si, sj, ui, uj) = coords, geo
    pos = point(qi, si) - point(qj, sj)
    dot = _dot(direction(qi, ui), direction(qj, uj))
    return jnp.concatenate([pos, jnp.stack([dot])])


def _cylinder_rows(qi, qj, Pi, Pj, h1, h2, uj):
    Ai = _matrix(qi)
    a1, a2 = _apply(Ai, h1), _apply(Ai, h2)
    d = Pj - Pi
    return [_dot(a1, uj), _dot(a2, uj), _dot(a1, d), _dot(a2, d)], Ai


def cylindrical(body_i, body_j, s_i=(0.0, 0.0, 0.0), s_j=(0.0, 0.0, 0.0), axis_i=_Z,
                axis_j=None) -> Joint:
    """Cylindrical joint: body j slides along and turns about the axis ``axis_i`` of body i
    through ``s_i`` (its own axis ``axis_j``, default the same components, through ``s_j``).
    4 rows: the axes stay parallel and ``P_j`` stays on the line."""
    ri, rj = _pair("cylindrical", body_i, body_j, s_i, s_j)
    bi = _basis_resolver(axis_i, "cylindrical: axis_i")
    bj = _basis_resolver(axis_i if axis_j is None else axis_j, "cylindrical: axis_j")

    return geometric_joint(label("cylindrical", body_i, body_j), (body_i, body_j),
                           _cylindrical_rows, (ri, rj, bi, bj),
                           ("axis1", "axis2", "line1", "line2"), "spatial",
                           ((body_i, ri), (body_j, rj)))


def _cylindrical_rows(coords, geo, dtype):
    (qi, qj), (si, sj, (_, h1, h2), (uj_local, _, _)) = coords, geo
    rows, _ = _cylinder_rows(qi, qj, point(qi, si), point(qj, sj), h1, h2,
                             direction(qj, uj_local))
    return jnp.stack(rows)


def translational(body_i, body_j, s_i=(0.0, 0.0, 0.0), s_j=(0.0, 0.0, 0.0), axis_i=_Z,
                  axis_j=None, ref_i=None, ref_j=None) -> Joint:
    """Translational (prismatic) joint: body j slides along the axis ``axis_i`` of body i
    without turning. 5 rows: the :func:`cylindrical` rows and ``(A_i f_i).(A_j f_j) = 0``
    with ``f_i = ref_i`` (default ``h1_i``) and ``f_j = ref_j`` (default ``h2_j`` of
    ``axis_j``), vectors perpendicular to the axes. With the defaults, and ``axis_j`` equal to
    ``axis_i``, the joint holds the relative orientation in which the two body frames are
    aligned (and its mirror images, which Newton does not reach from a nearby guess)."""
    ri, rj = _pair("translational", body_i, body_j, s_i, s_j)
    bi = _basis_resolver(axis_i, "translational: axis_i")
    bj = _basis_resolver(axis_i if axis_j is None else axis_j, "translational: axis_j")
    # the twist row's vectors: ref_i (default h1_i) and ref_j (default h2_j)
    fi = (lambda params, dtype: bi(params, dtype)[1]) if ref_i is None else \
        unit_vector(ref_i, 3, "translational: ref_i")
    fj = (lambda params, dtype: bj(params, dtype)[2]) if ref_j is None else \
        unit_vector(ref_j, 3, "translational: ref_j")
    return geometric_joint(label("translational", body_i, body_j), (body_i, body_j),
                           _translational_rows, (ri, rj, bi, bj, fi, fj),
                           ("axis1", "axis2", "line1", "line2", "twist"), "spatial",
                           ((body_i, ri), (body_j, rj)))


def _translational_rows(coords, geo, dtype):
    (qi, qj), (si, sj, (_, h1, h2), (uj_local, _, _), fi, fj) = coords, geo
    rows, Ai = _cylinder_rows(qi, qj, point(qi, si), point(qj, sj), h1, h2,
                              direction(qj, uj_local))
    return jnp.stack(rows + [_dot(_apply(Ai, fi), direction(qj, fj))])


def distance(body_i, body_j, s_i=(0.0, 0.0, 0.0), s_j=(0.0, 0.0, 0.0), length=1.0) -> Joint:
    """Distance constraint (a massless rod with ball joints at both ends):
    ``|P_j - P_i|^2 - length^2`` (one row)."""
    return distance_joint("spatial", _distance_rows, 3, body_i, body_j, s_i, s_j, length)


_distance_rows = distance_rows(point)


def ground(body, r=(0.0, 0.0, 0.0), p=(1.0, 0.0, 0.0, 0.0)) -> Joint:
    """Fix a body in place: ``r_b - r`` and the vector part of ``conj(p) * p_b`` (6 rows; with
    the normalisation constraint they give ``p_b = p``, or ``-p``, the same rotation). ``p``
    is ``[e0, e1, e2, e3]``, scalar first."""
    _moving("ground", body)
    rr = vector(r, 3, "ground: r")
    pp = unit_vector(p, 4, "ground: p")
    return geometric_joint(label("ground", body), (body,), _ground_rows, (rr, pp),
                           ("x", "y", "z", "e1", "e2", "e3"), "spatial")


def _ground_rows(coords, geo, dtype):
    ((fb,), (r, p)) = coords, geo
    qb = fb.q
    rel = rot.compose_euler_parameters(rot.conjugate_euler_parameters(p), qb[3:7])
    return jnp.concatenate([qb[:3] - r, rel[1:]])


def coordinate_driver(body, coordinate, f) -> Joint:
    """Coordinate driver: ``x``, ``y`` or ``z`` (index 0, 1, 2) of the body's reference point
    minus ``f(t)``. (Euler parameters are not driven one by one: use
    :func:`rotation_driver`.)"""
    _moving("coordinate_driver", body)
    if isinstance(coordinate, str) and coordinate in _COORDS:
        k = _COORDS.index(coordinate)
    elif isinstance(coordinate, int) and not isinstance(coordinate, bool) and 0 <= coordinate < 3:
        k = coordinate
    else:
        raise ValueError(f"coordinate_driver: coordinate must be one of {_COORDS} or 0..2, got "
                         f"{coordinate!r}")
    g = driver_function(f, "coordinate_driver")

    def fn(coords, t, params, dtype):
        (fb,) = coords
        qb = fb.q
        return jnp.stack([qb[k] - driver_value(g, t, params, dtype)])

    return Joint(f"coordinate_driver({body.name}.{_COORDS[k]})", (body,), 1, fn, ("driver",),
                 "spatial")


def rotation_driver(body_i, body_j, f, axis_i=_Z, ref_i=None, ref_j=None) -> Joint:
    """Rotation driver about a revolute axis: the angle ``phi`` of body j about ``axis_i`` of
    body i follows ``f(t)``.

    ``phi`` is measured from ``ref_i`` (a vector of body i perpendicular to the axis; default
    ``h1_i``) to ``ref_j`` (a vector of body j, perpendicular to the axis when the joint holds;
    default the same components as ``ref_i``), counter-clockwise about the axis. With
    ``a = A_i ref_i``, ``g = A_i (u_i x ref_i)`` and ``b = A_j ref_j``, the row is
    ``(b.g) cos f - (b.a) sin f = sin(phi - f)``: smooth, with unit slope at the solution,
    and, as every driver here, one row.
    """
    check_bodies("rotation_driver", "spatial", body_i, body_j)
    basis = _basis_resolver(axis_i, "rotation_driver: axis_i")
    fi = None if ref_i is None else unit_vector(ref_i, 3, "rotation_driver: ref_i")
    fj = None if ref_j is None else unit_vector(ref_j, 3, "rotation_driver: ref_j")
    g = driver_function(f, "rotation_driver")

    def fn(coords, t, params, dtype):
        qi, qj = coords
        u, h1, _ = basis(params, dtype)
        ri_local = h1 if fi is None else fi(params, dtype)
        rj_local = ri_local if fj is None else fj(params, dtype)
        Ai = _matrix(qi)
        a = _apply(Ai, ri_local)
        gg = _apply(Ai, jnp.cross(u, ri_local))
        b = direction(qj, rj_local)
        phi = driver_value(g, t, params, dtype)
        return jnp.stack([_dot(b, gg) * jnp.cos(phi) - _dot(b, a) * jnp.sin(phi)])

    return Joint(label("rotation_driver", body_i, body_j), (body_i, body_j), 1, fn,
                 ("driver",), "spatial")


def translation_driver(body_i, body_j, s_i=(0.0, 0.0, 0.0), s_j=(0.0, 0.0, 0.0), axis_i=_Z,
                       f=0.0) -> Joint:
    """Translation driver along an axis: ``(A_i u_i).(P_j - P_i) - f(t)`` (drives the stroke
    of a :func:`translational` or :func:`cylindrical` joint)."""
    ri, rj = _pair("translation_driver", body_i, body_j, s_i, s_j)
    u = unit_vector(axis_i, 3, "translation_driver: axis_i")
    g = driver_function(f, "translation_driver")

    def fn(coords, t, params, dtype):
        qi, qj = coords
        d = point(qj, rj(params, dtype)) - point(qi, ri(params, dtype))
        return jnp.stack([_dot(direction(qi, u(params, dtype)), d)
                          - driver_value(g, t, params, dtype)])

    return Joint(label("translation_driver", body_i, body_j), (body_i, body_j), 1, fn,
                 ("driver",), "spatial",
                 points=((body_i, ri), (body_j, rj)))


# --------------------------------------------------------------------------------------------
# applied forces (see Mechanism.add; gravity is Mechanism(..., gravity=(0, 0, -9.81)))


def _point_of(qb, s):
    return point(qb, s)


def force(body, f, s=(0.0, 0.0, 0.0)) -> ForceElement:
    """A force with global components ``f`` (shape (3,)) at the body-fixed point ``s``: a
    constant, a :func:`param`, or a function ``f(t)``, ``f(t, params)`` or
    ``f(q, q_dot, t, params)`` of the whole mechanism's state."""
    return point_force("spatial", _point_of, 3, body, f, s)


def torque(body, n) -> ForceElement:
    """A torque with global components ``n`` (shape (3,); constant or function as for
    :func:`force`) on a body: its generalised force on the Euler parameters is ``2 E(p)^T n``
    (Haug)."""
    def on(qb, T):
        return jnp.concatenate([jnp.zeros(3, T.dtype), 2.0 * rot.e_matrix(qb[3:7]).T @ T])

    return body_torque("spatial", on, (3,), body, n)


def spring_damper(body_i, body_j, s_i=(0.0, 0.0, 0.0), s_j=(0.0, 0.0, 0.0), stiffness=0.0,
                  damping=0.0, length=0.0, actuator=0.0) -> ForceElement:
    """A translational spring-damper-actuator between point ``s_i`` of body i and ``s_j`` of
    body j, as :func:`jaxmb.mechanisms.planar.spring_damper`."""
    return _spring_damper("spatial", _point_of, 3, body_i, body_j, s_i, s_j, stiffness, damping,
                          length, actuator)
