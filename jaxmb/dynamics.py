"""Dynamics on the constraint engine: forces from motion and motion from forces.

A constrained mechanism moves by

    M(q) q_ddot + C_q^T lam = Q(q, q_dot, t),      C(q, t) = 0,

the field's sign convention (Haug, Nikravesh, Hairer and Wanner): -C_q^T lam is the generalised
force the constraints exert, so for a driver theta_i - f(t) = 0 the torque its motor applies is
-lam_i. At any state the accelerations and multipliers solve the saddle-point system

    [ M    C_q^T ] [ q_ddot ]   [ Q     ]
    [ C_q  0     ] [ lam    ] = [ gamma ],    gamma = -(C_q q_dot)_q q_dot - 2 C_qt q_dot - C_tt.

:func:`forward_accelerations` solves it, :func:`inverse_dynamics` gives the multipliers (the
driving forces and joint reactions) of a prescribed motion, :func:`consistent_initial_state`
puts a state on C = 0 and C_dot = 0, and :func:`simulate` integrates the motion with an
adaptive Runge-Kutta pair, projecting onto the constraints after every step.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _speed, solvers
from ._compile import TRAJECTORY_OPTIONS, abstract_key, abstract_values, kernel, per_function
from ._export import jaxpr_digest
from ._integrate import Dopri5, GeneralizedAlpha, System, integrate, method_of
from ._status import DynamicsStatus
from ._validation import (
    batch_of_coordinates,
    coordinates,
    float_array,
    is_traced,
    like,
    nonnegative,
    positive_int,
    renamed,
    time_scalar,
)
from .constraints import _arity as constraints_arity
from .constraints import as_constraints, dependent_rows, replaying
from .newton._kernel import Options, init_state, resolve_tolerances, run_lanes
from .newton._sharding import BATCH_AXIS, batch_params_axis, pad_lanes, resolve_devices
from .newton._solve import solve

__all__ = ["Accelerations", "Dopri5", "Dynamics", "DynamicsStatus", "GeneralizedAlpha",
           "InitialState", "Reactions", "Simulation", "consistent_initial_state",
           "forward_accelerations", "inverse_dynamics", "simulate", "simulate_batch"]


def _arity(fn, what, counts):
    """Check that ``fn`` takes one of the positional-argument ``counts``; return how many
    it takes with params (the larger count) or without."""
    arity = constraints_arity(fn)
    if arity is None:
        return None
    lo, hi, _, sig = arity
    if not any(lo <= c <= hi for c in counts):
        names = " or ".join(f"{what}({', '.join(a)})" for a in counts.values())
        raise TypeError(f"{what} must take {names}; {getattr(fn, '__name__', fn)}{sig} does not")
    return hi


class Dynamics:
    """A constrained mechanism with mass: C(q, t) = 0, M(q), and the applied forces Q.

    Args:
      fn_or_cons: the constraints, ``fn(q, t)`` / ``fn(q, t, params)`` or a
        :class:`jaxmb.Constraints` (m equations in n coordinates).
      mass_matrix: ``mass_matrix(q)`` or ``mass_matrix(q, params)`` -> (n, n), symmetric,
        positive definite on the tangent space of the constraints (it may be singular outside
        it: Euler-parameter bodies' is, the normalisation constraint fixes that direction).
      forces: ``forces(q, q_dot, t)`` or ``forces(q, q_dot, t, params)`` -> (n,), the
        generalised applied forces, including the quadratic-velocity terms of the user's
        coordinates (M q_ddot = forces - C_q^T lam).
      name: a label for messages.

    Any coordinates work: absolute, relative joint angles, Euler parameters.
    :meth:`jaxmb.mechanisms.Mechanism.dynamics` builds one from bodies with mass.

    Example (a point mass on a rod of length L, in x and y)::

        rod = lambda q, t, p: jnp.array([q @ q - p["L"] ** 2])
        dyn = jaxmb.Dynamics(rod, lambda q, p: p["m"] * jnp.eye(2),
                             lambda q, q_dot, t, p: jnp.array([0.0, -p["m"] * p["g"]]))
        acc = jaxmb.forward_accelerations(dyn, jnp.array([1.0, 0.0]), jnp.zeros(2), 0.0,
                                          {"L": 1.0, "m": 1.0, "g": 9.81})
    """

    def __init__(self, fn_or_cons, mass_matrix: Callable, forces: Callable, *,
                 name: str | None = None):
        if not callable(mass_matrix) or not callable(forces):
            raise TypeError("Dynamics needs callables mass_matrix(q[, params]) and "
                            "forces(q, q_dot, t[, params])")
        self.constraints = as_constraints(fn_or_cons)
        self.mass_matrix = mass_matrix
        self.forces = forces
        self.name = name or self.constraints.name
        m_args = _arity(mass_matrix, "mass_matrix", {1: ("q",), 2: ("q", "params")})
        f_args = _arity(forces, "forces", {3: ("q", "q_dot", "t"),
                                           4: ("q", "q_dot", "t", "params")})
        self._m_params = m_args is None or m_args >= 2
        self._f_params = f_args is None or f_args >= 4

    def __eq__(self, other):
        return (isinstance(other, Dynamics) and other.constraints == self.constraints
                and other.mass_matrix is self.mass_matrix and other.forces is self.forces)

    def __hash__(self):
        return hash((Dynamics, self.constraints, id(self.mass_matrix), id(self.forces)))

    def __repr__(self):
        return f"Dynamics({self.name})"

    def M(self, q, params=None):
        """The mass matrix at q, (n, n), in q's dtype."""
        M = self.mass_matrix(q, params) if self._m_params and params is not None else \
            self.mass_matrix(q)
        M = jnp.asarray(M)
        n = q.shape[0]
        if M.shape != (n, n):
            raise ValueError(f"mass_matrix of {self.name} must return shape ({n}, {n}) for q of "
                             f"shape ({n},), got {M.shape}")
        return M.astype(q.dtype)

    def Q(self, q, q_dot, t, params=None):
        """The generalised applied forces at (q, q_dot, t), (n,), in q's dtype."""
        Q = self.forces(q, q_dot, t, params) if self._f_params and params is not None else \
            self.forces(q, q_dot, t)
        Q = jnp.asarray(Q)
        if Q.shape != q.shape:
            raise ValueError(f"forces of {self.name} must return shape {q.shape}, got {Q.shape}")
        return Q.astype(q.dtype)

    def kinetic_energy(self, q, q_dot, params=None):
        """T = q_dot^T M(q) q_dot / 2."""
        return 0.5 * q_dot @ self.M(q, params) @ q_dot


def _as_dynamics(dyn) -> Dynamics:
    if not isinstance(dyn, Dynamics):
        raise TypeError(f"expected a jaxmb.Dynamics, got {type(dyn).__name__} (build one with "
                        f"jaxmb.Dynamics(constraints, mass_matrix, forces) or "
                        f"Mechanism.dynamics())")
    return dyn


# --------------------------------------------------------------------------------------------
# results at one state


def _determined(status):
    """Per item: OK, or REDUNDANT (determined accelerations, minimum-norm multipliers)."""
    return (status == DynamicsStatus.OK) | (status == DynamicsStatus.REDUNDANT)


def _state_summary(status, what) -> str:
    """How many of the ``what`` are OK, and the message of each other status that occurs."""
    status = np.asarray(status).reshape(-1)
    ok = _determined(status)
    lines = [f"{int(ok.sum())} of {status.size} {what} ok."]
    for s in DynamicsStatus:
        c = int(np.sum(status == s))
        if c and s is not DynamicsStatus.OK:
            lines.append(f"{c} {s.name}: {s.message}")
    return "\n".join(lines)


def _ok_property(doc):
    return property(lambda self: _determined(self.status), doc=doc)


def _summary_of_a_state(self) -> str:
    """A readable account of the status (eagerly: it reads the values)."""
    return _state_summary(self.status, "states")


class Accelerations(NamedTuple):
    """Result of :func:`forward_accelerations`, a pytree (under ``vmap``, a batch axis first).

    Attributes:
      q_ddot: the accelerations, (n,); zero where the system is singular.
      lam: the multipliers, (m,) (the constraint force on the coordinates is -C_q^T lam).
      status: a :class:`DynamicsStatus` code: OK, REDUNDANT (dependent rows of C_q: lam is the
        minimum-norm one, the accelerations are unique), SINGULAR or NONFINITE.
    """

    q_ddot: Any
    lam: Any
    status: Any

    ok = _ok_property("Boolean: OK or REDUNDANT (q_ddot is determined).")
    summary = _summary_of_a_state


class Reactions(NamedTuple):
    """Result of :func:`inverse_dynamics`, a pytree (under ``vmap``, a batch axis first).

    Attributes:
      lam: the multipliers, (m,): minus the driving forces or torques in the rows of drivers,
        the joint reactions in the others; zero where the equations do not hold.
      status: a :class:`DynamicsStatus` code: OK, REDUNDANT (the minimum-norm lam),
        INCONSISTENT (no lam gives these accelerations) or NONFINITE.
    """

    lam: Any
    status: Any

    ok = _ok_property("Boolean: OK or REDUNDANT (lam balances the motion).")
    summary = _summary_of_a_state


class InitialState(NamedTuple):
    """Result of :func:`consistent_initial_state`, a pytree (under ``vmap``, a batch axis
    first).

    Attributes:
      q: on C(q, t) = 0 (q0 where the position solve failed), (n,).
      q_dot: with C_dot = 0 at q, (n,).
      status: a :class:`DynamicsStatus` code: OK, NOT_ASSEMBLED (the position solve did not
        converge) or NONFINITE.
    """

    q: Any
    q_dot: Any
    status: Any

    ok = _ok_property("Boolean: the state is on the constraints.")
    summary = _summary_of_a_state


# --------------------------------------------------------------------------------------------
# the saddle system


def _min_norm(A, b):
    """pinv(A) b through the SVD, and whether A x = b holds (to rounding) for it."""
    x = jnp.linalg.pinv(A) @ b
    eps = jnp.finfo(A.dtype).eps
    scale = jnp.max(jnp.abs(A)) * jnp.max(jnp.abs(x)) + jnp.max(jnp.abs(b))
    return x, jnp.max(jnp.abs(A @ x - b)) <= 1e3 * A.shape[0] * eps * scale


def _saddle(dyn: Dynamics, q, q_dot, t, params, redundant: bool, classify: bool = True,
            unrolled: bool = True, jacobian: bool = False):
    """(q_ddot, lam, status) at one state: the saddle-point system solved by
    :func:`jaxmb.solvers.saddle_solve`, or (``redundant``) by augmented Lagrangian iterations
    (:func:`jaxmb.solvers.augmented_lagrangian_solve`: the accelerations, and the minimum-norm
    lam, as smooth functions of the state, with no rank decision). ``classify``: a redundant
    solve's status tells REDUNDANT (C_q rank deficient, by its singular values) from OK, and
    SINGULAR where C_q q_ddot = gamma is not met (gamma outside the range of C_q: a singular
    configuration), to eps^(1/3) (6e-6 in float64, 5e-3 in float32) of max|C_q| max|q_ddot|
    + max|gamma|: far above what the iterations leave, far below what such a gamma gives.
    Without it (an integration's stages, off the constraints by the step's error, where the
    redundant rows need not agree) it says REDUNDANT unless the augmented mass matrix is
    singular. ``unrolled``: as for :func:`jaxmb.solvers.saddle_solve`. ``jacobian``: C_q at q
    as a fourth result."""
    cons = dyn.constraints
    n = q.shape[0]
    M = dyn.M(q, params)
    Q = dyn.Q(q, q_dot, t, params)
    # the state's dtype sets the precision: float64 params must not promote float32 terms
    J = J_q = cons.C_q(q, t, params).astype(q.dtype)
    gamma = cons.acceleration_rhs(q, q_dot, t, params).astype(q.dtype)
    m = J.shape[0]
    finite = jnp.all(jnp.isfinite(M)) & jnp.all(jnp.isfinite(J)) & \
        jnp.all(jnp.isfinite(Q)) & jnp.all(jnp.isfinite(gamma))
    # a non-finite lane solves with the identity and zeros: its status says NONFINITE
    M = jnp.where(finite, M, jnp.eye(n, dtype=q.dtype))
    J, Q, gamma = (jnp.where(finite, a, 0.0) for a in (J, Q, gamma))
    if redundant:
        q_ddot, lam, singular, violation = solvers.augmented_lagrangian_solve(M, J, Q, gamma)
        status = jnp.where(singular, DynamicsStatus.SINGULAR, DynamicsStatus.REDUNDANT)
        if classify and m:
            scale = jnp.max(jnp.abs(J)) * jnp.max(jnp.abs(q_ddot)) + jnp.max(jnp.abs(gamma))
            consistent = violation <= jnp.finfo(q.dtype).eps ** (1 / 3) * scale
            status = jnp.where(consistent,
                               jnp.where(_rank_deficient(J), status, DynamicsStatus.OK),
                               DynamicsStatus.SINGULAR)
    else:
        q_ddot, lam, singular = solvers.saddle_solve(M, J, Q, gamma, unrolled)
        status = jnp.where(singular, DynamicsStatus.SINGULAR, DynamicsStatus.OK)
    status = jnp.where(finite & jnp.all(jnp.isfinite(q_ddot)) & jnp.all(jnp.isfinite(lam)),
                       status, DynamicsStatus.NONFINITE)
    if jacobian:
        return q_ddot, lam, status.astype(jnp.int32), J_q
    return q_ddot, lam, status.astype(jnp.int32)


def _rank_deficient(J):
    """Whether J (m, n) has fewer than m independent rows: more rows than coordinates, or the
    reciprocal condition number of the equilibrated J (:func:`jaxmb.solvers.rcond`) at most
    sqrt(eps) (rows dependent to rounding, or to what a projected state leaves)."""
    m, n = J.shape
    if m > n:
        return jnp.ones((), bool)
    return ~(solvers.rcond(J) > jnp.sqrt(jnp.finfo(J.dtype).eps))


def _is_redundant(dyn, q, t, params, redundant) -> bool:
    """The ``redundant`` option: given, or (None) whether C_q's structure forces dependent
    rows: more rows than coordinates, or rows that no matching of rows to the coordinates
    they depend on can cover (structural rank < m). Read from the program of C alone, so the
    answer is the same eagerly and under a trace."""
    if redundant is not None:
        return bool(redundant)
    cons = dyn.constraints
    s = solvers.structure(cons, q, t, params)
    if s.rank < s.m:  # more rows than coordinates among them
        return True
    if not is_traced(q, t, params):  # what the structure cannot show, the values can
        extra = dependent_rows(cons, q, t, params)
        if extra > 0:
            raise ValueError(
                f"C_q of {cons.name} has {extra} dependent row(s) at q0 that its structure "
                f"does not show (redundant constraints, as in Bricard's mechanism, or a "
                f"singular configuration): pass redundant=True for the minimum-norm "
                f"multipliers, or redundant=False to run as it is (status SINGULAR)")
    return False


_NO_STATUS_FLAG = "the result carries .status (and .ok) itself"


@renamed(return_status=_NO_STATUS_FLAG)
def forward_accelerations(dyn: Dynamics, q, q_dot, t=0.0, params=None) -> Accelerations:
    """Accelerations and multipliers at a state, from the saddle-point system.

    Args:
      dyn: a :class:`Dynamics`.
      q, q_dot: the state, shape (n,) each (on the constraints, for the result to mean the
        motion: see :func:`consistent_initial_state`).
      t: time; params: as for the constraints, mass matrix and forces.

    Returns:
      :class:`Accelerations` ``(q_ddot, lam, status)``: status OK, REDUNDANT (C_q has
      dependent rows: lam is the minimum-norm one, the accelerations are unique), SINGULAR
      or NONFINITE. Where the system is singular the values are zero (never NaN).

    Jit-compiled; works under ``jit``, ``vmap`` and ``grad``.

    Example::

        m = jaxmb.models.pendulum()
        acc = jaxmb.forward_accelerations(m.dynamics, m.q0, m.q_dot0, 0.0, m.params)
        acc.q_ddot, acc.lam, bool(acc.ok)
    """
    dyn = _as_dynamics(dyn)
    q = coordinates(q)
    q_dot = like(q_dot, q, "q_dot")
    t = time_scalar(t, q.dtype)
    return Accelerations(*_forward_jit(dyn, q, q_dot, t, params))


@kernel(static_argnames=("dyn",))
def _forward_jit(dyn, q, q_dot, t, params):
    q_ddot, lam, status = _saddle(dyn, q, q_dot, t, params, redundant=False)
    # a singular system: try the redundant solve (dependent rows of C_q)
    redo = status == DynamicsStatus.SINGULAR
    q_ddot2, lam2, status2 = jax.lax.cond(
        redo, lambda: _saddle(dyn, q, q_dot, t, params, redundant=True),
        lambda: (q_ddot, lam, status))
    return (jnp.where(redo, q_ddot2, q_ddot), jnp.where(redo, lam2, lam),
            jnp.where(redo, status2, status))


@renamed(return_status=_NO_STATUS_FLAG)
def inverse_dynamics(dyn: Dynamics, q, q_dot, q_ddot, t=0.0, params=None) -> Reactions:
    """The multipliers lam of a prescribed motion: C_q^T lam = Q - M q_ddot.

    For a kinematically driven mechanism (as many independent constraints as coordinates,
    drivers included; q, q_dot, q_ddot from :func:`jaxmb.kinematic_analysis`), the rows of lam
    that belong to drivers are minus the driving forces or torques the motors apply, and the
    joint rows give the reactions (the constraint force on the coordinates is -C_q^T lam).
    With fewer constraints than coordinates the equations are overdetermined: they hold only
    for the accelerations the forces produce (else status INCONSISTENT). Redundant
    constraints get the minimum-norm lam (status REDUNDANT).

    Returns :class:`Reactions` ``(lam (m,), status)``: status OK, REDUNDANT, INCONSISTENT or
    NONFINITE. Jit-compiled; works under ``jit``, ``vmap`` and ``grad``.

    Example::

        m = jaxmb.models.slider_crank_dynamics()
        run = jaxmb.kinematic_analysis(m.constraints, m.q0, jnp.linspace(0, 1, 11), m.params)
        torque = -jax.vmap(lambda q, v, a, t: jaxmb.inverse_dynamics(
            m.dynamics, q, v, a, t, m.params).lam)(run.q, run.q_dot, run.q_ddot, run.t)[:, -1]
    """
    dyn = _as_dynamics(dyn)
    q = coordinates(q)
    q_dot = like(q_dot, q, "q_dot")
    q_ddot = like(q_ddot, q, "q_ddot")
    t = time_scalar(t, q.dtype)
    return Reactions(*_inverse_jit(dyn, q, q_dot, q_ddot, t, params))


@kernel(static_argnames=("dyn",))
def _inverse_jit(dyn, q, q_dot, q_ddot, t, params):
    cons = dyn.constraints
    J = cons.C_q(q, t, params)
    rhs = dyn.Q(q, q_dot, t, params) - dyn.M(q, params) @ q_ddot
    m, n = J.shape
    finite = jnp.all(jnp.isfinite(J)) & jnp.all(jnp.isfinite(rhs))
    J = jnp.where(finite, J, jnp.eye(m, n, dtype=q.dtype))
    rhs = jnp.where(finite, rhs, 0.0)
    lam, holds = _min_norm(J.T, rhs)
    rank = jnp.linalg.matrix_rank(J) if m else 0
    status = jnp.where(holds, jnp.where(rank < m, DynamicsStatus.REDUNDANT, DynamicsStatus.OK),
                       DynamicsStatus.INCONSISTENT)
    status = jnp.where(finite, status, DynamicsStatus.NONFINITE).astype(jnp.int32)
    return jnp.where(finite, lam, 0.0), status


@renamed(return_status=_NO_STATUS_FLAG)
def consistent_initial_state(dyn: Dynamics, q0, q_dot0, t=0.0, params=None) -> InitialState:
    """A state on the constraints near (q0, q_dot0): C(q, t) = 0 and C_dot = 0.

    q solves C(q, t) = 0 from q0 (:func:`jaxmb.solve`; with fewer constraints than
    coordinates the minimum-norm Newton steps move q0 as little as they can), and q_dot is
    q_dot0 with its component off the constraints' tangent space removed (the nearest
    velocity, in the Euclidean norm, with C_q q_dot = -C_t).

    Returns :class:`InitialState` ``(q, q_dot, status)``: status OK, NOT_ASSEMBLED (the
    position solve failed; q is q0) or NONFINITE. Works under ``jit``, ``vmap`` and ``grad``.

    Example::

        m = jaxmb.models.double_pendulum()
        state = jaxmb.consistent_initial_state(m.dynamics, m.q0 + 0.01, m.q_dot0, 0.0, m.params)
        assert state.ok   # then jaxmb.simulate(m.dynamics, state.q, state.q_dot, ...)
    """
    dyn = _as_dynamics(dyn)
    q0 = coordinates(q0, "q0")
    q_dot0 = like(q_dot0, q0, "q_dot0")
    t = time_scalar(t, q0.dtype)
    cons = dyn.constraints
    sol = solve(cons, q0, t, params)
    return InitialState(*_consistent_velocity_jit(cons, q0, sol.q, sol.ok, q_dot0, t, params))


@kernel(static_argnames=("cons",))
def _consistent_velocity_jit(cons, q0, q, converged, q_dot0, t, params):
    q = jnp.where(converged, q, q0)
    q_dot = _velocity_projection(cons, q, q_dot0, t, params)
    status = jnp.where(converged, DynamicsStatus.OK, DynamicsStatus.NOT_ASSEMBLED)
    status = jnp.where(jnp.all(jnp.isfinite(q_dot)), status, DynamicsStatus.NONFINITE)
    return q, jnp.where(jnp.isfinite(q_dot), q_dot, 0.0), status.astype(jnp.int32)


def _min_norm_correction(J, r, redundant):
    """dq of least norm with J dq = r (J (m, n), m <= n, full row rank unless redundant):
    J^T (J J^T)^-1 r by Cholesky factorisation, or (redundant) two passes of the damped
    minimum-norm step (:func:`jaxmb.solvers.damped_minimum_norm`; the second takes the first's
    residual, so the damping costs nothing in the directions it does not leave out)."""
    if not (redundant or J.shape[0] > J.shape[1]):
        return solvers.damped_minimum_norm(J, r, damped=False)[0]
    dq = solvers.damped_minimum_norm(J, r)[0]
    return dq + solvers.damped_minimum_norm(J, r - jnp.sum(J * dq[None, :], axis=1))[0]


def _velocity_residual(cons, J, q, q_dot, t, params):
    """C_dot = C_q q_dot + C_t with C_q at hand: a jvp of C in t alone (nothing to compute
    where C does not depend on t) in place of a second linearization of C (half the program
    of a velocity projection, which a simulation compiles twice)."""
    return jnp.sum(J * q_dot[None, :], axis=1) + cons.C_t(q, t, params).astype(q.dtype)


def _velocity_projection(cons, q, q_dot, t, params, redundant=False):
    J = cons.C_q(q, t, params).astype(q.dtype)
    if not J.shape[0]:
        return q_dot
    return q_dot - _min_norm_correction(
        J, _velocity_residual(cons, J, q, q_dot, t, params), redundant)


# --------------------------------------------------------------------------------------------
# simulation


class Simulation(NamedTuple):
    """Result of :func:`simulate`: a pytree, leading axis the requested times (under
    ``vmap`` or from :func:`simulate_batch`, a batch axis first).

    Attributes:
      t: the requested times, (N,).
      q, q_dot, q_ddot: positions, velocities, accelerations, (N, n); NaN at times not
        reached.
      lam: the multipliers, (N, m) (the constraint forces are -C_q^T lam).
      status: a :class:`DynamicsStatus` code per time: where reached, OK, REDUNDANT, or
        SINGULAR where the run went through a singular configuration (the accelerations are
        not determined there); at the times after a stop, the reason it stopped.
      drift: max|C| at each time, (N,); drift_velocity: max|C_dot|, (N,).
      steps, rejected: accepted and rejected integration steps in all.
    """

    t: Any
    q: Any
    q_dot: Any
    q_ddot: Any
    lam: Any
    status: Any
    drift: Any
    drift_velocity: Any
    steps: Any
    rejected: Any

    @property
    def ok(self):
        """Boolean per time: reached, with determined accelerations."""
        return _determined(self.status)

    @property
    def reached(self):
        """Boolean per time: the run got there (its state is finite), whatever the status."""
        return jnp.all(jnp.isfinite(self.q), axis=-1) if self.q.shape[-1] else \
            jnp.ones(self.q.shape[:-1], bool)

    def summary(self) -> str:
        """A readable account of the run (eagerly: it reads the values)."""
        status = np.asarray(self.status)
        if status.ndim > 1:  # a batch of runs
            status = status.reshape(-1, status.shape[-1])
            ok = np.asarray(self.reached).reshape(status.shape).all(axis=1)
            lines = [f"{int(ok.sum())} of {status.shape[0]} trajectories reached every time."]
            for s in DynamicsStatus:
                c = int(np.sum(status[~ok, -1] == s))
                if c:
                    lines.append(f"{c} {s.name}: {s.message}")
            drift = np.asarray(self.drift)
            lines.append(f"Largest constraint drift max|C|: {np.nanmax(drift):.2e}.")
            return "\n".join(lines)
        t = np.asarray(self.t)
        ok = _determined(status)
        came = np.asarray(self.reached)
        N = status.size
        lines = [f"{int(came.sum())} of {N} times reached, t from {t[0]:.6g} to "
                 f"{t[came][-1] if came.any() else t[0]:.6g}; {int(self.steps)} steps, "
                 f"{int(self.rejected)} rejected."]
        passed = came & ~ok  # reached, but the accelerations are not determined there
        for code in np.unique(status[passed]):
            s = DynamicsStatus(int(code))
            at = t[passed & (status == code)]
            lines.append(f"{at.size} time(s) passed with {s.name} (t = "
                         f"{', '.join(f'{x:.6g}' for x in at[:5])}{', ...' if at.size > 5 else ''}"
                         f"): {s.message}")
        if not came.all():
            k = int(np.argmin(came))
            s = DynamicsStatus(int(status[k]))
            lines.append(f"Stopped before t = {t[k]:.6g}: {s.name}: {s.message}")
        if (status == DynamicsStatus.REDUNDANT).any():
            lines.append(f"REDUNDANT: {DynamicsStatus.REDUNDANT.message}")
        if came.any():
            lines.append(f"Constraint drift: max|C| {np.nanmax(np.asarray(self.drift)[came]):.2e},"
                         f" max|C_dot| {np.nanmax(np.asarray(self.drift_velocity)[came]):.2e}.")
        return "\n".join(lines)


# Newton passes of a projection at most: a step leaves the state within its tolerance of
# C = 0 (a pass or two), but the initial state may be far from it, and near a singular
# configuration the damped steps of redundant constraints converge slowly
_PROJECTION_PASSES = 20


def _project_positions(cons, q, t, params, redundant):
    """q moved onto C(q, t) = 0 by at most ``_PROJECTION_PASSES`` Newton steps of least norm:
    the kernel's Newton passes (:func:`jaxmb.newton._kernel.run_lanes`) with minimum-norm
    steps through the normal equations (damped for redundant constraints); q is returned as
    far as they got (the caller checks C there). Its derivative is that of the projection onto the
    constraints, taken at the result (:func:`_projected`)."""
    solver = solvers.select(cons, q, t, params, "normal", redundant=redundant)
    # without the buffering device: it does not pay for a few passes of one lane, and it
    # made a simulation's program slower to compile (docs/performance.md#speed-devices)
    opts = Options(max_iter=_PROJECTION_PASSES, method="newton", buffered=False)
    atol, rtol = resolve_tolerances(q.dtype, None, None)
    q_, t_, p_ = jax.lax.stop_gradient((q, t, params))
    st = run_lanes(cons, solver, opts, init_state(q_[None], opts), t_, p_, atol, rtol,
                   jnp.zeros((), jnp.int32))
    return _projected(cons, redundant, st.q[0], q, t, params)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _projected(cons, redundant, q_star, q, t, params):
    """``q_star``, the projection of ``q`` onto C(., t, params) = 0, carrying the projection's
    tangent: dq* = dq - C_q^+ (C_q dq + C_t dt + C_p dp), with C_q at q*."""
    return q_star


@_projected.defjvp
def _projected_jvp(cons, redundant, primals, tangents):
    q_star, q, t, params = primals
    _, dq, dt, dp = tangents
    q_star = jax.lax.stop_gradient(q_star)
    J = cons.C_q(q_star, t, params).astype(q.dtype)
    moved = jax.jvp(lambda q_, t_, p_: cons._call(q_, t_, p_), (q_star, t, params),
                    (dq, dt, dp))[1].astype(q.dtype)
    return q_star, dq - _min_norm_correction(J, moved, redundant)


def _run(dyn, mode: _Mode, q0, q_dot0, times, params, rtol, atol, max_steps):
    """One trajectory (traceable): the integration of the saddle-point accelerations."""
    redundant = mode.redundant
    cons = dyn.constraints
    n = q0.shape[0]
    eps = jnp.finfo(q0.dtype).eps

    def split(y):
        return y[:n], y[n:]

    def f(t, y):
        q, q_dot = split(y)
        q_ddot, _, status = _saddle(dyn, q, q_dot, t, params, redundant, classify=False,
                                    unrolled=mode.unrolled)
        bad = (status != DynamicsStatus.OK) & (status != DynamicsStatus.REDUNDANT)
        return jnp.concatenate([q_dot, q_ddot]), jnp.where(bad, status, 0)

    def residual(t, q, q_dot, q_ddot, lam):
        M = dyn.M(q, params)
        J = cons.C_q(q, t, params).astype(q.dtype)
        r = jnp.concatenate([M @ q_ddot + J.T @ lam - dyn.Q(q, q_dot, t, params),
                             cons(q, t, params).astype(q.dtype)])
        return r, jnp.where(jnp.all(jnp.isfinite(r)), 0, DynamicsStatus.NONFINITE).astype(
            jnp.int32)

    m = jax.eval_shape(lambda x: cons(x, times[0], params), q0).shape[0]

    def project(t, y):
        q, q_dot = split(y)
        if not m:
            return y, jnp.zeros((), jnp.int32)
        q = _project_positions(cons, q, t, params, redundant)
        q_dot = _velocity_projection(cons, q, q_dot, t, params, redundant)
        y = jnp.concatenate([q, q_dot])
        scale = 1.0 + jnp.max(jnp.abs(q))
        c = cons(q, t, params).astype(q.dtype)
        finite = jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(c))
        code = jnp.where(finite, jnp.where(jnp.max(jnp.abs(c)) <= 1e3 * eps * scale, 0,
                                           DynamicsStatus.PROJECTION_FAILED),
                         DynamicsStatus.NONFINITE)
        return y, code.astype(jnp.int32)

    def output(t, y):
        q, q_dot = split(y)
        q_ddot, lam, status, J = _saddle(dyn, q, q_dot, t, params, redundant,
                                         unrolled=mode.unrolled, jacobian=True)
        c = cons(q, t, params).astype(q.dtype)
        cd = _velocity_residual(cons, J, q, q_dot, t, params)
        norm = (lambda v: jnp.max(jnp.abs(v))) if c.size else (lambda v: jnp.zeros((), v.dtype))
        return q, q_dot, q_ddot, lam, status, norm(c), norm(cd)

    with replaying() if mode.replay else contextlib.nullcontext():
        out = integrate(mode.method, System(f, n, m, residual), project, output,
                        jnp.concatenate([q0, q_dot0]), times, rtol, atol, max_steps)
    q, q_dot, q_ddot, lam, status, drift, drift_v = out.outputs
    failure = out.status
    reached = out.reached
    nan = jnp.asarray(jnp.nan, q0.dtype)

    def keep(a):
        return jnp.where(reached.reshape((-1,) + (1,) * (a.ndim - 1)), a, nan)

    return Simulation(times, keep(q), keep(q_dot), keep(q_ddot), keep(lam),
                      jnp.where(reached, status, failure), keep(drift), keep(drift_v),
                      out.steps - out.rejected, out.rejected)


