"""Velocity, acceleration and kinematic analysis over time.

Given the constraint equations C(q, t) = 0 of a driven mechanism (as many independent equations
as coordinates), the velocities and accelerations follow from the time derivatives of C:

    C_q q_dot  = nu    = -C_t
    C_q q_ddot = gamma = -(C_q q_dot)_q q_dot - 2 C_qt q_dot - C_tt

:func:`velocities` and :func:`accelerations` solve these linear systems at one configuration.
:func:`kinematic_analysis` drives the mechanism through a sequence of times: at each time it
solves positions by Newton-Raphson, warm-started from the previous time's solution extrapolated
along its velocity and acceleration (so the mechanism stays on its assembly branch and Newton
needs two or three iterations), then velocities and accelerations. The whole sweep is one
jit-compiled ``lax.scan``. A time at which the mechanism locks (no position solution, or a
numerically singular C_q) is flagged, and the first such time is reported.

Linear systems: square (m = n) by LU; redundant (m > n, consistent) by least squares and
underdetermined (m < n) by the minimum-norm solution, both through the pseudo-inverse.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import solvers
from ._compile import kernel
from ._validation import (
    batch_of_coordinates,
    coordinates,
    like,
    nonnegative,
    removed_field,
    renamed,
    time_scalar,
)
from .constraints import as_constraints
from .newton._implicit import implicit
from .newton._kernel import resolve_tolerances, run_phases
from .newton._sharding import BATCH_AXIS, batch_params_axis, pad_lanes, resolve_devices
from .newton._solve import options
from .newton._types import Status

__all__ = ["KinematicAnalysis", "accelerations", "kinematic_analysis",
           "kinematic_analysis_batch", "velocities"]

_PREDICTORS = ("quadratic", "linear", "none")


# --------------------------------------------------------------------------------------------
# linear algebra


def _factor(J):
    """A reusable solver for J x = b: equilibrated LU for square J (zero where singular), the
    pseudo-inverse otherwise."""
    m, n = J.shape
    if m == n:
        lu = solvers.lu_factor(J)
        return lambda b: solvers.lu_apply(lu, b)
    P = jnp.linalg.pinv(J)
    return lambda b: P @ b


def default_singular_tol(dtype) -> float:
    """Default threshold on the reciprocal condition number of C_q: ``eps ** (1/3)``.

    float64: about 6e-6; float32: about 5e-3. At a lock (a fold of the solution curve)
    Newton converges only linearly and stops within about ``sqrt(tolerance)`` of the double
    root, where the reciprocal condition number is of order ``sqrt(eps)``: the threshold sits
    above that, so a time exactly at the lock is flagged, and far below the values met even
    very near it (the number grows like the square root of the distance from the lock, so at
    1e-10 of the time scale away from it it is already above 1e-5).
    """
    return float(jnp.finfo(dtype).eps) ** (1.0 / 3.0)


# --------------------------------------------------------------------------------------------
# velocities and accelerations at one configuration


def _where_regular(J, x, singular_tol):
    """x, or NaN where J is numerically singular (the lock rule of the sweeps)."""
    return jnp.where(solvers.rcond(J) >= singular_tol, x, jnp.nan)


@kernel(static_argnames=("cons",))
def _velocities_jit(cons, q, t, params, singular_tol):
    J = cons.C_q(q, t, params)
    return _where_regular(J, _factor(J)(cons.velocity_rhs(q, t, params)), singular_tol)


@kernel(static_argnames=("cons",))
def _accelerations_jit(cons, q, q_dot, t, params, singular_tol):
    J = cons.C_q(q, t, params)
    return _where_regular(J, _factor(J)(cons.acceleration_rhs(q, q_dot, t, params)),
                          singular_tol)


def _singular_tol(singular_tol, dtype):
    """``singular_tol``, checked; None: :func:`default_singular_tol` of the dtype."""
    nonnegative(singular_tol=singular_tol)
    return default_singular_tol(dtype) if singular_tol is None else singular_tol


def velocities(fn_or_cons, q, t=0.0, params=None, *, singular_tol=None):
    """Velocities q_dot from C_q q_dot = nu = -C_t at a solved configuration q.

    Args:
      fn_or_cons: ``fn(q, t)`` / ``fn(q, t, params)`` or a :class:`jaxmb.Constraints`.
      q: a configuration that satisfies C(q, t) = 0, shape ``(n,)``.
      t: time (scalar).
      params: pytree passed to ``fn`` (omit for ``fn(q, t)``).
      singular_tol: C_q counts as singular where the reciprocal condition number of the
        equilibrated C_q is below this (``None``: :func:`default_singular_tol` of q's dtype),
        the rule by which :func:`kinematic_analysis` flags a lock.

    Returns:
      ``q_dot``, shape ``(n,)``, in q's dtype. Square systems are solved by LU; a redundant
      system (m > n) by least squares, an underdetermined one (m < n) by the minimum-norm
      solution (the velocities are then not unique: add drivers). Where C_q is singular (a
      locked configuration, where the velocities are unbounded) every entry is NaN.

    Jit-compiled; works under ``jit``, ``vmap`` and ``grad``.

    Example::

        m = jaxmb.models.slider_crank()
        q = jaxmb.solve(m.constraints, m.q0, 0.3, m.params).q
        q_dot = jaxmb.velocities(m.constraints, q, 0.3, m.params)
        q_ddot = jaxmb.accelerations(m.constraints, q, q_dot, 0.3, m.params)
    """
    cons = as_constraints(fn_or_cons)
    q = coordinates(q)
    return _velocities_jit(cons, q, time_scalar(t, q.dtype), params,
                           _singular_tol(singular_tol, q.dtype))


def accelerations(fn_or_cons, q, q_dot, t=0.0, params=None, *, singular_tol=None):
    """Accelerations q_ddot from C_q q_ddot = gamma at a configuration q with velocities q_dot.

    ``gamma = -(C_q q_dot)_q q_dot - 2 C_qt q_dot - C_tt`` (:meth:`Constraints.acceleration_rhs`,
    two nested jvps, no Hessian). ``q`` must satisfy C = 0 and ``q_dot`` the velocity equations
    (e.g. from :func:`velocities`). Shapes, solvers, ``singular_tol`` (NaN where C_q is
    singular) and transformations as :func:`velocities`.
    """
    cons = as_constraints(fn_or_cons)
    q = coordinates(q)
    q_dot = like(q_dot, q, "q_dot")
    return _accelerations_jit(cons, q, q_dot, time_scalar(t, q.dtype), params,
                              _singular_tol(singular_tol, q.dtype))


# --------------------------------------------------------------------------------------------
# the analysis result


class KinematicAnalysis(NamedTuple):
    """Result of :func:`kinematic_analysis`: a pytree, so it passes through ``jit`` and ``vmap``.

    The leading axis of every per-time field is the time axis (N samples); under ``jax.vmap``
    a batch axis comes first.

    Attributes:
      t: the analysis times, shape ``(N,)``.
      q, q_dot, q_ddot: positions, velocities and accelerations, shape ``(N, n)``. At a time
        whose position solve failed all three are NaN; at a converged time where C_q is
        numerically singular (``rcond < singular_tol``) ``q`` is the solution but ``q_dot`` and
        ``q_ddot`` are NaN (they are unbounded at a lock).
      status: the :class:`jaxmb.Status` code of each time's position solve, ``(N,)``.
      steps: position-solve steps (Newton and Levenberg-Marquardt) taken at each time,
        ``(N,)``.
      residual_norm: max|C| at the returned position (at the last iterate where a solve
        failed), ``(N,)``.
      rcond: reciprocal condition number of the row- and column-equilibrated C_q at each
        solved position (NaN where the solve failed), ``(N,)``.
      locked: True where the solve failed or ``rcond < singular_tol``, ``(N,)``.
      lock_index: index of the first locked time, -1 when none (int32 scalar).
      lock_time: ``times[lock_index]``, NaN when none (scalar).
    """

    t: Any
    q: Any
    q_dot: Any
    q_ddot: Any
    status: Any
    steps: Any
    residual_norm: Any
    rcond: Any
    locked: Any
    lock_index: Any
    lock_time: Any

    times = removed_field("KinematicAnalysis", "times", "t")
    iterations = removed_field("KinematicAnalysis", "iterations", "steps")
    converged = removed_field("KinematicAnalysis", "converged",
                              "ok (converged and not locked) or status == Status.CONVERGED")

    @property
    def ok(self):
        """Boolean (array) per time: converged and not locked; q, q_dot, q_ddot all valid."""
        return ~self.locked

    def summary(self) -> str:
        """A readable account of the sweep: how many times converged, and the first lock.

        Runs eagerly (it reads the values). For a batch (from ``jax.vmap``) it reports how many
        trajectories locked and the earliest lock.
        """
        status = np.asarray(self.status)
        times = np.asarray(self.t)
        lock_index = np.asarray(self.lock_index)
        if status.ndim == 1:
            return _summary_one(status, times, np.asarray(self.locked), int(lock_index),
                                np.asarray(self.rcond), np.asarray(self.steps))
        status = status.reshape(-1, status.shape[-1])
        lock_index = lock_index.reshape(-1)
        times = times.reshape(-1, times.shape[-1])
        if times.shape[0] == 1:
            times = np.broadcast_to(times, status.shape)
        B, N = status.shape
        ok = int(np.sum(status == Status.CONVERGED))
        lines = [f"{B} trajectories of {N} times: {ok} of {B * N} position solves converged."]
        locked = lock_index >= 0
        if locked.any():
            first = np.flatnonzero(locked)
            lane = first[np.argmin(times[first, lock_index[first]])]
            lines.append(f"{int(locked.sum())} of {B} trajectories lock; the earliest, "
                         f"trajectory {lane}, at t = {times[lane, lock_index[lane]]:.6g} "
                         f"(time index {lock_index[lane]}).")
        else:
            lines.append("No trajectory locks.")
        return "\n".join(lines)


def _summary_one(status, times, locked, lock_index, rcond, iterations):
    N = status.size
    ok = status == Status.CONVERGED
    lines = [f"{int(ok.sum())} of {N} position solves converged"
             + (f" (steps per time: median {int(np.median(iterations[ok]))}, "
                f"max {int(iterations[ok].max())})." if ok.any() else ".")]
    if lock_index < 0:
        if ok.any():
            k = int(np.nanargmin(np.where(ok, rcond, np.nan)))
            lines.append(f"No lock: C_q stays regular (smallest reciprocal condition number "
                         f"{rcond[k]:.3g}, at t = {times[k]:.6g}).")
        return "\n".join(lines)
    s = int(status[lock_index])
    if s == Status.CONVERGED:
        why = (f"C_q is numerically singular there (reciprocal condition number "
               f"{rcond[lock_index]:.2g}): a toggle, dead-centre or change point")
    else:
        why = f"{Status(s).name}: {Status(s).message}"
    lines.append(f"LOCK at t = {times[lock_index]:.6g} (time index {lock_index} of {N}): {why}")
    if lock_index > 0:
        lines.append(f"  (the last unlocked time is t = {times[lock_index - 1]:.6g}; the lock "
                     f"lies between the two)")
    n_failed = int(np.sum(~ok))
    n_locked = int(np.sum(locked))
    lines.append(f"{n_locked} of {N} times locked, {n_failed} of them without a position "
                 f"solution.")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# the sweep


class _Carry(NamedTuple):
    q: Any  # last converged configuration
    q_dot: Any  # its velocity (zeros when unknown)
    q_ddot: Any
    t: Any  # its time
    has_rates: Any  # whether q_dot and q_ddot may be used for the prediction


def _sweep(cons, q0, times, params, atol, rtol, opts, predictor, singular_tol, linear_solver):
    dtype = q0.dtype
    n = q0.shape[0]
    nan = jnp.asarray(jnp.nan, dtype)
    params_ng = jax.lax.stop_gradient(params)
    solver = solvers.select(cons, q0, times[0], params, linear_solver)

    def step(carry: _Carry, t):
        t_ng = jax.lax.stop_gradient(t)
        dt = t_ng - carry.t
        if predictor == "quadratic":
            guess = carry.q + carry.q_dot * dt + 0.5 * carry.q_ddot * dt * dt
        elif predictor == "linear":
            guess = carry.q + carry.q_dot * dt
        else:
            guess = carry.q
        # Guarded prediction: the extrapolated guess is used only where it does not raise max|C|
        # above that of the previous solution (near a toggle the extrapolation can overshoot
        # onto the other branch, or past the fold).
        if predictor != "none":
            def residual(q_):
                r = jnp.max(jnp.abs(cons._call(q_, t_ng, params_ng)))
                return jnp.where(jnp.isfinite(r), r, jnp.inf)

            use = carry.has_rates & (residual(guess) <= residual(carry.q))
            guess = jnp.where(use, guess, carry.q)
        sol = run_phases(cons, solver, opts, guess[None], t_ng, params_ng, atol, rtol)
        sol = jax.tree_util.tree_map(lambda a: a[0], sol)
        converged = sol.status == Status.CONVERGED
        q_solved = sol.q

        # Positions carry their implicit-function tangent; velocities and accelerations are
        # solved at them (and so differentiate through them). At masked-out times everything
        # is evaluated at the last good configuration with the identity as the matrix, so no
        # inf or NaN enters any value or gradient that is kept.
        q = implicit(cons, q_solved, converged, t, params, singular_tol)
        q_eval = jnp.where(converged, q, carry.q)
        J = cons.C_q(q_eval, t, params)
        rcond = jnp.where(converged, solvers.rcond(J), nan)
        regular = converged & (rcond >= singular_tol)
        m = J.shape[0]
        solve = _factor(jnp.where(regular, J, jnp.eye(m, n, dtype=dtype)))
        q_dot = solve(jnp.where(regular, cons.velocity_rhs(q_eval, t, params), 0.0))
        q_dot = jnp.where(regular, q_dot, 0.0)
        q_ddot = solve(jnp.where(regular, cons.acceleration_rhs(q_eval, q_dot, t, params), 0.0))
        q_ddot = jnp.where(regular, q_ddot, 0.0)

        rates_ok = regular & jnp.all(jnp.isfinite(q_dot)) & jnp.all(jnp.isfinite(q_ddot))
        new_carry = _Carry(
            q=jnp.where(converged, q_solved, carry.q),
            q_dot=jnp.where(rates_ok, jax.lax.stop_gradient(q_dot), 0.0),
            q_ddot=jnp.where(rates_ok, jax.lax.stop_gradient(q_ddot), 0.0),
            t=jnp.where(converged, t_ng, carry.t),
            has_rates=rates_ok,
        )
        out = (
            jnp.where(converged, q, nan),
            jnp.where(regular, q_dot, nan),
            jnp.where(regular, q_ddot, nan),
            sol.status,
            sol.k,
            sol.residual_norm,
            rcond,
            ~regular,
        )
        return new_carry, out

    zeros = jnp.zeros_like(q0)
    init = _Carry(jax.lax.stop_gradient(q0), zeros, zeros, jax.lax.stop_gradient(times[0]),
                  jnp.zeros((), bool))
    _, (q, q_dot, q_ddot, status, iterations, residual, rcond, locked) = jax.lax.scan(
        step, init, times)
    any_lock = jnp.any(locked)
    first = jnp.argmax(locked).astype(jnp.int32)
    lock_index = jnp.where(any_lock, first, jnp.int32(-1))
    lock_time = jnp.where(any_lock, times[first], nan)
    return KinematicAnalysis(times, q, q_dot, q_ddot, status, iterations, residual, rcond,
                             locked, lock_index, lock_time)


@kernel(static_argnames=("cons", "opts", "predictor", "linear_solver"))
def _analysis_jit(cons, q0, times, params, atol, rtol, opts, predictor, singular_tol,
                  linear_solver):
    atol, rtol = resolve_tolerances(q0.dtype, atol, rtol)
    singular_tol = jnp.asarray(singular_tol, q0.dtype)
    return _sweep(cons, q0, times, params, atol, rtol, opts, predictor, singular_tol,
                  linear_solver)


@renamed(max_iter="use max_steps=")
def kinematic_analysis(fn_or_cons, q0, times, params=None, *, atol=None, rtol=None,
                       max_steps: int | None = None, method: str = "auto",
                       damped: bool = False, linear_solver: str = "auto",
                       predictor: str = "quadratic", singular_tol=None) -> KinematicAnalysis:
    """Positions, velocities and accelerations of a driven mechanism at a sequence of times.

    At each time the positions are solved by Newton-Raphson (:func:`jaxmb.solve`), warm-started
    from the previous time's solution, so the mechanism stays on the assembly branch that
    ``q0`` leads to; then the velocities (C_q q_dot = nu) and accelerations
    (C_q q_ddot = gamma). The whole sweep is one jit-compiled ``lax.scan``.

    Args:
      fn_or_cons: ``fn(q, t)`` / ``fn(q, t, params)`` or a :class:`jaxmb.Constraints`; for a
        unique motion the equations must fix every coordinate (as many independent equations
        as coordinates, drivers included). Redundant consistent equations (m > n) are solved
        by least squares.
      q0: initial guess at ``times[0]``, shape ``(n,)``; its dtype sets the precision. It need
        not be exact: the first time is solved from it, and its assembly branch is followed.
      times: 1-D array of N >= 1 times, usually increasing; steps need not be uniform.
      params: pytree passed to ``fn`` (omit for ``fn(q, t)``).
      atol, rtol, max_steps, method, damped, linear_solver: passed to each time's position
        solve, with the same defaults (see :func:`jaxmb.solve`). Each time starts from the
        last one's solution, so "auto" takes Newton's steps there; a time it cannot solve is
        a lock.
      predictor: the starting guess at each time after the first: ``"quadratic"`` (the
        default: the previous solution extrapolated with its velocity and acceleration,
        q + q_dot dt + q_ddot dt^2 / 2), ``"linear"`` (q + q_dot dt) or ``"none"`` (the
        previous solution). An extrapolated guess is taken only where its max|C| is no
        larger than the previous solution's (near a toggle it can overshoot), else the previous
        solution. Extrapolation cuts Newton to two or three iterations and, near a toggle
        position, keeps the guess on its branch.
      singular_tol: a converged time counts as locked when the reciprocal condition number of
        the equilibrated C_q is below this; ``None`` uses ``eps ** (1/3)`` of q0's dtype
        (float64: 6e-6; see :func:`default_singular_tol`).

    Returns:
      :class:`KinematicAnalysis` with ``q``, ``q_dot``, ``q_ddot`` of shape ``(N, n)``, a
      Newton ``status`` per time, and ``lock_index`` / ``lock_time``: the first time at which
      the position solve fails (``MAX_STEPS``, ``SINGULAR_JACOBIAN``, ``NONFINITE``,
      ``LOCAL_MINIMUM``: the drivers ask for a configuration the mechanism cannot reach) or
      C_q is numerically singular. Such a lock is reported, not hidden: the locked rows hold
      NaN, and the sweep carries on from the last converged configuration (it may reassemble
      later, possibly on another branch). ``res.summary()`` explains it in words.

    Example::

        m = jaxmb.models.slider_crank()
        res = jaxmb.kinematic_analysis(m.constraints, m.q0, np.linspace(0.0, 1.0, 51), m.params)
        assert res.ok.all() and int(res.lock_index) == -1
        res.t, res.q[:, 0], res.q_dot[:, 0]

    Transformations:
      * Works inside ``jax.jit``.
      * Batches through ``jax.vmap``: over parameter sets,
        ``jax.vmap(lambda p: kinematic_analysis(cons, q0, times, p))(batched_params)``
        (a pytree of arrays with a leading batch axis), or over initial configurations
        (``in_axes`` on ``q0``, e.g. the two assembly modes of a four-bar). Each trajectory
        keeps its own statuses and lock time.
      * Differentiable (``jax.jacfwd``, ``jax.grad``) with respect to ``params`` and
        ``times``: each position's derivative follows the implicit function theorem at that
        time's solution, and the velocities and accelerations differentiate through it. The
        derivatives are zero at locked times (they do not exist there), so a gradient of a
        trajectory that locks late is not spoiled by the lock.
    """
    cons = as_constraints(fn_or_cons)
    q0 = coordinates(q0, "q0")
    times, opts, singular_tol = _check_options(q0.dtype, times, atol, rtol, max_steps, method,
                                               damped, predictor, singular_tol, linear_solver)
    return _analysis_jit(cons, q0, times, params, atol, rtol, opts, predictor, singular_tol,
                         linear_solver)


def _check_options(dtype, times, atol, rtol, max_steps, method, damped, predictor,
                   singular_tol, linear_solver):
    times = jnp.asarray(times)
    if times.ndim != 1 or times.shape[0] < 1:
        raise ValueError(f"times must be a 1-D array of at least one time, got shape "
                         f"{times.shape}")
    times = times.astype(dtype)
    opts = options(atol, rtol, max_steps, damped, method)
    solvers.check_name(linear_solver)
    if predictor not in _PREDICTORS:
        raise ValueError(f"predictor must be one of {_PREDICTORS}, got {predictor!r}")
    return times, opts, _singular_tol(singular_tol, dtype)


def _batch_sweeps(cons, q0s, times, params, params_axis, atol, rtol, opts, predictor,
                  singular_tol, linear_solver, sequential=False):
    atol, rtol = resolve_tolerances(q0s.dtype, atol, rtol)
    singular_tol = jnp.asarray(singular_tol, q0s.dtype)

    def one(q0, p):
        return _sweep(cons, q0, times, p, atol, rtol, opts, predictor, singular_tol,
                      linear_solver)

    if sequential:
        # One trajectory after another, so every LAPACK call sees one matrix: on CPU host
        # devices a batched call can deadlock the thread pool they share (jax 0.10.2).
        if params_axis is None:
            return jax.lax.map(lambda q0: one(q0, params), q0s)
        return jax.lax.map(lambda a: one(*a), (q0s, params))
    return jax.vmap(one, in_axes=(0, params_axis))(q0s, params)


_BATCH_STATIC = ("cons", "params_axis", "opts", "predictor", "linear_solver")


@kernel(static_argnames=_BATCH_STATIC)
def _analysis_batch_jit(cons, q0s, times, params, params_axis, atol, rtol, opts, predictor,
                        singular_tol, linear_solver):
    return _batch_sweeps(cons, q0s, times, params, params_axis, atol, rtol, opts, predictor,
                         singular_tol, linear_solver)


@kernel(static_argnames=_BATCH_STATIC + ("mesh",))
def _analysis_sharded_jit(cons, mesh, q0s, times, params, params_axis, atol, rtol, opts,
                          predictor, singular_tol, linear_solver):
    from jax.sharding import PartitionSpec as P

    lead = P(BATCH_AXIS)
    p_spec = lead if params_axis == 0 else P()

    sequential = mesh.devices.flat[0].platform == "cpu"
    opts = opts._replace(per_matrix=opts.per_matrix or sequential)

    def local(q0s_, params_):
        return _batch_sweeps(cons, q0s_, times, params_, params_axis, atol, rtol, opts,
                             predictor, singular_tol, linear_solver, sequential)

    return jax.shard_map(local, mesh=mesh, in_specs=(lead, p_spec), out_specs=lead,
                         check_vma=False)(q0s, params)


@renamed(max_iter="use max_steps=")
def kinematic_analysis_batch(fn_or_cons, q0s, times, params=None, *, batch_params=False,
                             devices=None, atol=None, rtol=None,
                             max_steps: int | None = None, method: str = "auto",
                             damped: bool = False, linear_solver: str = "auto",
                             predictor: str = "quadratic",
                             singular_tol=None) -> KinematicAnalysis:
    """:func:`kinematic_analysis` of many trajectories at once, optionally over several devices.

    Args:
      q0s: initial guesses, shape ``(B, n)``: one trajectory per row (for instance the two
        assembly modes of a four-bar, or many perturbed starts).
      times: the time grid, shared by all trajectories.
      params: the parameters, shared by all trajectories; or, with ``batch_params=True``, a
        pytree whose every leaf has a leading axis of length B (one parameter set per row).
      devices: ``None`` (one device, or the devices a sharded ``q0s`` lies on), ``"all"`` or a
        list of devices: the trajectories are spread over them with ``jax.shard_map``, each
        device sweeping its share; a B that does not divide evenly is padded and the padding
        removed. Results equal the single-device run's (statuses and lock times exactly; on
        CPU devices each device sweeps its trajectories one after another, so LAPACK sees one
        matrix per call, and the floats agree to a few ulps).

    Returns:
      :class:`KinematicAnalysis` whose fields have the batch as their leading axis
      (``q`` of shape ``(B, N, n)``, ``lock_index`` of shape ``(B,)``, ...).

    ``fn_or_cons`` and the remaining options are those of :func:`kinematic_analysis`.

    Example::

        m = jaxmb.models.slider_crank()
        rods = np.array([0.45, 0.5, 0.6])
        rows = {k: np.full(3, v) for k, v in m.params.items()} | {"rod": rods}
        res = jaxmb.kinematic_analysis_batch(m.constraints, np.tile(m.q0, (3, 1)),
                                             np.linspace(0.0, 1.0, 21), rows, batch_params=True)
        res.q.shape, res.lock_index    # (3, 21, 9), [-1, -1, -1]
    """
    cons = as_constraints(fn_or_cons)
    mesh, out_sharding = resolve_devices(devices, q0s)
    q0s = jnp.asarray(batch_of_coordinates(q0s))
    B = q0s.shape[0]
    times, opts, singular_tol = _check_options(q0s.dtype, times, atol, rtol, max_steps, method,
                                               damped, predictor, singular_tol, linear_solver)
    params_axis = batch_params_axis(params, B, batch_params)
    opts = (atol, rtol, opts, predictor, singular_tol, linear_solver)
    if mesh is None:
        return _analysis_batch_jit(cons, q0s, times, params, params_axis, *opts)

    D = mesh.devices.size

    def padded(x):
        return pad_lanes(x, D)

    if B == 0:
        return _analysis_batch_jit(cons, q0s, times, params, params_axis, *opts)
    q0p = padded(q0s)
    pp = jax.tree_util.tree_map(padded, params) if params_axis == 0 else params
    res = _analysis_sharded_jit(cons, mesh, q0p, times, pp, params_axis, *opts)
    res = jax.tree_util.tree_map(lambda a: a[:B], res) if B % D else res
    if out_sharding is not None:
        from jax.sharding import NamedSharding, PartitionSpec

        lane = out_sharding[1]
        spec = lane.spec if isinstance(lane, NamedSharding) else PartitionSpec(BATCH_AXIS)
        res = jax.tree_util.tree_map(
            lambda a: jax.device_put(a, NamedSharding(lane.mesh, PartitionSpec(
                *spec, *([None] * (a.ndim - 1))))), res)
    return res
