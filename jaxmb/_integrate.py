"""An adaptive explicit Runge-Kutta integrator with projection, written for ``jit`` and ``vmap``.

The pair is Dormand and Prince's 5(4) (as in Hairer's DOPRI5 and scipy's RK45: the same
tableau, error estimate and fourth-order dense output), with the elementary step-size
controller: the error of a step, as the root mean square of its components scaled by
``atol + rtol * max(|y|, |y_new|)``, is at most 1 for an accepted step, and the next step is
``0.9 err^(-1/5)`` times this one, within [0.2, 5].

After every accepted step the state is passed through ``project`` (for a mechanism: q back onto
C = 0 and q_dot onto C_dot = 0), so the constraint drift stays at the projection's tolerance
however long the run. Outputs come at requested times from the dense output between the last
two projected states, each projected too.

The loop is one ``lax.while_loop``, so a whole trajectory is one compiled program and a batch of
trajectories one ``vmap`` of it; statuses are codes, never exceptions. Derivatives go through
the steps in forward mode (``jax.jvp`` of the loop); the step sizes are held fixed in them
(``stop_gradient`` on the error estimate), so they are the derivatives of the discrete solution
that the same steps give.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._status import DynamicsStatus

__all__ = ["Outcome", "integrate"]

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

_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 5.0

RUNNING = -1  # the loop's own code while it runs (never returned)
_OK = int(DynamicsStatus.OK)


class Outcome(NamedTuple):
    """What :func:`integrate` returns.

    ``outputs``: the pytree of ``output(t, y)`` at each requested time, leading axis the
    times; ``reached``: (N,) bool, the time was reached; ``status``: a
    :class:`DynamicsStatus` code, OK when every time was reached, else why the run stopped:
    STEP_SIZE_UNDERFLOW (or the code ``f`` gave at the rejected stages that drove the step
    down), MAX_STEPS, or the code ``f``/``project`` gave at an accepted state (NONFINITE where
    they gave none); ``steps``, ``rejected``: counts.
    """

    outputs: Any
    reached: Any
    status: Any
    steps: Any
    rejected: Any


def _combine(w, K):
    """sum_s w[s] K[s]: written out, since under vmap a matrix product of one lane's small
    arrays becomes a batched matmul that costs more than its arithmetic."""
    return jnp.sum(w[:, None] * K, axis=0)


def _error_norm(err, y, y_new, rtol, atol):
    scale = atol + rtol * jnp.maximum(jnp.abs(y), jnp.abs(y_new))
    return jnp.sqrt(jnp.mean((err / scale) ** 2))


def _initial_step(f0, y0, t_span, rtol, atol):
    """Hairer's starting step: about 1 % of the size of y over the size of its derivative."""
    scale = atol + rtol * jnp.abs(y0)
    d0 = jnp.sqrt(jnp.mean((y0 / scale) ** 2))
    d1 = jnp.sqrt(jnp.mean((f0 / scale) ** 2))
    h = jnp.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / jnp.where(d1 > 0, d1, 1.0))
    return jnp.minimum(h, jnp.abs(t_span))


