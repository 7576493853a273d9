"""Ready models of the IFToMM multibody benchmark problems (the A series of the library of
Gonzalez, Dopico, Lugris and Cuadrado, Multibody System Dynamics 16, 2006), with their
specified geometry, masses and initial states."""

from __future__ import annotations

import functools

import numpy as np

from .. import rotations as rot
from ..mechanisms import Mechanism, param, planar, spatial
from ._model import Model

__all__ = ["bricard", "flyball_governor", "n_four_bar", "n_four_bar_reference"]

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


def n_four_bar(windows: int = 2, length: float = 1.0, mass: float = 1.0,
               speed: float = 1.0, gravity: float = 9.81) -> Model:
    """The N-four-bar mechanism, IFToMM benchmark A02: ``windows`` + 1 vertical cranks
    pinned to the ground at x = 0, L, ..., N L and ``windows`` horizontal couplers joining
    their tips, all uniform rods of ``length`` and ``mass`` (``m L^2 / 12`` about their
    middles), gravity along -y. It starts upright, the tip B0 of the first crank moving at
    ``speed`` along +x.

    One degree of freedom: every crank turns by the same angle phi from the vertical and the
    couplers translate (:func:`n_four_bar_reference`). Where the cranks lie horizontal
    (phi = pi/2 + k pi) they align with the couplers: a singular configuration, at which the
    mechanism momentarily has N + 1 degrees of freedom and C_q loses N rows of rank.

    Bodies ``crank0`` .. ``crankN`` and ``coupler1`` .. ``couplerN`` (planar, x, y, theta at
    their middles); 3 (2N + 1) coordinates, 6N + 2 equations. The benchmark runs 10 s.
    """
    N = int(windows)
    if N < 1:
        raise ValueError(f"windows must be at least 1, got {windows}")
    L, w = float(length), float(speed) / float(length)
    q0, q_dot0 = [], []
    for k in range(N + 1):  # upright: the middle at (k L, L / 2), theta = pi / 2
        q0.append([k * L, L / 2, np.pi / 2])
        q_dot0.append([w * L / 2, 0.0, -w])
    for k in range(N):
        q0.append([(k + 0.5) * L, L, 0.0])
        q_dot0.append([w * L, 0.0, 0.0])
    params = {"L": L, "m": float(mass), "g": float(gravity)}
    return _mechanism(("n_four_bar", N)).to_model(
        params, np.concatenate(q0), f"N-four-bar mechanism (IFToMM A02), N = {N}: "
        f"{N + 1} cranks, {N} couplers", np.concatenate(q_dot0))


def n_four_bar_reference(t, windows: int = 2, length: float = 1.0, mass: float = 1.0,
                         speed: float = 1.0, gravity: float = 9.81):
    """The exact motion of :func:`n_four_bar` by its one degree of freedom: the crank angle
    phi from the vertical (increasing as B0 moves along +x) obeys I phi'' = W sin(phi), with
    I = (N + 1) m L^2 / 3 + N m L^2 and W = g ((N + 1) m L / 2 + N m L), from Lagrange's
    equation; integrated by ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-13). Returns
    (phi, phi_dot) at the times ``t`` (increasing, from 0); B0 is at (L sin phi, L cos phi)."""
    from scipy.integrate import solve_ivp

    N, L, m = int(windows), float(length), float(mass)
    inertia = (N + 1) * m * L * L / 3 + N * m * L * L
    weight = gravity * ((N + 1) * m * L / 2 + N * m * L)
    t = np.asarray(t, dtype=np.float64)
    sol = solve_ivp(lambda _, y: [y[1], weight / inertia * np.sin(y[0])], (0.0, t[-1]),
                    [0.0, speed / L], method="DOP853", t_eval=t, rtol=1e-13, atol=1e-13)
    return sol.y[0], sol.y[1]


# the flyball governor's dimensions (IFToMM A05): shaft and arms 1 m rods of 0.01 m square
# section and density 3000 kg/m^3, the slider a 0.1 m cube, a 5 kg ball at each arm's end, the
# arms hinged at the shaft's top 0.05 m either side of it, the springs attached 0.05 m either
# side of the slider's centre and at the arms' middles
_ROD_MASS = 3000.0 * 1.0 * 0.01 * 0.01
_ROD_ACROSS = _ROD_MASS * (0.5 ** 2 + 0.005 ** 2) / 3  # about the rod's middle
_ROD_ALONG = _ROD_MASS * 2 * 0.005 ** 2 / 3
_SLIDER_MASS = 3000.0 * 0.1 ** 3
_SLIDER_INERTIA = _SLIDER_MASS * 2 * 0.05 ** 2 / 3
_HINGE = 0.05


def _arm(ball: float):
    """An arm with its ball: mass, the centre of mass's distance from the rod's middle along
    the rod, and the moments of inertia about the centre of mass (across, along)."""
    mass = _ROD_MASS + ball
    d = ball * 0.5 / mass
    across = _ROD_ACROSS + _ROD_MASS * d * d + ball * (0.5 - d) ** 2
    return mass, d, across, _ROD_ALONG


