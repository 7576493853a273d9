"""Least squares and minimum norm, for non-square systems: through the SVD, or the normal
equations.

m > n (redundant constraints): the least-squares (Gauss-Newton) solution; m < n (fewer
equations than coordinates): the minimum-norm one. Singular values below
``max(m, n) * eps * s_max`` are dropped. The SVDs run one matrix per LAPACK call (``lax.map``):
a batched call on the CPU spreads over the thread pool that host devices share and can
deadlock under ``shard_map`` (jaxlib 0.10), and one call per matrix also keeps a lane's bits the
same whatever the chunk shape or device count.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ._dense import DenseSolver
from ._spd import UNROLL_MAX, spd_solve

__all__ = ["LeastSquares", "MinimumNorm"]


def _pinv_solve(J, usv, b, tol):
    """pinv(J) b from the SVD of one lane's J, and whether J is singular: rank deficient
    *and* the linear equations J x = b cannot be met to ``tol`` (a consistent redundant system
    is not singular)."""
    m, n = J.shape
    eps = jnp.finfo(J.dtype).eps
    U, s, Vt = usv
    keep = s > max(m, n) * eps * s[0]
    s_inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
    # products as broadcast-and-sum rather than dot: XLA:CPU may pick another dot kernel (and
    # summation order) for another program shape; this keeps a lane's bits the same
    x = jnp.sum(Vt * (s_inv * jnp.sum(U * b[:, None], axis=0))[:, None], axis=0)
    rank_deficient = jnp.sum(keep) < min(m, n)
    residual = jnp.max(jnp.abs(jnp.sum(J * x[None, :], axis=1) - b))
    singular = rank_deficient & ~(residual <= tol)
    return jnp.where(singular, jnp.zeros_like(x), x), singular


@dataclasses.dataclass(frozen=True, repr=False)
class LeastSquares(DenseSolver):
    """SVD least-squares / minimum-norm steps (``linear_solver="lstsq"``; the only choice for
    non-square systems)."""

    name = "lstsq"
    calls_lapack = True
    m: int
    n: int
    mode: str = "fwd"

    def solve(self, lin, rhs, tol=None):
        J, _ = lin.data
        if 0 in J.shape[1:]:  # no equations (or no unknowns): the step is zero, never singular
            return (jnp.zeros(J.shape[:1] + J.shape[2:], rhs.dtype),
                    jnp.zeros(J.shape[:1], bool))
        J = jnp.where(lin.finite[:, None, None], J, 0.0)
        usv = jax.lax.map(lambda a: jnp.linalg.svd(a, full_matrices=False), J)
        tol = jnp.zeros(rhs.shape[:1], rhs.dtype) if tol is None else tol
        return jax.vmap(_pinv_solve)(J, usv, rhs, tol)


def _normal_step(J, b, finite):
    """x = J^T (J J^T)^-1 b for one lane's (m, n) J of independent rows (m <= n), and whether
    J J^T is singular (dependent rows; then x = 0)."""
    J = jnp.where(finite, J, 0.0)
    # products written out: under vmap a product of tiny matrices becomes a batched matmul
    # that costs more than its arithmetic
    mu, singular = spd_solve(jnp.sum(J[:, None, :] * J[None, :, :], axis=-1), b)
    x = jnp.sum(J * mu[:, None], axis=0)
    return jnp.where(singular, jnp.zeros_like(x), x), singular


@dataclasses.dataclass(frozen=True, repr=False)
class MinimumNorm(DenseSolver):
    """Minimum-norm steps through the normal equations (``linear_solver="normal"``): for
    m <= n equations with independent rows, x = C_q^T (C_q C_q^T)^-1 b, with C_q C_q^T
    factored by Cholesky. Cheaper than the SVD of :class:`LeastSquares` for the small systems
    of a mechanism (the projections of a simulation take it), but dependent rows (redundant
    constraints) make it singular where the SVD drops them."""

    name = "normal"
    m: int
    n: int
    mode: str = "fwd"

    @property
    def calls_lapack(self):
        return self.m > UNROLL_MAX  # spd_solve factors larger systems by LU

    def solve(self, lin, rhs, tol=None):
        J, _ = lin.data
        if 0 in J.shape[1:]:
            return (jnp.zeros(J.shape[:1] + J.shape[2:], rhs.dtype),
                    jnp.zeros(J.shape[:1], bool))
        return jax.vmap(_normal_step)(J, rhs, lin.finite)