def _differentiable(dyn, mode, rtol, atol, max_steps):
    """_run as a function of (q0, q_dot0, times, params) whose reverse-mode derivative with
    respect to q0, q_dot0 and the float leaves of params comes from forward-mode
    sensitivities (a while loop can only be differentiated forward)."""

    def run(q0, q_dot0, times, params):
        leaves, tree = jax.tree_util.tree_flatten(params)
        floats = [i for i, x in enumerate(leaves)
                  if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]

        def rebuild(values):
            full = list(leaves)
            for i, v in zip(floats, values, strict=True):
                full[i] = v
            return jax.tree_util.tree_unflatten(tree, full)

        # everything the trajectory depends on is an argument of core (a custom_vjp must not
        # close over traced values); only q0, q_dot0 and the float params get cotangents
        def primal(q0_, q_dot0_, values, times_, rtol_, atol_, steps_):
            return _run(dyn, mode, q0_, q_dot0_, times_, rebuild(values), rtol_, atol_,
                        steps_)

        @jax.custom_vjp
        def core(q0_, q_dot0_, values, times_, rtol_, atol_, steps_):
            return primal(q0_, q_dot0_, values, times_, rtol_, atol_, steps_)

        def fwd(q0_, q_dot0_, values, times_, rtol_, atol_, steps_):
            jac = jax.jacfwd(lambda *a: _float_fields(primal(*a, times_, rtol_, atol_, steps_)),
                             argnums=(0, 1, 2))(q0_, q_dot0_, values)
            # times not reached hold NaN; their derivatives are zero
            jac = jax.tree_util.tree_map(lambda j: jnp.where(jnp.isfinite(j), j, 0.0), jac)
            out = primal(q0_, q_dot0_, values, times_, rtol_, atol_, steps_)
            return out, (jac, times_, rtol_, atol_, steps_)

        def bwd(res, ct):
            jac, times_, rtol_, atol_, steps_ = res
            grads = []
            for a in range(3):
                parts = [jax.tree_util.tree_map(
                    lambda j, c=c: jnp.tensordot(jnp.where(jnp.isfinite(c), c, 0.0), j,
                                                 axes=c.ndim), field[a])
                    for field, c in zip(jac, _float_fields(ct), strict=True)]
                grads.append(jax.tree_util.tree_map(lambda *xs: sum(xs), *parts))
            return (*grads, jnp.zeros_like(times_), jnp.zeros_like(rtol_),
                    jnp.zeros_like(atol_), np.zeros(np.shape(steps_), jax.dtypes.float0))

        core.defvjp(fwd, bwd)
        return core(q0, q_dot0, [leaves[i] for i in floats], times, rtol, atol,
                    jnp.asarray(max_steps, jnp.int32))

    return run


