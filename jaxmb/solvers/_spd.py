"""Symmetric positive definite systems of one lane, and the saddle-point system of dynamics.

The dynamics solve, at every stage of every step, [M C_q^T; C_q 0] [x; lam] = [f; g] and, to
project a state onto the constraints, (C_q C_q^T) mu = r. For the sizes of a mechanism these
are written out entry by entry: a Cholesky factorisation needs no pivoting, so the unrolled
elimination is plain arithmetic on each lane's numbers (vectors over the lanes under ``vmap``)
with no selects, and XLA fuses it into a few loops. A LAPACK call costs about 2 us per 10 x 10
matrix on a CPU, several times the arithmetic.

The saddle system goes through the range space of an augmented mass matrix: with
``M_a = M + alpha C_q^T C_q`` (alpha > 0 scales C_q^T C_q to the size of M), the system is
equivalent to ``M_a x + C_q^T lam = f + alpha C_q^T g, C_q x = g``, and M_a is positive definite
exactly when M is positive definite on the tangent space {C_q v = 0} of a full-rank C_q (the
case where the saddle system is regular for a mass matrix, which is positive semidefinite).
Then ``S = C_q M_a^-1 C_q^T`` is positive definite, ``S lam = C_q M_a^-1 (f + alpha C_q^T g) -
g`` and ``x = M_a^-1 (f + alpha C_q^T g - C_q^T lam)``.

Both factorisations run on matrices scaled to a unit diagonal; a pivot at most k * eps (or not
positive) marks the system singular, the same test as the LU pivots of :func:`pivot_is_small`
(the pivots of an unpivoted LU of a positive definite matrix are those of its Cholesky
factorisation). Above ``UNROLL_MAX`` rows (``SADDLE_MAX`` rows and columns of the saddle)
the equilibrated LU of ``_dense`` takes over: the unrolled code, and its compile time, grow as
the cube of the size, and a simulation holds several copies of it (a slider-crank with masses,
n + m = 17, compiled 6 s longer unrolled than with LU).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._base import pivot_is_small
from ._dense import lu_solve

__all__ = ["AL_ITERATIONS", "SADDLE_MAX", "UNROLL_MAX", "augmented_lagrangian_solve",
           "saddle_solve", "spd_solve"]

UNROLL_MAX = 6  # spd_solve unrolled up to here, LU above: compile time grows as k^3
SADDLE_MAX = 12  # n + m of the unrolled saddle: above, compile time outgrows the gain


def _cholesky(A):
    """The lower factor L (lists) of a k x k list-of-scalars A with a unit diagonal, the
    reciprocals of its diagonal, and the smallest pivot (l_jj squared)."""
    k = len(A)
    L = [[None] * k for _ in range(k)]
    inv = [None] * k
    smallest = None
    for j in range(k):
        d = A[j][j]
        for p in range(j):
            d = d - L[j][p] * L[j][p]
        smallest = d if smallest is None else jnp.minimum(smallest, d)
        s = jnp.sqrt(jnp.where(d > 0, d, 1.0))
        L[j][j], inv[j] = s, 1.0 / s
        for i in range(j + 1, k):
            v = A[i][j]
            for p in range(j):
                v = v - L[i][p] * L[j][p]
            L[i][j] = v * inv[j]
    return L, inv, smallest


def _substitute(L, inv, b):
    """x with L L^T x = b, b a list of k scalars (or of k equal-shaped arrays: one
    right-hand side per entry of theirs)."""
    k = len(b)
    y = [None] * k
    for i in range(k):
        s = b[i]
        for j in range(i):
            s = s - L[i][j] * y[j]
        y[i] = s * inv[i]
    x = [None] * k
    for i in reversed(range(k)):
        s = y[i]
        for j in range(i + 1, k):
            s = s - L[j][i] * x[j]
        x[i] = s * inv[i]
    return x


def _unit_diagonal(A):
    """(A scaled symmetrically to a unit diagonal as lists, the scales, whether the diagonal is
    positive)."""
    diag = jnp.diagonal(A)
    positive = jnp.all(diag > 0)
    scale = jax.lax.rsqrt(jnp.where(diag > 0, diag, 1.0))
    As = A * scale[:, None] * scale[None, :]
    k = A.shape[0]
    return [[As[i, j] for j in range(k)] for i in range(k)], scale, positive


def spd_solve(A, b):
    """(x, singular) with A x = b for one lane's symmetric positive definite (k, k) A and (k,)
    b, by Cholesky factorisation after symmetric scaling to a unit diagonal; ``singular`` when
    A is not numerically positive definite (then x = 0). Differentiable."""
    k = A.shape[0]
    if not k:
        return b, jnp.zeros((), bool)
    if k > UNROLL_MAX:
        return lu_solve(A, b)
    As, scale, positive = _unit_diagonal(A)
    L, inv, smallest = _cholesky(As)
    singular = ~positive | pivot_is_small(jnp.maximum(smallest, 0.0), k)
    bs = b * scale
    x = jnp.stack(_substitute(L, inv, [bs[i] for i in range(k)])) * scale
    return jnp.where(singular, jnp.zeros_like(x), x), singular


def saddle_solve(M, J, f, g, unrolled: bool = True):
    """(x, lam, singular) with M x + J^T lam = f and J x = g, for one lane's (n, n) symmetric
    M (positive semidefinite, as a mass matrix is) and (m, n) J, by the range space of the
    augmented M (see the module's docstring). ``singular``: M is singular on the tangent space
    {J v = 0} or J has dependent rows (or M is far from semidefinite, so that the augmented M
    is not positive definite); then x = lam = 0. ``unrolled=False``, or n + m above
    SADDLE_MAX: LAPACK's LU of the whole saddle matrix instead (one library call; faster to
    compile, where the unrolled range-space solve is faster on many lanes at once), which
    tests M's semidefiniteness only by its diagonal (a negative entry: singular)."""
    n, m = M.shape[0], J.shape[0]
    if n + m > SADDLE_MAX or not unrolled:
        K = jnp.block([[M, J.T], [J, jnp.zeros((m, m), M.dtype)]])
        z, singular = lu_solve(K, jnp.concatenate([f, g]))
        singular = singular | jnp.any(jnp.diagonal(M) < 0)
        zero = jnp.zeros((), M.dtype)
        return jnp.where(singular, zero, z[:n]), jnp.where(singular, zero, z[n:]), singular
    if not m:
        x, singular = spd_solve(M, f)
        return x, jnp.zeros((0,), M.dtype), singular
    tiny = jnp.finfo(M.dtype).tiny
    JtJ = jnp.sum(J[:, :, None] * J[:, None, :], axis=0)
    alpha = jnp.abs(jnp.trace(M)) / jnp.maximum(jnp.sum(J * J), tiny)
    alpha = jnp.where(alpha > 0, alpha, 1.0)
    Ma = M + alpha * JtJ
    fa = f + alpha * jnp.sum(J * g[:, None], axis=0)
    Ms, scale, positive = _unit_diagonal(Ma)
    L, inv, small_m = _cholesky(Ms)
    Js = J * scale[None, :]
    # the n + 1 right-hand sides [Js^T, fa scaled] in one substitution, a row vector per row
    R = jnp.concatenate([Js.T, (fa * scale)[:, None]], axis=1)
    Y = jnp.stack(_substitute(L, inv, [R[i] for i in range(n)]))  # Ms^-1 R, (n, m + 1)
    S = jnp.sum(Js[:, :, None] * Y[None, :, :m], axis=1)
    r = jnp.sum(Js * Y[:, m], axis=1) - g
    Ss, s_scale, s_positive = _unit_diagonal(S)
    L2, inv2, small_s = _cholesky(Ss)
    rs = r * s_scale
    lam = jnp.stack(_substitute(L2, inv2, [rs[i] for i in range(m)])) * s_scale
    x = (Y[:, m] - jnp.sum(Y[:, :m] * lam[None, :], axis=1)) * scale
    singular = ~positive | ~s_positive | pivot_is_small(jnp.maximum(small_m, 0.0), n) | \
        pivot_is_small(jnp.maximum(small_s, 0.0), m)
    zero = jnp.zeros((), M.dtype)
    return jnp.where(singular, zero, x), jnp.where(singular, zero, lam), singular