def integrate(f, project, output, y0, times, rtol, atol, max_steps):
    """Integrate y' = f(t, y) from ``times[0]`` through the increasing ``times``.

    ``f(t, y) -> (dy, code)`` and ``project(t, y) -> (y, code)``: ``code`` a
    :class:`DynamicsStatus`, OK (0) when all is well; ``y0`` is projected first.
    ``output(t, y)`` gives what is kept at each requested time. Returns an :class:`Outcome`.

    Each of f and project has one call site in the program (its compile time grows with
    each): an iteration of the loop projects one state, the dense output at the next
    requested time before the last accepted step's end, or that end itself (the first: y0),
    which is then committed and a step is tried from it, its first stage f at that state.
    """
    dtype = y0.dtype
    N = times.shape[0]
    t0, t_end = times[0], times[-1]
    eps = jnp.finfo(dtype).eps

    class Carry(NamedTuple):
        t: Any  # the last projected state
        y: Any
        K: Any  # the stages of the step from (t, y) that gave the candidate
        h: Any  # the next step to try
        h_used: Any  # the step that gave the candidate
        t_cand: Any  # its time (t_end itself when the step was cut to land there)
        candidate: Any  # a state that passed the error test, not yet projected
        pending: Any  # whether there is one (the first: y0)
        first: Any
        i: Any  # index of the next output
        states: Any
        code: Any
        failure: Any
        steps: Any
        rejected: Any

    # the tableau as one 7 x 7 matrix whose last row is the fifth-order weights (the seventh
    # stage is f at the new point); stage 0 is f at the state itself. The stages run as a loop,
    # so f compiles once
    tableau = np.zeros((7, 7))
    for row, coeffs in enumerate(_A):
        tableau[row, :len(coeffs)] = coeffs
    tableau[6, :6] = _B
    tableau = jnp.asarray(tableau, dtype)
    nodes = jnp.asarray(np.append(_C, 1.0), dtype)
    error_weights = jnp.asarray(_E, dtype)

    def stages(t, y, h):
        """The seven stages of a step of size h from (t, y), stage 0 f at the state itself;
        the codes f gave at each."""
        def stage(s, carry):
            K, codes = carry
            k, c = f(t + nodes[s] * h, y + h * _combine(tableau[s], K))
            return K.at[s].set(k), codes.at[s].set(c)

        K, codes = jax.lax.fori_loop(0, 7, stage, (jnp.zeros((7,) + y.shape, dtype),
                                                   jnp.zeros((7,), jnp.int32)))
        return K, y + h * _combine(tableau[6], K), h * _combine(error_weights, K), codes

    interpolant = jnp.asarray(_P, dtype)

    def dense(y, h, K, s):
        powers = jnp.stack([s, s ** 2, s ** 3, s ** 4])
        return y + h * _combine(jnp.sum(interpolant * powers, axis=1), K)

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
        arg_y = jnp.where(at_output, dense(c.y, c.h_used, c.K, frac), c.candidate)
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
        y = jnp.where(landed, y_proj, c.y)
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
        K, y_new, err, codes = jax.lax.cond(
            trying, lambda: stages(t, y, h),
            lambda: (c.K, c.candidate, jnp.zeros_like(y), jnp.zeros((7,), jnp.int32)))
        c0 = jnp.where(jnp.all(jnp.isfinite(K[0])), codes[0], _or_nonfinite(codes[0]))
        step_code = jnp.max(codes[1:])
        norm = jax.lax.stop_gradient(_error_norm(err, y, y_new, rtol, atol))
        fine = (step_code == 0) & jnp.isfinite(norm)
        accept = fine & (norm <= 1.0)
        factor = jnp.where(fine, jnp.clip(_SAFETY * jnp.where(norm > 0, norm, 1e-10) ** -0.2,
                                          _MIN_FACTOR, _MAX_FACTOR), _MIN_FACTOR)
        factor = jnp.where(accept, factor, jnp.minimum(factor, 1.0))
        h_next = jax.lax.stop_gradient(jnp.where(
            c.first, _initial_step(K[0], y, t_end - t, rtol, atol), h * factor))
        # what stops the run: a state that f or project refused (NONFINITE where they gave
        # no code; a refused start reaches no time), a step below the resolution of t (the
        # code of the stages that failed on the way down, if any), or max_steps
        refused = trying & (c0 != _OK)
        code = jnp.where(refused, c0, code)
        i = jnp.where(refused & c.first, 0, i)
        tried = trying & ~refused & ~c.first
        failure = jnp.where(tried & ~fine, jnp.maximum(step_code, c.failure), c.failure)
        underflow = jnp.where(failure > _OK, failure, DynamicsStatus.STEP_SIZE_UNDERFLOW)
        # (an accepted step onto the last time finishes the run whatever its size)
        code = jnp.where(tried & ~(accept & landing) & (h_next <= 10 * eps * jnp.abs(t_new)),
                         underflow, code)
        pending = jnp.where(at_output, c.pending, (code == RUNNING) & tried & accept)
        moved = trying & ~refused
        return Carry(t, y, jnp.where(tried, K, c.K), jnp.where(moved, h_next, c.h),
                     jnp.where(tried, h, c.h_used), jnp.where(tried, t_new, c.t_cand),
                     jnp.where(tried, y_new, c.candidate),
                     pending, c.first & ~moved, i, states, code.astype(jnp.int32), failure,
                     c.steps + tried.astype(jnp.int32),
                     c.rejected + (tried & ~accept).astype(jnp.int32))

    zero = jnp.zeros((), jnp.int32)
    init = Carry(t0, y0, jnp.zeros((7,) + y0.shape, dtype), jnp.zeros((), dtype),
                 jnp.zeros((), dtype), t0, y0, jnp.ones((), bool), jnp.ones((), bool), zero,
                 jnp.broadcast_to(y0, (N,) + y0.shape), jnp.asarray(RUNNING, jnp.int32), zero,
                 zero, zero)
    out = jax.lax.while_loop(lambda c: c.code == RUNNING, step, init)
    reached = jnp.arange(N) < out.i
    return Outcome(jax.vmap(output)(times, out.states), reached, out.code, out.steps,
                   out.rejected)


def _or_nonfinite(code):
    """``code``, or NONFINITE where it says nothing went wrong (OK)."""
    return jnp.where(code > _OK, code, DynamicsStatus.NONFINITE).astype(jnp.int32)
