"""Dense elimination with partial pivoting, for square systems without a structure that pays.

C_q comes per lane from ``jax.jacfwd`` or ``jax.jacrev`` (as the constraints ask). For n <= 4 a
step is unrolled elimination on each lane's matrix (no library call, so under ``vmap`` it is
plain vector arithmetic); above, one LAPACK getrf factors the equilibrated augmented matrix
[C_q | b], which carries out the forward substitution on b as well, and a back substitution
follows.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..constraints import jacobian_of
from ._base import (
    Linearization,
    StepSolver,
    gauss,
    max_and_finite,
    pivot_is_small,
    reciprocal,
    row_norms,
)

__all__ = ["LU", "DenseLU", "DenseSolver", "SmallDense", "dense_lane_words",
           "dense_linearization", "equilibrate", "lu_apply", "lu_factor", "lu_solve", "rcond"]


def dense_lane_words(m, n):
    """Words of a dense lane's working set: C_q, its factors and the jvp temporaries."""
    return 3 * m * n + n * n + 10 * n + 4 * m + 16


def dense_linearization(f, q, mode):
    """C_q of every lane, (B, m, n), with its norms: a :class:`Linearization` whose data is
    (C_q, row max-norms)."""
    return _linearization(jax.vmap(lambda q_: jacobian_of(f, q_, mode))(q))


def _linearization(J):
    B, m, _ = J.shape
    if not J.size:
        zero = jnp.zeros((B,), J.dtype)
        return Linearization((J, jnp.zeros((B, m), J.dtype)), zero, jnp.ones((B,), bool))
    row_sum, row_max = row_norms(J)
    return Linearization((J, row_max), *max_and_finite(row_sum, 1))


def equilibrate(J, row_max=None):
    """(J with rows, then columns, scaled to unit max-norm; the row scales; the column
    scales), for one lane's (m, n) J. ``row_max`` saves a pass when the caller has it."""
    if row_max is None:
        row_max = jnp.max(jnp.abs(J), axis=1)
    row = reciprocal(row_max)
    # |J_ij| row_i is |J_ij row_i| exactly (row_i >= 0): the same bits as scaling J first
    col = reciprocal(jnp.max(jnp.abs(J) * row[:, None], axis=0))
    return J * row[:, None] * col[None, :], row, col


_UNROLL_MAX_N = 16  # back substitution unrolled up to here, a fori_loop above (compile time)


def _back_substitute(U, y):
    """x with triu(U) x = y for one (n, n) U with a nonzero diagonal; entries of U below the
    diagonal are ignored (they hold L, as LAPACK packs it)."""
    n = y.shape[0]
    if n <= _UNROLL_MAX_N:
        x = [None] * n
        for k in reversed(range(n)):
            s = y[k]
            for j in range(k + 1, n):
                s = s - U[k, j] * x[j]
            x[k] = s / U[k, k]
        return jnp.stack(x) if n else y

    def body(i, x):
        k = n - 1 - i
        # x[j] is still zero for j <= k, so the full row dot product only sees the U part
        return x.at[k].set((y[k] - jnp.dot(U[k], x)) / U[k, k])

    return jax.lax.fori_loop(0, n, body, jnp.zeros_like(y))


def _augmented_step(J, b, row_max, finite):
    """x with J x = b for one square lane, and whether J is singular (then x = 0)."""
    n = J.shape[0]
    Js, row, col = equilibrate(J, row_max)
    Js = jnp.where(finite, Js, 0.0)  # a non-finite lane factors zeros: singular, no NaN
    # getrf of the n x (n + 1) matrix pivots on the first n columns only and carries b
    # along: the last column of the packed factors is L^-1 P b
    lu = jax.lax.linalg.lu(jnp.concatenate([Js, (b * row)[:, None]], axis=1))[0]
    U = lu[:, :n]
    singular = pivot_is_small(jnp.min(jnp.abs(jnp.diagonal(U))), n)
    U = jnp.where(singular, jnp.eye(n, dtype=U.dtype), U)  # keeps inf and NaN out of x
    x = _back_substitute(U, lu[:, n]) * col
    return jnp.where(singular, jnp.zeros_like(x), x), singular


