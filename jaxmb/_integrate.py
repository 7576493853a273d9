"""Adaptive integrators with projection, written for ``jit`` and ``vmap``: one loop for every
method, the method's step (with its error estimate and dense output) and the step-size
controller apart.

:class:`Dopri5` is Dormand and Prince's explicit 5(4) pair (as Hairer's DOPRI5 and scipy's
RK45); :class:`GeneralizedAlpha` the implicit generalized-alpha method on the index-3
equations. The error of a step, a root mean square of its components scaled by ``atol + rtol
* max(|y|, |y_new|)``, is at most 1 for an accepted step, and :class:`Controller` sets the
next step from it and the estimate's order.

After every accepted step the state is passed through ``project`` (for a mechanism: q back onto
C = 0 and q_dot onto C_dot = 0), so the constraint drift stays at the projection's tolerance
however long the run; the method says which part of the projected state it goes on from.
Outputs come at requested times from the method's dense output over the last accepted step,
each projected too.

The loop is one ``lax.while_loop``, so a whole trajectory is one compiled program and a batch of
trajectories one ``vmap`` of it; statuses are codes, never exceptions. Derivatives go through
the steps in forward mode (``jax.jvp`` of the loop); the step sizes are held fixed in them
(``stop_gradient`` on the error estimate), so they are the derivatives of the discrete solution
that the same steps give.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._status import DynamicsStatus

__all__ = ["METHODS", "Controller", "Dopri5", "GeneralizedAlpha", "Outcome", "System",
           "integrate", "method_of"]

# Dormand-Prince 5(4): nodes, stages, fifth-order weights, error weights (fifth minus fourth
# order) and the coefficients of the fourth-order dense output y(t + s h) = y + h K P [s..s^4]
_C = np.array([0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1])
_A = [[], [1 / 5], [3 / 40, 9 / 40], [44 / 45, -56 / 15, 32 / 9],
      [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729],
      [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656]]
_B = np.array([35 / 384, 0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84])
_E = np.array([-71 / 57600, 0, 71 / 16695, -71 / 1920, 17253 / 339200, -22 / 525, 1 / 40])
_P = np.array([
    [1, -8048581381 / 2820520608, 8663915743 / 2820520608, -12715105075 / 11282082432],
    [0, 0, 0, 0],
    [0, 131558114200 / 32700410799, -68118460800 / 10900136933,
     87487479700 / 32700410799],
    [0, -1754552775 / 470086768, 14199869525 / 1410260304, -10690763975 / 1880347072],
    [0, 127303824393 / 49829197408, -318862633887 / 49829197408,
     701980252875 / 199316789632],
    [0, -282668133 / 205662961, 2019193451 / 616988883, -1453857185 / 822651844],
    [0, 40617522 / 29380423, -110615467 / 29380423, 69997945 / 29380423]])

# the tableau as one 7 x 7 matrix whose last row is the fifth-order weights (the seventh stage
# is f at the new point; stage 0 is f at the state itself), and the stages' nodes
_TABLEAU = np.zeros((7, 7))
for _row, _coeffs in enumerate(_A):
    _TABLEAU[_row, :len(_coeffs)] = _coeffs
_TABLEAU[6, :6] = _B
_NODES = np.append(_C, 1.0)

RUNNING = -1  # the loop's own code while it runs (never returned)
_OK = int(DynamicsStatus.OK)


class Outcome(NamedTuple):
    """What :func:`integrate` returns.

    ``outputs``: the pytree of ``output(t, y)`` at each requested time, leading axis the
    times; ``reached``: (N,) bool, the time was reached; ``status``: a
    :class:`DynamicsStatus` code, OK when every time was reached, else why the run stopped:
    STEP_SIZE_UNDERFLOW (or the code the method gave at the failed steps that drove the step
    down), MAX_STEPS, or the code ``f``/``project`` gave at an accepted state (NONFINITE where
    they gave none); ``steps``, ``rejected``: counts.
    """

    outputs: Any
    reached: Any
    status: Any
    steps: Any
    rejected: Any


class System(NamedTuple):
    """What a method may evaluate, y = [q, v] with q and v of size ``n`` each.

    ``f(t, y) -> (dy, code)``: the first-order form, dy = [v, q_ddot] (the index-1
    accelerations). ``residual(t, q, v, q_ddot, lam) -> (r, code)``: the equations of motion
    and the constraints, r = [M q_ddot + C_q^T lam - Q (n,), C (m,)], for implicit methods;
    ``m`` the number of multipliers."""

    f: Callable
    n: int
    m: int = 0
    residual: Callable | None = None


class Step(NamedTuple):
    """One attempted step of a method from (t, y) with size h."""

    y: Any  # the new state, not yet projected
    error: Any  # its error norm, as a multiple of the tolerance (accepted when <= 1)
    rate: Any  # dy at (t, y) on a first attempt (h = 0), for the first step's size
    start_code: Any  # the code f gave at (t, y) (a method that does not evaluate it there
    # after the first attempt gives OK)
    code: Any  # the code of the rest of the step (stages or iterations that failed)
    dense: Any  # what :meth:`interpolate` needs beyond the step's ends and their memories
    memory: Any  # what the new state carries into the next step


def _rms(x):
    return jnp.sqrt(jnp.mean(x * x)) if x.size else jnp.zeros((), x.dtype)


def _error_norm(err, y, y_new, rtol, atol):
    return _rms(err / (atol + rtol * jnp.maximum(jnp.abs(y), jnp.abs(y_new))))


@dataclasses.dataclass(frozen=True)
class Controller:
    """The elementary step-size controller: the next step is ``safety * err^(-1/(order+1))``
    times this one, within [``min_factor``, ``max_factor``] (at most 1 after a rejection, and
    ``min_factor`` after a step the method could not take)."""

    safety: float = 0.9
    min_factor: float = 0.2
    max_factor: float = 5.0

    def factor(self, norm, order, accept, fine):
        grow = jnp.clip(self.safety * jnp.where(norm > 0, norm, 1e-10) ** (-1.0 / (order + 1)),
                        self.min_factor, self.max_factor)
        grow = jnp.where(accept, grow, jnp.minimum(grow, 1.0))
        return jnp.where(fine, grow, self.min_factor)


@dataclasses.dataclass(frozen=True)
class Dopri5:
    """Dormand and Prince's explicit 5(4) pair (as Hairer's DOPRI5 and scipy's RK45: the same
    tableau, error estimate and fourth-order dense output) on the first-order form y' = f(t,
    y), its error the root mean square over all components of (q, v)."""

    name: ClassVar[str] = "dopri5"
    order: ClassVar[int] = 4  # of the error estimate

    def memory(self, system, y0):
        return ()

    def dense_like(self, system, y0):
        return jnp.zeros((7,) + y0.shape, y0.dtype)

    def step(self, system, t, y, memory, h, first, rtol, atol):
        dtype = y.dtype
        # the stages run as a loop, so f compiles once
        tableau, nodes = jnp.asarray(_TABLEAU, dtype), jnp.asarray(_NODES, dtype)

        def stage(s, carry):
            K, codes = carry
            k, c = system.f(t + nodes[s] * h, y + h * _combine(tableau[s], K))
            return K.at[s].set(k), codes.at[s].set(c)

        K, codes = jax.lax.fori_loop(0, 7, stage, (jnp.zeros((7,) + y.shape, dtype),
                                                   jnp.zeros((7,), jnp.int32)))
        y_new = y + h * _combine(tableau[6], K)
        err = h * _combine(jnp.asarray(_E, dtype), K)
        start = jnp.where(jnp.all(jnp.isfinite(K[0])), codes[0], _or_nonfinite(codes[0]))
        return Step(y_new, _error_norm(err, y, y_new, rtol, atol), K[0], start,
                    jnp.max(codes[1:]), K, ())

    def commit(self, system, y, y_projected):
        """The state the next step starts from: the projected one."""
        return y_projected

    def interpolate(self, system, y, memory, y_new, memory_new, h, K, s):
        powers = jnp.stack([s, s ** 2, s ** 3, s ** 4])
        return y + h * _combine(jnp.sum(jnp.asarray(_P, y.dtype) * powers, axis=1), K)


@dataclasses.dataclass(frozen=True)
class GeneralizedAlpha:
    """The generalized-alpha method of Chung and Hulbert for the index-3 equations M q_ddot +
    C_q^T lam = Q, C = 0, in the form of Arnold and Brüls (2007): Newmark's formulas for q and
    v in an acceleration-like variable a, with (1 - alpha_m) a_{n+1} + alpha_m a_n =
    (1 - alpha_f) q_ddot_{n+1} + alpha_f q_ddot_n, and the equations of motion and C = 0 at
    t_{n+1} solved by simplified Newton iterations for (q_ddot_{n+1}, lam_{n+1}) (the Jacobian
    by ``jax.jacfwd`` at the predictor, LU-factored once per step, its constraint rows scaled
    by 1 / (beta' h^2) so that it stays well conditioned as h shrinks). Second order,
    A-stable, its high-frequency damping set by ``rho_inf`` (the spectral radius at infinite
    step: 1 keeps every mode; 0 removes the highest at once): alpha_m = (2 rho - 1)/(rho +
    1), alpha_f = rho/(rho + 1), gamma = 1/2 + alpha_f - alpha_m, beta = (gamma + 1/2)^2 / 4
    (Newmark's trapezoidal rule at rho = 1).

    The error estimate is the leading term of the local error in q, (beta - 1/6 + (alpha_m -
    alpha_f)/2) h^2 (a_{n+1} - a_n), as a root mean square over q's components (v's is of
    higher order). ``max_iterations`` Newton iterations at most; they have converged when the
    changes they make to q and to v are below 1/100 of the tolerance, and a step whose
    iterations do not converge (or stop contracting) is retried five times smaller."""

    rho_inf: float = 0.9
    max_iterations: int = 10

    name: ClassVar[str] = "generalized-alpha"
    order: ClassVar[int] = 2

    def __post_init__(self):
        rho = self.rho_inf
        if isinstance(rho, bool) or not (isinstance(rho, numbers.Real) and 0.0 <= rho <= 1.0):
            raise ValueError(f"rho_inf must be a number in [0, 1], got {rho!r}")
        it = self.max_iterations
        if isinstance(it, bool) or not (isinstance(it, numbers.Integral) and it >= 1):
            raise ValueError(f"max_iterations must be an int >= 1, got "
                             f"{self.max_iterations!r}")

    @property
    def coefficients(self):
        """(alpha_m, alpha_f, gamma, beta)."""
        rho = float(self.rho_inf)
        am, af = (2 * rho - 1) / (rho + 1), rho / (rho + 1)
        gamma = 0.5 + af - am
        return am, af, gamma, 0.25 * (gamma + 0.5) ** 2

    def memory(self, system, y0):  # (a, q_ddot, lam) at the state, the step that gave it
        n, m = system.n, system.m
        return (jnp.zeros((n,), y0.dtype), jnp.zeros((n,), y0.dtype),
                jnp.zeros((m,), y0.dtype), jnp.zeros((), y0.dtype))

    def dense_like(self, system, y0):  # (the ends and their q_ddot are all it needs)
        return ()

    def step(self, system, t, y, memory, h, first, rtol, atol):
        if system.residual is None:
            raise ValueError("the generalized-alpha method needs the equations of motion")
        return jax.lax.cond(first, lambda: self._start(system, t, y, memory),
                            lambda: self._newton(system, t, y, memory, h, rtol, atol))

    def _start(self, system, t, y, memory):
        """The first attempt: the index-1 accelerations at the initial state start a."""
        n = system.n
        dy, code = system.f(t, y)
        code = jnp.where(jnp.all(jnp.isfinite(dy)), code, _or_nonfinite(code))
        qdd = jnp.where(jnp.isfinite(dy[n:]), dy[n:], 0.0)
        zero = jnp.zeros((), y.dtype)
        return Step(y, zero, dy, code.astype(jnp.int32), jnp.zeros((), jnp.int32), (),
                    (qdd, qdd, memory[2], zero))

    def _newton(self, system, t, y, memory, h, rtol, atol):
        n = system.n
        dtype = y.dtype
        am, af, gamma, beta = self.coefficients
        q, v = y[:n], y[n:]
        a, qdd, lam, h_prev = memory
        # (h = 0 comes here only where both branches of the cond run: under vmap, for a lane's
        # first attempt, whose result is not used)
        h = jnp.where(h > 0, h, 1.0)
        # a lags q_ddot by (alpha_m - alpha_f) h: a new step size moves it along, or the
        # method falls to first order with variable steps
        a = qdd + (a - qdd) * jnp.where(h_prev > 0, h / jnp.where(h_prev > 0, h_prev, 1.0), 1.0)
        # q and v move with q_ddot_{n+1} through a_{n+1}: dq = beta' h^2 dq_ddot
        beta_ = beta * (1 - af) / (1 - am)
        gamma_ = gamma * (1 - af) / (1 - am)

        def newmark(qdd1):
            a1 = ((1 - af) * qdd1 + af * qdd - am * a) / (1 - am)
            q1 = q + h * v + h * h * ((0.5 - beta) * a + beta * a1)
            v1 = v + h * ((1 - gamma) * a + gamma * a1)
            return q1, v1, a1

        def residual(x):
            q1, v1, _ = newmark(x[:n])
            r, code = system.residual(t + h, q1, v1, x[:n], x[n:])
            r = jnp.concatenate([r[:n], r[n:] / (beta_ * h * h)])
            return r, (r, code)

        scale_q = atol + rtol * jnp.abs(q)
        scale_v = atol + rtol * jnp.abs(v)
        kappa = 0.01

        # simplified Newton: the Jacobian at the predictor, factored once per step
        x0 = jnp.concatenate([qdd, lam])
        J, (r0, code0) = jax.jacfwd(residual, has_aux=True)(x0)
        lu = jax.scipy.linalg.lu_factor(J)

        def body(c):
            x, r, code, i, _, prev = c
            dx = jax.scipy.linalg.lu_solve(lu, -r)
            step_norm = jax.lax.stop_gradient(jnp.maximum(
                _rms(beta_ * h * h * dx[:n] / scale_q), _rms(gamma_ * h * dx[:n] / scale_v)))
            ok = (code == _OK) & jnp.isfinite(step_norm) & (step_norm < prev)
            x = jnp.where(ok, x + dx, x)
            r, code_new = residual(x)[1]
            code = jnp.where(ok, code_new, jnp.where(code == _OK, DynamicsStatus.NEWTON_FAILED,
                                                     code))
            return x, r, code, i + 1, jnp.where(ok, step_norm, jnp.inf), step_norm

        def cond(c):
            _, _, code, i, step_norm, _ = c
            return (i < self.max_iterations) & (step_norm > kappa) & (code == _OK)

        inf = jnp.asarray(jnp.inf, dtype)
        x, _, code, _, step_norm, _ = jax.lax.while_loop(
            cond, body, (x0, r0, code0, jnp.zeros((), jnp.int32), inf, inf))
        code = jnp.where(code != _OK, code,
                         jnp.where(step_norm <= kappa, _OK, DynamicsStatus.NEWTON_FAILED))
        qdd1, lam1 = x[:n], x[n:]
        q1, v1, a1 = newmark(qdd1)
        y_new = jnp.concatenate([q1, v1])
        err = (beta - 1 / 6 + (am - af) / 2) * h * h * (a1 - a)
        norm = _error_norm(err, q, q1, rtol, atol)
        return Step(y_new, norm, jnp.zeros_like(y), jnp.zeros((), jnp.int32),
                    code.astype(jnp.int32), (), (a1, qdd1, lam1, h))

    def commit(self, system, y, y_projected):
        """The state the next step starts from: the projected positions (C = 0 holds there to
        the Newton iterations' tolerance already) with the step's own velocities. Their
        projection onto C_dot = 0 goes to the outputs only: fed back, it upsets the
        recursion between v and a, and the method falls to first order."""
        n = system.n
        return jnp.concatenate([y_projected[:n], y[n:]])

    def interpolate(self, system, y, memory, y1, memory1, h, dense, s):
        """Cubic Hermite interpolation of q by (q, v) and of v by (v, q_ddot) at the step's
        ends (q_ddot from their memories)."""
        n = system.n
        qdd0, qdd1 = memory[1], memory1[1]
        h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
        h01, h11 = 3 * s ** 2 - 2 * s ** 3, s ** 3 - s ** 2
        q = h00 * y[:n] + h10 * h * y[n:] + h01 * y1[:n] + h11 * h * y1[n:]
        v = h00 * y[n:] + h10 * h * qdd0 + h01 * y1[n:] + h11 * h * qdd1
        return jnp.concatenate([q, v])


METHODS = {"dopri5": Dopri5, "generalized-alpha": GeneralizedAlpha}


def method_of(method):
    """A method object from a name of :data:`METHODS` or an instance of one of them."""
    if isinstance(method, tuple(METHODS.values())):
        return method
    if isinstance(method, str) and method in METHODS:
        return METHODS[method]()
    raise ValueError(f"unknown method {method!r}: the methods are "
                     f"{', '.join(repr(k) for k in METHODS)} (or an instance of "
                     f"jaxmb.Dopri5 or jaxmb.GeneralizedAlpha)")


def _combine(w, K):
    """sum_s w[s] K[s]: written out, since under vmap a matrix product of one lane's small
    arrays becomes a batched matmul that costs more than its arithmetic."""
    return jnp.sum(w[:, None] * K, axis=0)


def _initial_step(f0, y0, t_span, rtol, atol):
    """Hairer's starting step: about 1 % of the size of y over the size of its derivative."""
    scale = atol + rtol * jnp.abs(y0)
    d0 = jnp.sqrt(jnp.mean((y0 / scale) ** 2))
    d1 = jnp.sqrt(jnp.mean((f0 / scale) ** 2))
    h = jnp.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / jnp.where(d1 > 0, d1, 1.0))
    return jnp.minimum(h, jnp.abs(t_span))


def integrate(method, system: System, project, output, y0, times, rtol, atol, max_steps,
              controller: Controller = Controller()):
    """Integrate the motion from ``y0`` at ``times[0]`` through the increasing ``times`` by
    ``method`` (:class:`Dopri5` or :class:`GeneralizedAlpha`) with the step sizes of
    ``controller``.

    ``project(t, y) -> (y, code)``: ``code`` a :class:`DynamicsStatus`, OK (0) when all is
    well; ``y0`` is projected first. ``output(t, y)`` gives what is kept at each requested
    time. Returns an :class:`Outcome`.

    Each of the method's step and project has one call site in the program (its compile time
    grows with each): an iteration of the loop projects one state, the dense output at the
    next requested time before the last accepted step's end, or that end itself (the first:
    y0), which is then committed and a step is tried from it. The first attempt (h = 0, not
    counted) judges y0 by f there and gives the first step's size.
    """
    dtype = y0.dtype
    N = times.shape[0]
    t0, t_end = times[0], times[-1]
    eps = jnp.finfo(dtype).eps

    class Carry(NamedTuple):
        t: Any  # the last projected state
        y: Any
        memory: Any  # what the method carries with it
        dense: Any  # the interpolation data of the step from (t, y) that gave the candidate
        h: Any  # the next step to try
        h_used: Any  # the step that gave the candidate
        t_cand: Any  # its time (t_end itself when the step was cut to land there)
        candidate: Any  # a state that passed the error test, not yet projected
        cand_memory: Any
        pending: Any  # whether there is one (the first: y0)
        first: Any
        i: Any  # index of the next output
        states: Any
        code: Any
        failure: Any
        steps: Any
        rejected: Any

    def step(c: Carry):
        """One projection: of the next output's dense point, or of the candidate (then it
        is committed and a step is tried from it)."""
        t_cand = c.t_cand
        tau = times[jnp.minimum(c.i, N - 1)]
        # the outputs before the candidate come from the dense output of its step; one at
        # the candidate's time is the candidate itself
        at_output = c.pending & ~c.first & (c.i < N) & (tau < t_cand)
        frac = (tau - c.t) / jnp.where(c.h_used > 0, c.h_used, 1.0)
        arg_t = jnp.where(at_output, tau, t_cand)
        arg_y = jnp.where(at_output, method.interpolate(system, c.y, c.memory, c.candidate,
                                                        c.cand_memory, c.h_used, c.dense,
                                                        frac), c.candidate)
        # (after a rejected step too, where nothing waits: a lax.cond costs more than the
        # projections it would skip)
        y_proj, pcode = project(arg_t, arg_y)
        pcode = jnp.where(jnp.all(jnp.isfinite(y_proj)), pcode, DynamicsStatus.NONFINITE)
        i = c.i
        states = c.states.at[jnp.minimum(i, N - 1)].set(
            jnp.where(at_output, y_proj, c.states[jnp.minimum(i, N - 1)]))
        i = i + at_output.astype(jnp.int32)
        committing = c.pending & ~at_output
        landed = committing & (pcode == 0)

        def cond(s):  # the requested times at the candidate's (the first: times[0])
            i_, _ = s
            return landed & (i_ < N) & (times[jnp.minimum(i_, N - 1)] <= t_cand)

        def body(s):
            i_, st = s
            return i_ + 1, st.at[i_].set(y_proj)

        i, states = jax.lax.while_loop(cond, body, (i, states))
        t = jnp.where(landed, t_cand, c.t)
        y = jnp.where(landed, jnp.where(c.first, y_proj, method.commit(system, c.candidate,
                                                                        y_proj)), c.y)
        memory = jax.tree_util.tree_map(lambda a, b: jnp.where(landed, a, b), c.cand_memory,
                                        c.memory)
        code = jnp.where(committing & ~landed, _or_nonfinite(pcode), RUNNING)
        code = jnp.where((code == RUNNING) & ~at_output & (c.steps >= max_steps) & (i < N),
                         DynamicsStatus.MAX_STEPS, code)
        code = jnp.where(i >= N, _OK, code)

        # a step from the committed state (or a retry with a smaller one); the first attempt
        # (h = 0, not counted) judges y0 by f there and gives the first step's size, also
        # where y0 is the only requested time
        trying = ~at_output & ((code == RUNNING) | (c.first & landed))
        landing = c.h >= t_end - t  # the step is cut to land on the last time
        h = jnp.where(c.first, 0.0, jnp.where(landing, t_end - t, c.h))
        t_new = jnp.where(landing & ~c.first, t_end, t + h)
        zero_code = jnp.zeros((), jnp.int32)
        st = jax.lax.cond(
            trying, lambda: method.step(system, t, y, memory, h, c.first, rtol, atol),
            lambda: Step(c.candidate, jnp.zeros((), dtype), jnp.zeros_like(y), zero_code,
                         zero_code, c.dense, c.cand_memory))
        norm = jax.lax.stop_gradient(st.error)
        fine = (st.code == 0) & jnp.isfinite(norm)
        accept = fine & (norm <= 1.0)
        h_next = jax.lax.stop_gradient(jnp.where(
            c.first, _initial_step(st.rate, y, t_end - t, rtol, atol),
            h * controller.factor(norm, method.order, accept, fine)))
        # what stops the run: a state that f or project refused (NONFINITE where they gave
        # no code; a refused start reaches no time), a step below the resolution of t (the
        # code of the steps that failed on the way down, if any), or max_steps
        refused = trying & (st.start_code != _OK)
        code = jnp.where(refused, st.start_code, code)
        i = jnp.where(refused & c.first, 0, i)
        tried = trying & ~refused & ~c.first
        # (the codes of the steps that failed since the last accepted one)
        failure = jnp.where(tried & ~fine, jnp.maximum(st.code, c.failure),
                            jnp.where(tried & accept, _OK, c.failure))
        underflow = jnp.where(failure > _OK, failure, DynamicsStatus.STEP_SIZE_UNDERFLOW)
        # (an accepted step onto the last time finishes the run whatever its size)
        code = jnp.where(tried & ~(accept & landing) & (h_next <= 10 * eps * jnp.abs(t_new)),
                         underflow, code)
        pending = jnp.where(at_output, c.pending, (code == RUNNING) & tried & accept)
        moved = trying & ~refused

        def pick(a, b):
            return jax.tree_util.tree_map(lambda u, w: jnp.where(tried, u, w), a, b)

        # the first attempt leaves the method's memory of y0 (what f gave there)
        memory = jax.tree_util.tree_map(lambda a, b: jnp.where(c.first & moved, a, b),
                                        st.memory, memory)
        return Carry(t, y, memory, pick(st.dense, c.dense), jnp.where(moved, h_next, c.h),
                     jnp.where(tried, h, c.h_used), jnp.where(tried, t_new, c.t_cand),
                     jnp.where(tried, st.y, c.candidate), pick(st.memory, c.cand_memory),
                     pending, c.first & ~moved, i, states, code.astype(jnp.int32), failure,
                     c.steps + tried.astype(jnp.int32),
                     c.rejected + (tried & ~accept).astype(jnp.int32))

    zero = jnp.zeros((), jnp.int32)
    memory0 = method.memory(system, y0)
    init = Carry(t0, y0, memory0, method.dense_like(system, y0), jnp.zeros((), dtype),
                 jnp.zeros((), dtype), t0, y0, memory0, jnp.ones((), bool), jnp.ones((), bool),
                 zero, jnp.broadcast_to(y0, (N,) + y0.shape),
                 jnp.asarray(RUNNING, jnp.int32), zero, zero, zero)
    out = jax.lax.while_loop(lambda c: c.code == RUNNING, step, init)
    reached = jnp.arange(N) < out.i
    return Outcome(jax.vmap(output)(times, out.states), reached, out.code, out.steps,
                   out.rejected)


def _or_nonfinite(code):
    """``code``, or NONFINITE where it says nothing went wrong (OK)."""
    return jnp.where(code > _OK, code, DynamicsStatus.NONFINITE).astype(jnp.int32)
