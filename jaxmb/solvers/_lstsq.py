"""Least squares and minimum norm through the SVD, for non-square systems.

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

__all__ = ["LeastSquares"]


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
