"""Linear algebra of one Newton step, written for a single (m, n) Jacobian; batches by vmap.

Three ways to solve J dq = -r, chosen by shape (see ``choose_solver``):

``gauss``  unrolled Gaussian elimination with partial pivoting, for square n <= 4. No library
           call, so under vmap it fuses into plain vector arithmetic (measured 2-5x faster than
           LAPACK-backed LU for n = 2..3 on the CPU).
``lu``     LU with partial pivoting for larger square systems. A full Newton step factors the
           augmented matrix [J | -r] (one LAPACK getrf, which also carries out the forward
           substitution) and back-substitutes; chord steps keep ``lu_factor``'s factors and
           reuse them for several right-hand sides.
``lstsq``  SVD pseudo-inverse for non-square systems: least squares (m > n) or minimum norm
           (m < n).

Square systems are first scaled so that every row and then every column has unit max-norm;
the singularity test is then a plain pivot threshold ``n * eps`` that does not depend on the
units of the equations or the coordinates. A zero row or column is singular.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

GAUSS_MAX_N = 4


def choose_solver(m: int, n: int) -> str:
    if m != n:
        return "lstsq"
    return "gauss" if n <= GAUSS_MAX_N else "lu"


def _safe_reciprocal(x):
    nonzero = x > 0
    return jnp.where(nonzero, 1.0 / jnp.where(nonzero, x, 1.0), 0.0)


def row_norms(J):
    """(sum_j |J_ij|, max_j |J_ij|) of every row of J, in one pass over J (a variadic reduce).

    A non-finite entry makes both of its row's values non-finite, so they also tell whether J
    is finite without another pass.
    """
    a = jnp.abs(J)
    zero = jnp.zeros((), J.dtype)
    return jax.lax.reduce((a, a), (zero, zero),
                          lambda x, y: (x[0] + y[0], jnp.maximum(x[1], y[1])), (1,))


def equilibrate(J, row_max=None):
    """(J scaled to unit max-norm rows, then columns; the row scales; the column scales).

    ``row_max`` (max_j |J_ij|, from :func:`row_norms`) saves a pass when the caller has it.
    """
    if row_max is None:
        row_max = jnp.max(jnp.abs(J), axis=1)
    row = _safe_reciprocal(row_max)
    # |J_ij| row_i is |J_ij row_i| exactly (row_i >= 0): the same bits as scaling J first
    col = _safe_reciprocal(jnp.max(jnp.abs(J) * row[:, None], axis=0))
    return J * row[:, None] * col[None, :], row, col


class Factors(NamedTuple):
    """What a refresh keeps for later steps (arrays of one lane)."""

    lu: Any  # (n, n) LU of the equilibrated J; the equilibrated J itself for "gauss"
    piv: Any  # (n,) pivots (int32); unused for "gauss"
    row: Any  # (n,) row scaling
    col: Any  # (n,) column scaling
    singular: Any  # () bool


def _gauss_solve(A, b):
    """Solve A x = b (A square, small) by unrolled elimination with partial pivoting."""
    n = A.shape[0]
    eps = jnp.finfo(A.dtype).eps
    idx = jnp.arange(n)
    M = jnp.concatenate([A, b[:, None]], axis=1)
    small = jnp.zeros((), bool)
    pivots = []
    for k in range(n):
        col = jnp.where(idx >= k, jnp.abs(M[:, k]), -1.0)
        p = jnp.argmax(col)
        row_p = M[p]
        row_k = M[k]
        # swap rows k and p (a no-op when p == k)
        M = jnp.where((idx == k)[:, None], row_p[None, :],
                      jnp.where((idx == p)[:, None], row_k[None, :], M))
        piv = row_p[k]
        small = small | ~(jnp.abs(piv) > n * eps)
        piv = jnp.where(jnp.abs(piv) > 0, piv, 1.0)
        pivots.append(piv)  # row k is final from here on: piv is U[k, k], made nonzero
        factor = jnp.where(idx > k, M[:, k] / piv, 0.0)
        M = M - factor[:, None] * row_p[None, :]
    return back_substitute(M[:, :n], M[:, n], diag=pivots), small


def _prepare(J, row_max, finite):
    """Equilibrated J; where ``finite`` is False (a lane with a non-finite J) all zeros, so no
    NaN reaches the factorisation, which then reports the lane singular. The scales need no
    mask: the step of a singular lane is discarded whatever they hold."""
    Js, row, col = equilibrate(J, row_max)
    if finite is not None:
        Js = jnp.where(finite, Js, 0.0)
    return Js, row, col


def factor(J, solver: str, row_max=None, finite=None) -> Factors:
    """Prepare J for ``solve``: equilibrate, and factor unless the solver does it per solve.

    ``row_max`` and ``finite`` as for :func:`newton_step`.
    """
    n = J.shape[0]
    Js, row, col = _prepare(J, row_max, finite)
    if solver == "gauss":
        return Factors(Js, jnp.zeros((n,), jnp.int32), row, col, jnp.zeros((), bool))
    lu, piv = jax.scipy.linalg.lu_factor(Js)
    lu, singular = _guard_singular(lu)
    return Factors(lu, piv.astype(jnp.int32), row, col, singular)


def _guard_singular(U):
    """(U, singular) for packed LU factors U: singular when a pivot of U (equilibrated) is at
    most n * eps, and then U replaced by the identity, so that solving with it puts no inf or
    NaN in this lane or any other (the caller discards the step of a singular lane)."""
    n = U.shape[0]
    eps = jnp.finfo(U.dtype).eps
    singular = ~(jnp.min(jnp.abs(jnp.diagonal(U))) > n * eps)
    return jnp.where(singular, jnp.eye(*U.shape, dtype=U.dtype), U), singular


_UNROLL_MAX_N = 16  # back substitution unrolled up to here, a fori_loop above (compile time)


def back_substitute(U, y, diag=None):
    """x with triu(U) x = y, for one upper-triangular (n, n) U with a nonzero diagonal.

    Entries of U below the diagonal are ignored (they may hold L, as LAPACK packs it).
    ``diag`` (a sequence of n scalars, n <= _UNROLL_MAX_N) replaces U's diagonal when given.
    """
    n = y.shape[0]
    if n <= _UNROLL_MAX_N:
        x = [None] * n
        for k in reversed(range(n)):
            s = y[k]
            for j in range(k + 1, n):
                s = s - U[k, j] * x[j]
            x[k] = s / (U[k, k] if diag is None else diag[k])
        return jnp.stack(x) if n else y
    if diag is not None:
        raise ValueError(f"back_substitute: diag is for n <= {_UNROLL_MAX_N}, got n = {n}")

    def body(i, x):
        k = n - 1 - i
        # x[j] is still zero for j <= k, so the full row dot product only sees the U part
        return x.at[k].set((y[k] - jnp.dot(U[k], x)) / U[k, k])

    return jax.lax.fori_loop(0, n, body, jnp.zeros_like(y))


def _lu_augmented(A, b):
    """Solve square A x = b by one LU of [A | b] and back substitution: (x, singular)."""
    n = A.shape[0]
    # For the n x (n + 1) matrix, getrf pivots on the first n columns only and carries b
    # along: the last column of the packed factors is L^-1 P b.
    lu = jax.lax.linalg.lu(jnp.concatenate([A, b[:, None]], axis=1))[0]
    U, singular = _guard_singular(lu[:, :n])
    return back_substitute(U, lu[:, n]), singular  # the caller zeroes a singular lane's step


def newton_step(J, r, solver: str, row_max=None, finite=None):
    """dq with J dq = -r for one square J, from scratch ("gauss" or "lu"); zero if singular.

    ``row_max``: J's row max-norms, if the caller has them (:func:`row_norms`). ``finite``:
    whether J is finite; if given, a non-finite J is replaced by zeros here (and reported
    singular), so the caller need not mask J in a pass of its own.
    """
    Js, row, col = _prepare(J, row_max, finite)
    b = -r * row
    if solver == "gauss":
        y, singular = _gauss_solve(Js, b)
    elif solver == "lu":
        y, singular = _lu_augmented(Js, b)
    else:
        raise ValueError(f"newton_step: unknown square solver {solver!r}")
    dq = y * col
    return jnp.where(singular, jnp.zeros_like(dq), dq), singular


def solve(fac: Factors, r, solver: str):
    """dq with J dq = -r from the factors; zero (and ``singular``) when J is singular."""
    if solver == "gauss":
        y, singular = _gauss_solve(fac.lu, -r * fac.row)
        singular = singular | fac.singular
    else:
        y = jax.scipy.linalg.lu_solve((fac.lu, fac.piv), -r * fac.row)
        singular = fac.singular
    dq = y * fac.col
    return jnp.where(singular, jnp.zeros_like(dq), dq), singular


def svd(J):
    """Thin SVD of one Jacobian, (U, s, Vt)."""
    return jnp.linalg.svd(J, full_matrices=False)


def svd_lanes(J):
    """Thin SVDs of a stack of Jacobians, one LAPACK call per matrix (``lax.map``).

    Not one batched call: on the CPU, jaxlib spreads a batched SVD over the intra-op thread
    pool, and with several host devices running at once (``--xla_force_host_platform_device_
    count``) those pool tasks starve each other and the computation deadlocks (jax 0.10.2).
    One matrix per call never enters the pool. It also keeps the arithmetic of a lane the same
    whatever the chunk shape or device count.
    """
    return jax.lax.map(svd, J)


def lstsq_step(J, usv, r, tol):
    """Least-squares / minimum-norm step -pinv(J) r from the SVD ``usv`` of J.

    For m > n this is a Gauss-Newton step, for m < n the minimum-norm step; singular values
    below ``max(m, n) * eps * s_max`` are dropped. The Jacobian counts as singular only when it
    is rank deficient *and* the linearised equations J dq = -r cannot be met (the step leaves a
    residual above ``tol``).
    """
    m, n = J.shape
    eps = jnp.finfo(J.dtype).eps
    U, s, Vt = usv
    keep = s > max(m, n) * eps * s[0]
    s_inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
    # Products as broadcast-and-sum rather than dot: XLA:CPU may pick another dot kernel (and
    # summation order) for another program shape, this keeps a lane's bits the same.
    dq = -jnp.sum(Vt * (s_inv * jnp.sum(U * r[:, None], axis=0))[:, None], axis=0)
    rank_deficient = jnp.sum(keep) < min(m, n)
    lin_res = jnp.max(jnp.abs(jnp.sum(J * dq[None, :], axis=1) + r))
    singular = rank_deficient & ~(lin_res <= tol)
    return jnp.where(singular, jnp.zeros_like(dq), dq), singular
