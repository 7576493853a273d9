"""Levenberg-Marquardt passes of the kernel: the globalised method for poor guesses.

A pass of a lane at q solves the damped Gauss-Newton system

    (J^T J + lambda d^2 I) dq = -J^T C,      J = C_q(q),

for the step, with d the root-mean-square column norm of J (its running maximum over the
lane's passes), so lambda does not depend on the overall units of C and q. MINPACK's
``lmder`` damps each column by its own norm instead, which makes the method independent of
each coordinate's units; from uniform random guesses it converged less often (Andrews'
squeezer: 68 % against 76 %; level on the four-bar and the spatial slider-crank). The step is
taken when the actual decrease of |C|^2 is at least 1e-4 of the decrease the linear model
predicts; lambda then shrinks by max(1/3, 1 - (2 rho - 1)^3) with rho the ratio of the two,
and grows by nu (doubling each time) on a rejection (Nielsen's update, as in Madsen, Nielsen
and Tingleff's notes). Large lambda gives short steps along the gradient of |C|^2, small
lambda Newton's step.

A lane whose gradient of |C|^2 vanishes while C does not (every column of J at most ``gtol`` in
cosine from C) sits at a local minimum that is not a root, and stops with
``Status.LOCAL_MINIMUM``; so does one whose damping has grown past any step that rounding lets
decrease |C|. Such a stop is a minimum only where |C|^2 curves upward in every direction (its
Hessian, J^T J + sum_i C_i grad^2 C_i, positive semidefinite). At a maximum or a saddle of |C|
with J singular (with m <= n equations the gradient J^T C can vanish off a root only so) the
lane stops with ``Status.SINGULAR_JACOBIAN``; one where J has full column rank (m > n) is no
stop at all and the lane goes on (to MAX_STEPS if it stays there).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..constraints import jacobian_of
from ..solvers import dense_linearization
from ..solvers._base import gauss
from ._types import RUNNING, Status, first_true

__all__ = ["LAMBDA_0", "LM", "UNROLL_MAX_N", "lm_pass"]

LAMBDA_0 = 1e-2  # initial damping, relative to d^2 (1e-3 and 0.1 converged a little less)
_ACCEPT = 1e-4  # smallest ratio of actual to predicted decrease that takes a step
# a local minimum that is not a root: C within this cosine of orthogonal to every column of J,
# and a step that changed |C|^2 (and was predicted to) by at most STALL_DECREASE relative
LOCAL_COSINE = 1e-2
STALL_DECREASE = 1e-4
UNROLL_MAX_N = 8  # the damped system is eliminated unrolled up to here, by LAPACK above


class LM(NamedTuple):
    """Per-lane carry of Levenberg-Marquardt passes: the damping ``lam``, its growth factor
    ``nu``, and the scale ``d`` of the damping (the running maximum of J's root-mean-square
    column norm)."""

    lam: Any
    nu: Any
    d: Any


def init_lm(q0s, xp):
    """The carry for lanes starting at ``q0s`` (``xp``: numpy for the host, or jax.numpy)."""
    B = q0s.shape[0]
    dt = q0s.dtype
    return LM(xp.full((B,), LAMBDA_0, dt), xp.full((B,), 2.0, dt), xp.zeros((B,), dt))


def _spd_solve(A, b):
    """x with A x = b for one symmetric positive definite A (the damped normal matrix)."""
    n = A.shape[0]
    if n <= UNROLL_MAX_N:
        return gauss(A, b, n)[0]
    return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(A), b)


def _positive_definite(A):
    """Whether one lane's symmetric A is positive definite: its Cholesky factorisation, by
    LAPACK above ``UNROLL_MAX_N`` and unrolled below (no pivoting: a pivot <= 0 says no)."""
    n = A.shape[0]
    if n > UNROLL_MAX_N:
        return jnp.all(jnp.isfinite(jnp.linalg.cholesky(A)))
    idx = jnp.arange(n)
    ok = jnp.ones((), bool)
    for c in range(n):
        piv = A[c, c]
        ok = ok & (piv > 0)
        piv = jnp.where(piv > 0, piv, 1.0)
        below = jnp.where(idx > c, A[:, c], 0.0)
        A = A - below[:, None] * below[None, :] / piv
    return ok


def _definite_within(A, sign):
    """Whether one lane's symmetric A shifted by ``sign`` sqrt(eps) times its largest entry is
    positive definite: ``sign = 1`` tests semidefinite to within rounding, ``-1`` definite by
    a margin."""
    n = A.shape[0]
    scale = jnp.max(jnp.abs(A)) if n else jnp.zeros((), A.dtype)
    tau = jnp.sqrt(jnp.finfo(A.dtype).eps) * jnp.where(scale > 0, scale, 1.0)
    return _positive_definite(A + sign * tau * jnp.eye(n, dtype=A.dtype))


def _stationary_kind(f, mode, q):
    """(minimum, singular) at one lane's stationary point q of |C|^2: whether its Hessian there
    is positive semidefinite (a valley of minima, as the least-squares points of inconsistent
    linear equations, counts), and whether J is singular (rank below min(m, n))."""
    def gradient(x):  # J^T C, and J (at q, the aux), each Jacobian taken as C_q is
        J = jacobian_of(f, x, mode)
        return J.T @ f(x), J

    H, J = jacobian_of(gradient, q, mode, has_aux=True)
    minimum = _definite_within(0.5 * (H + H.T), 1.0) | ~jnp.all(jnp.isfinite(H))
    m, n = J.shape
    if m <= n:  # J^T C = 0 with C != 0: the rows of J are dependent
        return minimum, jnp.ones((), bool)
    # full column rank: J^T J positive definite, not merely semidefinite
    return minimum, ~_definite_within(J.T @ J, -1.0)


def _lm_lane(f, max_iter, gtol, q, k, status, residual_norm, step_norm, ext: LM, r, rnorm,
             r_finite, J, tol, j_finite):
    """One Levenberg-Marquardt pass of one lane: the new (q, k, status, residual_norm,
    step_norm, carry) and C at the lane's (possibly new) q, its max-norm and finiteness."""
    dt = q.dtype
    n = q.shape[0]
    eps = jnp.finfo(dt).eps
    converged = r_finite & (rnorm <= tol)
    out_of_iters = k >= max_iter
    J = jnp.where(j_finite, J, 0.0)
    colnorm = jnp.sqrt(jnp.sum(J * J, axis=0))
    d = jnp.maximum(ext.d, jnp.sqrt(jnp.mean(colnorm * colnorm)))
    d = jnp.where(d > 0, d, 1.0)
    g = J.T @ r  # half the gradient of |C|^2
    rnorm2 = jnp.sqrt(jnp.sum(r * r))
    cosine = jnp.max(jnp.where(colnorm > 0, jnp.abs(g) / jnp.where(colnorm > 0, colnorm, 1.0),
                               0.0)) / jnp.where(rnorm2 > 0, rnorm2, 1.0)
    stationary = cosine <= gtol
    flat = cosine <= LOCAL_COSINE
    Js = J / d
    A = Js.T @ Js + ext.lam * jnp.eye(n, dtype=dt)
    step = _spd_solve(A, -(Js.T @ r)) / d
    q_try = q + step
    r_try = f(q_try)
    try_finite = jnp.all(jnp.isfinite(r_try)) & jnp.all(jnp.isfinite(q_try))
    F = jnp.sum(r * r)
    F_try = jnp.where(try_finite, jnp.sum(r_try * r_try), jnp.inf)
    model = r + J @ step
    predicted = F - jnp.sum(model * model)
    rho = jnp.where(predicted > 0, (F - F_try) / jnp.where(predicted > 0, predicted, 1.0), -1.0)
    wants_step = r_finite & ~converged & ~out_of_iters & j_finite & ~stationary
    accept = wants_step & try_finite & (rho >= _ACCEPT)
    lam = jnp.where(accept, ext.lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3),
                    ext.lam * ext.nu)
    nu = jnp.where(accept, 2.0, 2.0 * ext.nu)
    # damping beyond 1 / eps shrinks the step below the rounding of q: no decrease is left
    stuck = wants_step & ~accept & (lam > 1.0 / eps)
    # near a root a step takes a good share of |C|^2 away; at a minimum that is not a root,
    # where C is orthogonal to the columns of J, neither the step nor its model take any
    stuck = stuck | (accept & flat & (F - F_try <= STALL_DECREASE * F)
                     & (predicted <= STALL_DECREASE * F))
    rnorm_try = jnp.max(jnp.abs(r_try)) if r_try.size else jnp.zeros((), dt)
    conv_new = accept & (rnorm_try <= tol)
    status = first_true(
        [~r_finite, converged, out_of_iters, ~j_finite, stationary, conv_new, stuck],
        [Status.NONFINITE, Status.CONVERGED, Status.MAX_STEPS, Status.NONFINITE,
         Status.LOCAL_MINIMUM, Status.CONVERGED, Status.LOCAL_MINIMUM],
        jnp.int32(RUNNING))
    ext = ext._replace(lam=jnp.where(wants_step, lam, ext.lam),
                       nu=jnp.where(wants_step, nu, ext.nu), d=d)
    return (jnp.where(accept, q_try, q), k + wants_step.astype(jnp.int32), status,
            jnp.where(accept, rnorm_try, jnp.where(r_finite, rnorm, residual_norm)),
            jnp.where(accept, jnp.max(jnp.abs(step)), step_norm), ext,
            jnp.where(accept, r_try, r), jnp.where(accept, rnorm_try, rnorm),
            accept | r_finite)


