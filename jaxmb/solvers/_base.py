"""The step-solver interface and the numerics every solver shares.

A step solver solves the linear systems of Newton's method, C_q x = b, for a chunk of lanes (a
chunk of guesses advanced together; a single solve is a chunk of one). It is built once from
what is static (the shapes (m, n), the structural pattern of C_q, how C_q is differentiated) and
is hashable, so it is a static argument of the compiled kernels. It does two things:

``linearize(f, q)``
    forms C_q at every lane of ``q`` (B, n) in the form this solver reads (a dense matrix per
    lane, or C_q's entries on its pattern from compressed jvps), with the two numbers the
    kernel needs of it: ``scale`` = ||C_q||_inf and whether C_q is ``finite``.
``solve(lin, rhs, tol)``
    returns x (B, n) with C_q x = rhs (B, m) and a ``singular`` flag per lane; x is zero where
    singular.

What "singular" means is the same for every solver: rows, then columns, of C_q are scaled to
unit max-norm (so the test does not depend on the units of equations or coordinates) and a
pivot of the scaled matrix at most ``n * eps`` is singular, as is any lane whose C_q is not
finite or whose row sums overflow. The functions below implement those shared pieces.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Linearization", "StepSolver", "eliminate", "gauss", "max_and_finite",
           "pivot_is_small", "reciprocal",
           "row_norms"]


class Linearization(NamedTuple):
    """C_q of a chunk of lanes as a solver reads it.

    Attributes:
      data: the solver's own form of C_q (and whatever of it the solve reuses).
      scale: (B,) ||C_q||_inf, the largest row sum of |C_q|; non-finite where C_q is.
      finite: (B,) bool, C_q is finite and its row sums do not overflow.
    """

    data: Any
    scale: Any
    finite: Any


class StepSolver(abc.ABC):
    """One way of solving C_q x = b for a chunk of lanes; see the module docstring.

    Subclasses are frozen dataclasses of static fields. ``name`` is the ``linear_solver=``
    string that asks for it.
    """

    name: ClassVar[str]
    m: int
    n: int
    # whether its steps call a library (LAPACK) rather than XLA's own code: the host scheduler
    # then runs one chunk at a time (see jaxmb/newton/_scheduler.py)
    calls_lapack: ClassVar[bool] = False

    @abc.abstractmethod
    def linearize(self, f, q) -> Linearization:
        """C_q of ``f`` (one lane's q (n,) -> C (m,)) at every row of ``q`` (B, n)."""

    def value_and_linearize(self, f, q):
        """(C (B, m), :meth:`linearize`'s Linearization) at every row of ``q`` (B, n). This
        default evaluates C on its own; the pattern solvers take it from their jvps (vjps)."""
        return jax.vmap(f)(q), self.linearize(f, q)

    @abc.abstractmethod
    def solve(self, lin: Linearization, rhs, tol=None):
        """(x, singular): x (B, n) with C_q x = rhs (B, m), zero where singular (B,).

        ``tol`` (B,), when given, is the residual tolerance of the solve; only solvers for
        non-square systems use it (a rank-deficient C_q is singular only when the linear
        equations cannot be met to it).
        """

    @abc.abstractmethod
    def lane_words(self) -> tuple[int, int]:
        """(words a lane keeps near the caches per pass, words it needs at most): what the
        scheduler sizes chunks by."""

    def sharded(self, platform: str) -> StepSolver:
        """The solver to use inside ``shard_map`` on devices of ``platform``: itself, unless
        it must call LAPACK one matrix at a time there."""
        return self

    def __repr__(self):
        return f"{type(self).__name__}(m={self.m}, n={self.n})"


def reciprocal(x):
    """1 / x where x > 0, else 0: the scale of an all-zero row or column is 0, which keeps it
    zero (and the matrix singular) instead of making it infinite."""
    nonzero = x > 0
    return jnp.where(nonzero, 1.0 / jnp.where(nonzero, x, 1.0), 0.0)


def row_norms(A, axis=-1):
    """(sum |A|, max |A|) along ``axis``, in one pass (a variadic reduce), as constants for
    differentiation (equilibration by them changes no solution, so no derivative is lost).

    A non-finite entry makes both of its row's values non-finite, so they also tell whether the
    matrix is finite without another pass; a row sum past the largest float is infinite.
    """
    a = jax.lax.stop_gradient(jnp.abs(A))  # norms and scales carry no derivative
    zero = jnp.zeros((), A.dtype)
    return jax.lax.reduce((a, a), (zero, zero),
                          lambda x, y: (x[0] + y[0], jnp.maximum(x[1], y[1])),
                          (axis % A.ndim,))


def max_and_finite(a, axis):
    """(max a, whether every a is finite) along ``axis`` (an int or a tuple), in one pass (a
    variadic reduce), for ``a >= 0`` (|C|, row sums of |C_q|): a NaN makes the maximum NaN. Over
    no entries, (0, True)."""
    axes = tuple(x % a.ndim for x in (axis if isinstance(axis, tuple) else (axis,)))
    a = jax.lax.stop_gradient(a)  # a decision and a norm: no derivative
    return jax.lax.reduce((a, jnp.isfinite(a)), (jnp.zeros((), a.dtype), jnp.ones((), bool)),
                          lambda x, y: (jnp.maximum(x[0], y[0]), x[1] & y[1]), axes)


def pivot_is_small(pivot, n):
    """The shared singularity test: a pivot of the equilibrated matrix at most n * eps (a NaN
    pivot counts as small)."""
    return ~(jnp.abs(pivot) > n * jnp.finfo(pivot.dtype).eps)


UNROLL_MAX_K = 4  # up to here the list form below; above, gauss on arrays (see eliminate)


def eliminate(A, b, n):
    """Solve the k x k system A x = b by elimination with partial pivoting: (x, whether a
    pivot was small for an n x n system).

    ``A`` (k lists of k) and ``b`` (k) hold vectors over the lanes, (B,) each. Up to
    ``UNROLL_MAX_K`` the elimination is written out entry by entry, row swaps by selects; above,
    the block goes lanes-first through :func:`gauss`: the selects of a longer unrolled
    elimination form one elementwise expression that XLA fuses and recomputes per output,
    exponentially in k (7 x 7 took 1.3 ms per lane).
    """
    k = len(b)
    if k > UNROLL_MAX_K:
        M = jnp.moveaxis(jnp.stack([jnp.stack(row) for row in A]), -1, 0)  # (B, k, k)
        x, small = jax.vmap(lambda a, v: gauss(a, v, n))(M, jnp.stack(b, axis=-1))
        return list(x.T), small
    M = [list(A[i]) + [b[i]] for i in range(k)]
    small = jnp.zeros(jnp.shape(b[0]), bool)
    inverse = [None] * k
    for c in range(k):
        for i in range(c + 1, k):  # bring the largest |M[i][c]|, i >= c, to row c
            swap = jnp.abs(M[i][c]) > jnp.abs(M[c][c])
            for j in range(c, k + 1):
                upper, lower = M[c][j], M[i][j]
                M[c][j], M[i][j] = jnp.where(swap, lower, upper), jnp.where(swap, upper, lower)
        piv = M[c][c]
        small = small | pivot_is_small(piv, n)
        inverse[c] = 1.0 / jnp.where(piv != 0, piv, 1.0)
        for i in range(c + 1, k):
            factor = M[i][c] * inverse[c]
            for j in range(c + 1, k + 1):
                M[i][j] = M[i][j] - factor * M[c][j]
    x = [None] * k
    for c in reversed(range(k)):
        s = M[c][k]
        for j in range(c + 1, k):
            s = s - M[c][j] * x[j]
        x[c] = s * inverse[c]
    return x, small


def gauss(A, b, n):
    """Solve one lane's small square A x = b (arrays (k, k) and (k,)) by elimination with
    partial pivoting, unrolled over the columns: (x, whether a pivot was small for an n x n
    system). Meant for ``vmap``: the pivot is found by argmax and its row read by index, which
    keeps XLA from fusing the steps into one expression."""
    k = A.shape[0]
    idx = jnp.arange(k)
    M = jnp.concatenate([A, b[:, None]], axis=1)
    small = jnp.zeros((), bool)
    pivots = []
    for c in range(k):
        p = jnp.argmax(jnp.where(idx >= c, jnp.abs(M[:, c]), -1.0))
        row_p, row_c = M[p], M[c]
        M = jnp.where((idx == c)[:, None], row_p[None, :],
                      jnp.where((idx == p)[:, None], row_c[None, :], M))
        piv = row_p[c]
        small = small | pivot_is_small(piv, n)
        piv = jnp.where(piv != 0, piv, 1.0)
        pivots.append(piv)
        M = M - jnp.where(idx > c, M[:, c] / piv, 0.0)[:, None] * row_p[None, :]
    x = [None] * k
    for c in reversed(range(k)):
        s = M[c, k]
        for j in range(c + 1, k):
            s = s - M[c, j] * x[j]
        x[c] = s / pivots[c]
    return jnp.stack(x) if k else b, small