def _float_fields(sim: Simulation):
    """The fields of a Simulation that carry derivatives (positions to drift)."""
    return (sim.q, sim.q_dot, sim.q_ddot, sim.lam, sim.drift, sim.drift_velocity)


class _Mode(NamedTuple):
    """The static options of a simulation kernel."""

    redundant: bool  # the saddle system by augmented Lagrangian iterations (minimum-norm lam)
    method: Any  # a Dopri5 or a GeneralizedAlpha
    # the small saddle systems unrolled (simulate_batch: faster on many lanes) or by LAPACK
    # (one trajectory: its first call is mostly compiling, and LAPACK compiles faster)
    unrolled: bool = True
    replay: bool = True  # the replay speed device (C's jaxpr replayed while tracing)


def _mode(redundant, method, unrolled: bool = True) -> _Mode:
    """``method``: a method object (from :func:`method_of`); the replay device as
    ``JAXMB_DISABLE`` says now (part of the kernels' static arguments, so both settings'
    programs are kept apart)."""
    if redundant and isinstance(method, GeneralizedAlpha):
        raise ValueError("method='generalized-alpha' needs independent constraints (its "
                         "Newton iterations solve for every multiplier); redundant "
                         "constraints run with method='dopri5' and redundant=True")
    return _Mode(bool(redundant), method, bool(unrolled), _speed.enabled("replay"))