AL_ITERATIONS = 10  # multiplier updates of augmented_lagrangian_solve (a fixed count: smooth)


def _al_penalty(dtype):
    """The penalty of :func:`augmented_lagrangian_solve` relative to the size of M over that of
    C_q^T C_q: eps^(-1/4) (8e3 in float64, 54 in float32), where each multiplier update gains
    about a factor of its size times the spread of the constraint directions' stiffness, and
    rounding (about the penalty times eps) stays far below the result's tolerance."""
    return float(jnp.finfo(dtype).eps) ** -0.25


def augmented_lagrangian_solve(M, J, f, g, iterations: int = AL_ITERATIONS):
    """(x, lam, singular, residual) with M x + J^T lam = f and J x = g where J may have
    dependent rows (redundant constraints) or be near a singular configuration, for one lane's
    (n, n) M (positive semidefinite) and (m, n) J.

    Augmented Lagrangian iterations (Bayo, Garcia de Jalon and Serna 1988): with the penalty
    ``alpha`` (:func:`_al_penalty` times trace(M) / |J|_F^2) and ``M_a = M + alpha J^T J``
    factored once by Cholesky, ``M_a x_k = f + alpha J^T g - J^T lam_k`` and
    ``lam_{k+1} = lam_k + alpha (J x_k - g)``. A fixed number of updates makes x and lam
    smooth functions of M, J, f, g, with no rank decision: constraint directions whose
    stiffness ``alpha sigma^2`` is far above M converge (x to the exact accelerations, lam to
    the minimum-norm multipliers), while directions of J's near-zero singular values, which
    rounding or a step off the constraints leaves in a redundant C_q, are not forced. ``singular``:
    M_a is not positive definite (M singular on the tangent space); then x = lam = 0.
    ``residual``: max|J x - g| at the end, for the caller's consistency test.
    """
    n, m = M.shape[0], J.shape[0]
    if not m:
        x, singular = spd_solve(M, f)
        return x, jnp.zeros((0,), M.dtype), singular, jnp.zeros((), M.dtype)
    tiny = jnp.finfo(M.dtype).tiny
    JtJ = jnp.sum(J[:, :, None] * J[:, None, :], axis=0)
    alpha = _al_penalty(M.dtype) * jnp.abs(jnp.trace(M)) / jnp.maximum(jnp.sum(J * J), tiny)
    alpha = jnp.where(alpha > 0, alpha, 1.0)
    Ma = M + alpha * JtJ
    diag = jnp.diagonal(Ma)
    positive = jnp.all(diag > 0)
    scale = jax.lax.rsqrt(jnp.where(diag > 0, diag, 1.0))
    L = jnp.linalg.cholesky(Ma * scale[:, None] * scale[None, :])
    pivots = jnp.diagonal(L)
    singular = ~positive | pivot_is_small(jnp.min(jnp.where(jnp.isfinite(pivots),
                                                            pivots, 0.0)) ** 2, n)
    L = jnp.where(singular, jnp.eye(n, dtype=M.dtype), L)

    def solve(b):
        return jax.scipy.linalg.cho_solve((L, True), b * scale) * scale

    fa = f + alpha * jnp.sum(J * g[:, None], axis=0)

    def update(_, carry):
        x, lam = carry
        lam = lam + alpha * (jnp.sum(J * x[None, :], axis=1) - g)
        return solve(fa - jnp.sum(J * lam[:, None], axis=0)), lam

    x, lam = jax.lax.fori_loop(0, iterations, update,
                               (solve(fa), jnp.zeros((m,), M.dtype)))
    violation = jnp.sum(J * x[None, :], axis=1) - g
    lam = lam + alpha * violation
    zero = jnp.zeros((), M.dtype)
    return (jnp.where(singular, zero, x), jnp.where(singular, zero, lam), singular,
            jnp.max(jnp.abs(violation)))
