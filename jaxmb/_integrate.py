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


def integrate(f, project, output, y0, code0, times, rtol, atol, max_steps):
    """Integrate y' = f(t, y) from ``times[0]`` through the increasing ``times``.

    ``f(t, y) -> (dy, code)`` and ``project(t, y) -> (y, code)``: ``code`` a
    :class:`DynamicsStatus`, OK (0) when all is well; ``output(t, y)`` gives what is kept at
    each requested time. ``y0`` is taken as it
    is (project it first: ``y0, code0``), ``code0`` its projection's code. Returns an
    :class:`Outcome`.
    """
    dtype = y0.dtype
    N = times.shape[0]
    t0, t_end = times[0], times[-1]
    eps = jnp.finfo(dtype).eps

    f0, fcode0 = f(t0, y0)
    # the loop keeps only the projected states at the requested times (y0 stands in for those
    # not reached); what output makes of them is computed after it, for all times at once, so
    # that the loop's carry, which vmap copies at every step, stays small
    states = jnp.broadcast_to(y0, (N,) + y0.shape)
    start_ok = (code0 == 0) & (fcode0 == 0) & jnp.all(jnp.isfinite(f0)) & \
        jnp.all(jnp.isfinite(y0))
    h0 = jax.lax.stop_gradient(_initial_step(f0, y0, t_end - t0, rtol, atol))

    class Carry(NamedTuple):
        t: Any
        y: Any
        f: Any
        h: Any
        i: Any  # index of the next output
        states: Any
        code: Any
        failure: Any
        steps: Any
        rejected: Any

    # the tableau as one 7 x 7 matrix whose last row is the fifth-order weights (the seventh
    # stage is f at the new point): the stages run as a loop, so f compiles once, not seven times
    tableau = np.zeros((7, 7))
    for row, coeffs in enumerate(_A):
        tableau[row, :len(coeffs)] = coeffs
    tableau[6, :6] = _B
    tableau = jnp.asarray(tableau, dtype)
    nodes = jnp.asarray(np.append(_C, 1.0), dtype)
    error_weights = jnp.asarray(_E, dtype)

    def stages(t, y, f_start, h):
        K = jnp.zeros((7,) + y.shape, dtype).at[0].set(f_start)

        def stage(s, carry):
            K, code = carry
            k, c = f(t + nodes[s] * h, y + h * _combine(tableau[s], K))
            return K.at[s].set(k), jnp.maximum(code, c)

        K, codes = jax.lax.fori_loop(1, 7, stage, (K, jnp.zeros((), jnp.int32)))
        y_new = y + h * _combine(tableau[6], K)
        return K, y_new, h * _combine(error_weights, K), codes

    interpolant = jnp.asarray(_P, dtype)

    def dense(y, h, K, s):
        powers = jnp.stack([s, s ** 2, s ** 3, s ** 4])
        return y + h * _combine(jnp.sum(interpolant * powers, axis=1), K)

    def write_outputs(c: Carry, t_new, K):
        """Every requested time in (t, t_new] from the dense output, projected."""
        def cond(s):
            i, _ = s
            return (i < N) & (times[jnp.minimum(i, N - 1)] <= t_new)

        def body(s):
            i, states = s
            tau = times[i]
            y_tau, _ = project(tau, dense(c.y, c.h, K, (tau - c.t) / c.h))
            return i + 1, states.at[i].set(y_tau)

        return jax.lax.while_loop(cond, body, (c.i, c.states))

    def step(c: Carry):
        h = jnp.minimum(c.h, t_end - c.t)  # land on the last time
        c = c._replace(h=h)
        K, y_new, err, codes = stages(c.t, c.y, c.f, h)
        norm = jax.lax.stop_gradient(_error_norm(err, c.y, y_new, rtol, atol))
        fine = (codes == 0) & jnp.isfinite(norm)
        accept = fine & (norm <= 1.0)
        t_new = c.t + h
        y_proj, pcode = project(t_new, y_new)
        f_new, fcode = f(t_new, y_proj)
        landed_ok = (pcode == 0) & (fcode == 0) & jnp.all(jnp.isfinite(f_new))
        i, states = jax.lax.cond(accept & landed_ok, lambda: write_outputs(c, t_new, K),
                                 lambda: (c.i, c.states))
        factor = jnp.where(fine, jnp.clip(_SAFETY * jnp.where(norm > 0, norm, 1e-10) ** -0.2,
                                          _MIN_FACTOR, _MAX_FACTOR), _MIN_FACTOR)
        factor = jnp.where(accept, factor, jnp.minimum(factor, 1.0))
        h_next = jax.lax.stop_gradient(h * factor)
        took = accept & landed_ok
        # what stopped the run: a state that f or project refused (NONFINITE where they gave
        # no code), a step below the resolution of t (the code of the stages that failed on
        # the way down, if any), or max_steps
        failure = jnp.where(fine, c.failure, jnp.maximum(codes, c.failure))
        code = jnp.where(accept & ~landed_ok,
                         _or_nonfinite(jnp.maximum(pcode, fcode)), RUNNING)
        underflow = jnp.where(failure > _OK, failure, DynamicsStatus.STEP_SIZE_UNDERFLOW)
        code = jnp.where((code == RUNNING) & (h_next <= 10 * eps * jnp.abs(t_new)), underflow,
                         code)
        steps = c.steps + 1
        code = jnp.where((code == RUNNING) & (steps >= max_steps) & (i < N),
                         DynamicsStatus.MAX_STEPS, code)
        code = jnp.where(i >= N, _OK, code)
        return Carry(jnp.where(took, t_new, c.t),
                     jnp.where(took, y_proj, c.y), jnp.where(took, f_new, c.f), h_next, i, states,
                     code, failure, steps, c.rejected + (~accept).astype(jnp.int32))

    init = Carry(t0, y0, f0, h0, jnp.ones((), jnp.int32), states,
                 jnp.where(start_ok, jnp.where(N > 1, RUNNING, _OK),
                           _or_nonfinite(jnp.maximum(code0, fcode0))).astype(jnp.int32),
                 jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
    out = jax.lax.while_loop(lambda c: c.code == RUNNING, step, init)
    reached = jnp.arange(N) < jnp.where(start_ok, out.i, 0)
    return Outcome(jax.vmap(output)(times, out.states), reached, out.code, out.steps,
                   out.rejected)


def _or_nonfinite(code):
    """``code``, or NONFINITE where it says nothing went wrong (OK)."""
    return jnp.where(code > _OK, code, DynamicsStatus.NONFINITE).astype(jnp.int32)