jax.export.register_namedtuple_serialization(Simulation, serialized_name="jaxmb.Simulation")


def _export_key(static, named):
    """What a simulation's program depends on beyond jaxmb (see :mod:`jaxmb._export`): the
    traced programs of C, M and Q at the run's shapes, with their constants, and the mode."""
    dyn, mode = static["dyn"], static["mode"]
    digests = _program_digests(dyn, *abstract_key((named["q0"], named["params"])))
    return None if digests is None else (digests, repr(mode), dyn.constraints.jacobian)


def _dynamics_identity(dyn):
    # kept by C's function; the mass matrix and force functions tell dynamics sharing it apart
    return dyn.constraints.fn, (dyn.constraints.jacobian, dyn.mass_matrix, dyn.forces)


@per_function(_dynamics_identity)
def _program_digests(dyn, tree, avals):
    """The digests of the programs of C, M and Q at these shapes (traced once per function
    and shapes, not at every call), or None where one cannot stand for its function."""
    q, params = abstract_values(tree, avals)
    t = jax.ShapeDtypeStruct((), q.dtype)
    programs = (solvers.program(dyn.constraints, q, t, params),
                jax.make_jaxpr(lambda q_, p_: dyn.M(q_, p_))(q, params),
                jax.make_jaxpr(lambda q_, v_, t_, p_: dyn.Q(q_, v_, t_, p_))(q, q, t, params))
    digests = tuple(jaxpr_digest(j) for j in programs)
    return None if None in digests else digests