def lm_pass(f, mode, opts, st, r, rnorm, r_finite, tolerance):
    """A Levenberg-Marquardt pass of every lane of ``st``: the new state and C at the lanes'
    q, its max-norms and finiteness (lanes not in LM passes come back as they were)."""
    lin = dense_linearization(f, st.q, mode)
    J, _ = lin.data
    tol = jax.vmap(tolerance)(lin.scale, st.q)
    gtol = jnp.asarray(100.0 * jnp.finfo(st.q.dtype).eps, st.q.dtype)
    lanes = (lambda fn: (lambda *a: jax.lax.map(lambda x: fn(*x), a))) if opts.per_matrix \
        else jax.vmap

    def lane(q, k, status, residual_norm, step_norm, ext, r_, rnorm_, r_finite_, J_, tol_,
             j_finite_):
        return _lm_lane(f, opts.max_iter, gtol, q, k, status, residual_norm, step_norm, ext,
                        r_, rnorm_, r_finite_, J_, tol_, j_finite_)

    q, k, status, residual_norm, step_norm, ext, r2, rn2, rf2 = lanes(lane)(
        st.q, st.k, st.status, st.residual_norm, st.step_norm, st.extra, r, rnorm, r_finite,
        J, tol, lin.finite)
    # a lane that has just stopped for a vanishing gradient: a minimum, or a maximum or saddle
    # of |C| (checked only when some lane stopped so, since it costs a Hessian per lane)
    fresh = (status == Status.LOCAL_MINIMUM) & (st.status == RUNNING)

    def reclassify():
        minimum, singular = lanes(lambda q_: _stationary_kind(f, mode, q_))(q)
        not_minimum = fresh & ~minimum
        # a lane that goes on counts the pass, so that it ends at max_steps
        on = not_minimum & ~singular
        return (jnp.where(not_minimum, jnp.where(singular, jnp.int32(Status.SINGULAR_JACOBIAN),
                                                 jnp.int32(RUNNING)), status),
                k + on.astype(k.dtype))

    status, k = jax.lax.cond(jnp.any(fresh), reclassify, lambda: (status, k))
    new = st._replace(q=q, q_prev=jnp.where((q != st.q).any(axis=1, keepdims=True), st.q,
                                            st.q_prev),
                      k=k, status=status, residual_norm=residual_norm, step_norm=step_norm,
                      extra=ext)
    return new, r2, rn2, rf2