class LU(NamedTuple):
    """The LU factors of one equilibrated square matrix (:func:`lu_factor`)."""

    lu: Any
    piv: Any
    row: Any
    col: Any
    singular: Any


def lu_factor(J) -> LU:
    """LU of one square J after equilibration, with the shared singularity test; a singular
    J keeps the identity as its factors, so solving with them puts no inf or NaN anywhere."""
    n = J.shape[0]
    Js, row, col = equilibrate(J)
    lu, piv = jax.scipy.linalg.lu_factor(Js)
    singular = pivot_is_small(jnp.min(jnp.abs(jnp.diagonal(lu))), n) if n else \
        jnp.zeros((), bool)
    return LU(jnp.where(singular, jnp.eye(n, dtype=lu.dtype), lu), piv, row, col, singular)


def lu_apply(f: LU, b):
    """x with J x = b from :func:`lu_factor`'s factors of J; zero when J is singular. Linear
    in b through triangular solves, so it can be differentiated and transposed (the
    implicit-function rule and the velocity equations use it)."""
    x = jax.scipy.linalg.lu_solve((f.lu, f.piv), b * f.row) * f.col
    return jnp.where(f.singular, jnp.zeros_like(x), x)


def lu_solve(J, b):
    """(x, singular) with J x = b for one square J: :func:`lu_factor` and :func:`lu_apply`."""
    f = lu_factor(J)
    return lu_apply(f, b), f.singular


def rcond(J):
    """Reciprocal condition number of one J after row and column equilibration.

    It is ``sigma_min / sigma_max`` of the scaled matrix (``sigma_min`` the ``min(m, n)``-th
    singular value), so it does not depend on the units of equations or coordinates: 0 for a
    zero row or column, and small near a lock (a toggle, dead-centre or change point). A
    diagnostic only: no gradient flows through it.
    """
    Js, _, _ = equilibrate(jax.lax.stop_gradient(J))
    s = jnp.linalg.svd(Js, compute_uv=False)
    return jnp.where(s[0] > 0, s[-1] / jnp.where(s[0] > 0, s[0], 1.0), 0.0)


class DenseSolver(StepSolver):
    """Base of the solvers that read a dense C_q per lane, formed as ``mode`` says ("fwd",
    "rev" or "auto": see :func:`jaxmb.constraints.jacobian_of`)."""

    mode: str

    def linearize(self, f, q):
        return dense_linearization(f, q, self.mode)

    def lane_words(self):
        words = dense_lane_words(self.m, self.n)
        return words, words


@dataclasses.dataclass(frozen=True, repr=False)
class DenseLU(DenseSolver):
    """Dense LU steps (``linear_solver="lu"``).

    ``per_matrix``: one LAPACK call per lane
    (``lax.map``) instead of one batched call; on CPU devices under ``shard_map`` a batched
    call spreads over the thread pool that all host devices share, and their calls can starve
    each other into a deadlock (jaxlib 0.10).
    """

    name = "lu"
    calls_lapack = True
    m: int
    n: int
    mode: str = "fwd"
    per_matrix: bool = False

    def sharded(self, platform):
        return dataclasses.replace(self, per_matrix=True) if platform == "cpu" else self

    def solve(self, lin, rhs, tol=None):
        J, row_max = lin.data
        args = (J, rhs, row_max, lin.finite)
        if self.per_matrix:
            return jax.lax.map(lambda a: _augmented_step(*a), args)
        return jax.vmap(_augmented_step)(*args)


def _unrolled_step(J, b, row_max, finite):
    """x with J x = b for one small square lane by unrolled elimination, and whether J is
    singular (then x = 0)."""
    Js, row, col = equilibrate(J, row_max)
    Js = jnp.where(finite, Js, 0.0)
    x, singular = gauss(Js, b * row, J.shape[0])
    x = x * col
    return jnp.where(singular, jnp.zeros_like(x), x), singular


@dataclasses.dataclass(frozen=True, repr=False)
class SmallDense(DenseSolver):
    """Unrolled elimination for square n <= 4 (``linear_solver="gauss"``)."""

    name = "gauss"
    MAX_N = 4
    m: int
    n: int
    mode: str = "fwd"

    def solve(self, lin, rhs, tol=None):
        J, row_max = lin.data
        return jax.vmap(_unrolled_step)(J, rhs, row_max, lin.finite)