@kernel(static_argnames=("dyn", "mode"), options=TRAJECTORY_OPTIONS, export=_export_key)
def _simulate_jit(dyn, mode, q0, q_dot0, times, params, rtol, atol, max_steps):
    run = _differentiable(dyn, mode, jnp.asarray(rtol, q0.dtype),
                          jnp.asarray(atol, q0.dtype), max_steps)
    return run(q0, q_dot0, times, params)


def _check(dyn, q0, q_dot0, times, rtol, atol, max_steps):
    dyn = _as_dynamics(dyn)
    q0 = coordinates(q0, "q0")
    q_dot0 = like(q_dot0, q0, "q_dot0")
    times = float_array(times, "times")
    if times.ndim != 1 or times.shape[0] < 1:
        raise ValueError(f"times must be a 1-D array of at least one time, got shape "
                         f"{times.shape}")
    nonnegative(rtol=rtol, atol=atol)
    if not (isinstance(rtol, (int, float)) and rtol > 0) and not is_traced(rtol):
        raise ValueError(f"rtol must be a number > 0, got {rtol!r}")
    return dyn, q0, q_dot0, times.astype(q0.dtype), positive_int(max_steps, "max_steps")


def _first(times):
    """times[0]; read on the host when concrete (indexing a JAX array compiles a program the
    first time in a process)."""
    return times[0] if is_traced(times) else np.asarray(times)[0]