def flyball_governor(stiffness: float = 8e5, damping: float = 4e4, ball: float = 5.0,
                     spin: float = 2 * np.pi, slider: float = 0.5,
                     gravity: float = 9.81) -> Model:
    """The stiff flyball governor, IFToMM benchmark A05: a vertical shaft (1 m, pinned to the
    ground at its foot, turning freely about z), a slider on it, and two arms (1 m rods with a
    ``ball`` of 5 kg at each end) hinged to the shaft's top, 0.05 m either side of it; in place
    of the coupler rods, two spring-dampers (``stiffness`` 8e5 N/m, ``damping`` 4e4 N s/m,
    rest length 0.5 m) join the slider, 0.05 m either side of its centre, to the arms'
    middles. Gravity along -z.

    It starts with the slider at height ``slider`` (the benchmark's s = 0.5 m), the arms 30
    degrees below the horizontal (where the springs are at their rest length), everything
    turning with the shaft at ``spin`` rad/s. The spring-dampers make it stiff: their damping
    gives an eigenvalue near -2e4 1/s, which holds an explicit method to steps of about
    1e-4 s while the motion itself is slow (``method="generalized-alpha"`` in
    :func:`jaxmb.simulate` is the integrator for it). The benchmark runs 10 s and follows s,
    the slider's height (coordinate ``z_slider``).

    Bodies ``shaft``, ``slider``, ``arm1`` and ``arm2`` (spatial, each at its centre of mass; an
    arm's includes its ball), 28 coordinates, 24 equations, 4 degrees of freedom.
    """
    d = _arm(float(ball))[1]
    W = float(spin)
    # the arms' directions from their hinges, 30 degrees below the horizontal
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    centres = [np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, float(slider)])]
    frames = [np.eye(3), np.eye(3)]
    for side in (1.0, -1.0):
        u = np.array([side * c, 0.0, -s])
        centres.append(np.array([side * _HINGE, 0.0, 1.0]) + (0.5 + d) * u)
        angle = side * 2 * np.pi / 3  # the arm's z axis turned from up onto u, about y
        frames.append(np.array([[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0],
                                [-np.sin(angle), 0.0, np.cos(angle)]]))
    omega = np.array([0.0, 0.0, W])
    q0, q_dot0 = [], []
    for r, A in zip(centres, frames, strict=True):
        p = np.asarray(rot.matrix_to_euler_parameters(A), np.float64)
        q0.append(np.concatenate([r, p]))
        q_dot0.append(np.concatenate([np.cross(omega, r),
                                      np.asarray(rot.euler_parameter_rates(p, omega))]))
    params = {"k": float(stiffness), "c": float(damping), "l0": 0.5, "g": float(gravity)}
    return _mechanism(("flyball_governor", float(ball))).to_model(
        params, np.concatenate(q0), "stiff flyball governor (IFToMM A05): shaft, slider, two "
        "arms with balls, two spring-dampers", np.concatenate(q_dot0))


@functools.cache
def _mechanism(name) -> Mechanism:
    """The mechanism of one ready model, built once: its geometry and masses are params."""
    if isinstance(name, tuple) and name[0] == "n_four_bar":
        return _n_four_bar_mechanism(name[1])
    if isinstance(name, tuple) and name[0] == "flyball_governor":
        return _flyball_governor_mechanism(name[1])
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


def _n_four_bar_mechanism(N: int) -> Mechanism:
    mech = Mechanism("planar", name=f"n_four_bar_{N}", gravity=(0.0, -param("g")))
    L, m = param("L"), param("m")
    inertia = m * L * L / 12
    cranks = [mech.add_body(f"crank{k}", x=float(k), y=0.5, theta=np.pi / 2, mass=m,
                            inertia=inertia) for k in range(N + 1)]
    couplers = [mech.add_body(f"coupler{k + 1}", x=k + 0.5, y=1.0, mass=m, inertia=inertia)
                for k in range(N)]
    for k, crank in enumerate(cranks):
        mech.add(planar.revolute(mech.ground, crank, (k * L, 0.0), (-L / 2, 0.0)))
    for k, coupler in enumerate(couplers):
        mech.add(planar.revolute(cranks[k], coupler, (L / 2, 0.0), (-L / 2, 0.0)),
                 planar.revolute(cranks[k + 1], coupler, (L / 2, 0.0), (L / 2, 0.0)))
    return mech


def _flyball_governor_mechanism(ball: float) -> Mechanism:
    mech = Mechanism("spatial", name="flyball_governor", gravity=(0.0, 0.0, -param("g")))
    arm_mass, d, across, along = _arm(ball)
    shaft = mech.add_body("shaft", z=0.5, mass=_ROD_MASS,
                          inertia=(_ROD_ACROSS, _ROD_ACROSS, _ROD_ALONG))
    slider = mech.add_body("slider", z=0.5, mass=_SLIDER_MASS, inertia=(_SLIDER_INERTIA,) * 3)
    mech.add(spatial.revolute(mech.ground, shaft, (0.0, 0.0, 0.0), (0.0, 0.0, -0.5),
                              (0.0, 0.0, 1.0)),
             spatial.translational(shaft, slider, axis_i=(0.0, 0.0, 1.0)))
    for k, side in enumerate((1.0, -1.0)):
        arm = mech.add_body(f"arm{k + 1}", x=side * 0.9, z=0.5, mass=arm_mass,
                            inertia=(across, across, along))
        mech.add(spatial.revolute(shaft, arm, (side * _HINGE, 0.0, 0.5), (0.0, 0.0, -0.5 - d),
                                  (0.0, 1.0, 0.0)),
                 spatial.spring_damper(slider, arm, (side * _HINGE, 0.0, 0.0), (0.0, 0.0, -d),
                                       stiffness=param("k"), damping=param("c"),
                                       length=param("l0")))
    return mech
