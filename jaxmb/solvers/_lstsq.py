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

__all__ = ["LeastSquares", "MinimumNorm", "damped_minimum_norm"]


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


def damped_minimum_norm(J, b, damped=True):
    """(x, singular): x = J^T (J J^T + delta D)^-1 b for one lane's (m, n) J, D the diagonal of
    J J^T and delta = sqrt(eps) (``damped``; else delta = 0, for independent rows, m <= n).

    Damped, this is the minimum-norm solution of J x = b up to a relative delta in the
    directions of J's singular values sigma with sigma^2 far above delta |J|^2, and leaves
    out smoothly those far below it: dependent rows (redundant constraints), which rounding or
    a state off the constraints gives tiny nonzero singular values, cost no rank decision.
    Newton passes with it converge by a factor of about delta / sigma^2 each. ``singular``:
    J J^T (+ delta D) is not positive definite (undamped: dependent rows or a zero row; damped:
    J is all zero); then x = 0."""
    # products written out: under vmap a product of tiny matrices becomes a batched matmul
    # that costs more than its arithmetic
    A = jnp.sum(J[:, None, :] * J[None, :, :], axis=-1)
    if damped:  # (a zero row is damped too, by a floor: its step is then zero, not all)
        eps = jnp.finfo(J.dtype).eps
        diag = jnp.diagonal(A)
        A = A + jnp.diag(jnp.sqrt(eps) * jnp.maximum(diag, eps * jnp.max(diag)))
    mu, singular = spd_solve(A, b)
    x = jnp.sum(J * mu[:, None], axis=0)
    return jnp.where(singular, jnp.zeros_like(x), x), singular


def _normal_step(J, b, finite, damped):
    J = jnp.where(finite, J, 0.0)
    return damped_minimum_norm(J, b, damped)


@dataclasses.dataclass(frozen=True, repr=False)
class MinimumNorm(DenseSolver):
    """Minimum-norm steps through the normal equations (``linear_solver="normal"``): for
    m <= n equations with independent rows, x = C_q^T (C_q C_q^T)^-1 b, with C_q C_q^T
    factored by Cholesky. Cheaper than the SVD of :class:`LeastSquares` for the small systems
    of a mechanism (the projections of a simulation take it), but dependent rows (redundant
    constraints) make it singular where the SVD drops them. ``damped=True``
    (:func:`damped_minimum_norm`) takes dependent rows and m > n too: the projections of a
    simulation with redundant constraints take it."""

    name = "normal"
    m: int
    n: int
    mode: str = "fwd"
    damped: bool = False

    @property
    def calls_lapack(self):
        return self.m > UNROLL_MAX  # spd_solve factors larger systems by LU

    def solve(self, lin, rhs, tol=None):
        J, _ = lin.data
        if 0 in J.shape[1:]:
            return (jnp.zeros(J.shape[:1] + J.shape[2:], rhs.dtype),
                    jnp.zeros(J.shape[:1], bool))
        return jax.vmap(lambda J_, b, f: _normal_step(J_, b, f, self.damped))(
            J, rhs, lin.finite)