def simulate(dyn: Dynamics, q0, q_dot0, times, params=None, *, method="dopri5",
             rtol: float = 1e-8, atol: float = 1e-10, max_steps: int = 100_000,
             redundant=None) -> Simulation:
    """Integrate the motion from (q0, q_dot0) at ``times[0]`` and return it at ``times``.

    With ``method="dopri5"`` (the default) the accelerations at every stage come from the
    saddle-point system (index 1) and the integrator is the Dormand-Prince 5(4) pair with
    error control and dense output (as Hairer's DOPRI5); after every accepted step q is
    projected back onto C = 0 and q_dot onto C_dot = 0 (minimum-norm corrections), so the
    constraint drift stays at rounding level however long the run. With
    ``method="generalized-alpha"`` (:class:`GeneralizedAlpha`) the equations of motion and C
    = 0 are solved together at each step by Newton's method (index 3), with error control
    on q: an implicit, second-order method whose steps are not limited by stiff springs and
    dampers (an explicit method's are), for stiff models; its outputs are projected the same
    way. The initial state is projected first (give a consistent one, e.g. from
    :func:`consistent_initial_state`, to start where you mean to).

    Args:
      dyn: a :class:`Dynamics`.
      q0, q_dot0: the initial state, shape (n,) each; their dtype sets the precision.
      times: increasing output times, shape (N,); the run starts at ``times[0]``.
      params: as for the dynamics' functions.
      method: ``"dopri5"`` or ``"generalized-alpha"``, or a :class:`Dopri5` or
        :class:`GeneralizedAlpha` instance (``GeneralizedAlpha(rho_inf=0.8)`` for more
        numerical damping); an unknown name raises a ``ValueError`` that lists the known ones.
      rtol, atol: the step error tolerances, relative and absolute, per component of (q,
        q_dot) (of q, for generalized-alpha).
      max_steps: the most steps (accepted or not) before giving up (status MAX_STEPS).
      redundant: solve the saddle system by augmented Lagrangian iterations, for
        redundant constraints (C_q rank deficient everywhere, as in Bricard's mechanism) or
        through singular configurations (C_q losing rank at some states): smooth
        accelerations, lam the minimum-norm multipliers to about 1e-10 of the forces.
        ``None`` (the default): True where the structure of C_q forces dependent rows
        (more rows than coordinates, or structural rank below m), else False. Constraints
        that are redundant only numerically (Bricard's mechanism: jaxmb.degrees_of_freedom
        shows it) need ``redundant=True``: eagerly, a ``ValueError`` says so; under a trace,
        where the values are unknown, the run stops at once with status SINGULAR.

    Returns:
      :class:`Simulation` with ``q``, ``q_dot``, ``q_ddot`` (N, n), ``lam`` (N, m), a
      :class:`DynamicsStatus` per time and the drift; ``summary()`` reads it. Never raises
      on values: a failure stops the run with its status at the times not reached.

    Example::

        m = jaxmb.models.pendulum(length=1.0, angle=np.pi / 2)   # released from the horizontal
        sim = jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, np.linspace(0.0, 1.0, 21), m.params)
        assert sim.ok.all()
        print(sim.summary())

    Jit-compiled and vmappable (over initial states, times and params: each trajectory ends
    on its own; see also :func:`simulate_batch`). ``jax.grad`` (reverse mode) of any result
    with respect to q0, q_dot0 and params works: it is computed from forward-mode
    sensitivities through the steps (one per float input, so its cost grows with their
    number); forward mode (``jax.jvp``, ``jax.jacfwd``) of ``simulate`` itself is not
    available.
    """
    method = method_of(method)
    dyn, q0, q_dot0, times, max_steps = _check(dyn, q0, q_dot0, times, rtol, atol, max_steps)
    redundant = _is_redundant(dyn, q0, _first(times), params, redundant)
    return _simulate_jit(dyn, _mode(redundant, method, unrolled=False), q0, q_dot0, times,
                         params, rtol, atol, max_steps)


@kernel(static_argnames=("dyn", "mode", "params_axis", "sequential"))
def _batch_jit(dyn, mode, q0s, q_dot0s, times, params, rtol, atol, max_steps,
               params_axis, sequential=False):
    rtol = jnp.asarray(rtol, q0s.dtype)
    atol = jnp.asarray(atol, q0s.dtype)
    run = _differentiable(dyn, mode, rtol, atol, max_steps)

    def one(q0, q_dot0, p):
        return run(q0, q_dot0, times, p)

    if sequential:  # one trajectory after another: LAPACK sees one matrix per call
        if params_axis is None:
            return jax.lax.map(lambda a: one(*a, params), (q0s, q_dot0s))
        return jax.lax.map(lambda a: one(*a), (q0s, q_dot0s, params))
    return jax.vmap(one, in_axes=(0, 0, params_axis))(q0s, q_dot0s, params)


def simulate_batch(dyn: Dynamics, q0s, q_dot0s, times, params=None, *,
                   batch_params: bool = False, devices=None, method="dopri5",
                   rtol: float = 1e-8, atol: float = 1e-10, max_steps: int = 100_000,
                   redundant=None) -> Simulation:
    """:func:`simulate` of many trajectories at once, optionally over several devices.

    Args:
      q0s, q_dot0s: initial states, shape (B, n) each, one trajectory per row.
      times: the output times, shared by all trajectories.
      params: shared by all, or with ``batch_params=True`` a pytree whose every leaf has a
        leading axis of length B (one parameter set per row).
      devices: ``None`` (one device), ``"all"`` or a list of devices: the trajectories are
        spread over them with ``jax.shard_map`` (padded to a multiple of the device count).
        On CPU devices each device runs its trajectories one after another.

    Returns:
      :class:`Simulation` whose fields have the batch as their leading axis. Each trajectory
      has its own steps and statuses: a NaN parameter set fails alone.

    ``dyn``, ``method``, ``rtol``, ``atol``, ``max_steps`` and ``redundant`` are those of
    :func:`simulate`.

    Example::

        m = jaxmb.models.pendulum()
        lengths = np.array([0.5, 1.0, 2.0])
        rows = {k: np.full(3, v) for k, v in m.params.items()} | {"L": lengths}
        q0s = np.stack([jaxmb.models.pendulum(length=L).q0 for L in lengths])
        sims = jaxmb.simulate_batch(m.dynamics, q0s, np.zeros_like(q0s),
                                    np.linspace(0.0, 0.5, 6), rows, batch_params=True)
        sims.q.shape, sims.ok.all()    # (3, 6, 3), True
    """
    dyn = _as_dynamics(dyn)
    method = method_of(method)
    mesh, _ = resolve_devices(devices, q0s)
    q0s = jnp.asarray(batch_of_coordinates(q0s))
    q_dot0s = jnp.asarray(batch_of_coordinates(q_dot0s, "q_dot0s")).astype(q0s.dtype)
    if q_dot0s.shape != q0s.shape:
        raise ValueError(f"q_dot0s must have the shape of q0s, {q0s.shape}, got "
                         f"{q_dot0s.shape}")
    B = q0s.shape[0]
    _, _, _, times, max_steps = _check(dyn, q0s[0] if B else jnp.zeros(q0s.shape[1:]),
                                       q_dot0s[0] if B else jnp.zeros(q0s.shape[1:]), times,
                                       rtol, atol, max_steps)
    params_axis = batch_params_axis(params, B, batch_params)
    p0 = jax.tree_util.tree_map(lambda x: x[0], params) if batch_params and B else params
    mode = _mode(_is_redundant(dyn, q0s[0], _first(times), p0, redundant) if B else
                 bool(redundant), method)
    args = (rtol, atol, max_steps, params_axis)
    if mesh is None or B == 0:
        return _batch_jit(dyn, mode, q0s, q_dot0s, times, params, *args)
    D = mesh.devices.size

    def padded(x):
        return pad_lanes(x, D)

    pp = jax.tree_util.tree_map(padded, params) if batch_params else params
    res = _sharded_jit(dyn, mode, mesh, padded(q0s), padded(q_dot0s), times, pp, *args)
    return jax.tree_util.tree_map(lambda a: a[:B], res) if B % D else res


@kernel(static_argnames=("dyn", "mode", "mesh", "params_axis"))
def _sharded_jit(dyn, mode, mesh, q0s, q_dot0s, times, params, rtol, atol, max_steps,
                 params_axis):
    from jax.sharding import PartitionSpec as P

    lead = P(BATCH_AXIS)
    sequential = mesh.devices.flat[0].platform == "cpu"

    def local(q0s_, q_dot0s_, params_):
        return _batch_jit(dyn, mode, q0s_, q_dot0s_, times, params_, rtol, atol,
                          max_steps, params_axis, sequential)

    p_spec = lead if params_axis == 0 else P()
    return jax.shard_map(local, mesh=mesh, in_specs=(lead, lead, p_spec), out_specs=lead,
                         check_vma=False)(q0s, q_dot0s, params)

