"""C_q's entries on its structural pattern, for the solvers that exploit structure.

The pattern comes from the program of C (:mod:`._pattern`), so it holds at every q and needs no
check at run time. Columns that share no row are probed together, so C_q of a lane costs as
many jvps as the pattern has column colours (vjps and row colours when the constraints ask for
reverse mode) instead of n; a chain of bodies needs about 6 whatever its length. The entries
are kept batch-last, (entries, lanes), so every operation of a step is one contiguous vector
operation over the chunk.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._base import Linearization, StepSolver, max_and_finite, reciprocal, row_norms
from ._ordering import entries

__all__ = ["PatternSolver"]


class PatternSolver(StepSolver):
    """Base of the solvers that read C_q's entries on a pattern. Subclasses are frozen
    dataclasses with fields ``m``, ``n`` and ``mode`` ("fwd" or "rev": jvps along column
    colours or vjps along row colours), and a ``pattern``: a tuple of (row, column) pairs."""

    mode: str
    pattern: tuple

    @property
    def layout(self):
        return entries(self.pattern, (self.m, self.n), "rows" if self.mode == "rev" else
                       "columns")

    def linearize(self, f, q):
        """(entries (k, B), their absolute values with a zero appended, row max-norms (m, B))
        as the data, with C_q's norms from the same entries."""
        return self.value_and_linearize(f, q)[1]

    def value_and_linearize(self, f, q):
        """C (B, m), the primal output of the jvps (vjps), and :meth:`linearize`."""
        lay = self.layout
        dtype = q.dtype
        if lay.by == "columns":
            seeds = np.zeros((self.n, lay.count))
            seeds[np.arange(self.n), lay.colour] = 1.0
            seeds = jnp.asarray(seeds, dtype)

            def lane(q_):
                return jax.vmap(lambda s: jax.jvp(f, (q_,), (s,)), in_axes=1,
                                out_axes=(None, 1))(seeds)

            C, T = jax.vmap(lane, out_axes=(0, -1))(q)  # (B, m), (m, colours, B)
            at = lay.rows * lay.count + lay.colour[lay.cols]  # entry e at T[row, its colour]
        else:
            seeds = np.zeros((self.m, lay.count))
            seeds[np.arange(self.m), lay.colour] = 1.0
            seeds = jnp.asarray(seeds, dtype)

            def lane(q_):
                r, pull = jax.vjp(f, q_)
                return r, jax.vmap(lambda s: pull(s)[0], in_axes=1, out_axes=1)(seeds)

            C, T = jax.vmap(lane, out_axes=(0, -1))(q)  # (B, m), (n, colours, B)
            at = lay.cols * lay.count + lay.colour[lay.rows]  # entry e at T[col, its colour]
        E = T.reshape((T.shape[0] * T.shape[1],) + T.shape[2:])[at]
        absE = jnp.concatenate([jnp.abs(E), jnp.zeros((1,) + E.shape[1:], dtype)])
        row_sum, row_max = row_norms(absE[lay.by_row], axis=1)  # (m, B) each
        return C, Linearization((E, absE, row_max), *max_and_finite(row_sum, 0))

    def scaled(self, lin):
        """(entries of C_q with rows, then columns, scaled to unit max-norm, zero on
        non-finite lanes; row scales (m, B); column scales (n, B))."""
        lay = self.layout
        E, absE, row_max = lin.data
        row = reciprocal(row_max)
        zero = jnp.zeros((1,) + E.shape[1:], E.dtype)
        # |E| row is |E row| exactly (row >= 0): the same bits as scaling the entries first
        col = reciprocal(jnp.max((absE * jnp.concatenate([row[lay.rows], zero]))[lay.by_col],
                                 axis=1))
        return jnp.where(lin.finite, E * row[lay.rows] * col[lay.cols], 0.0), row, col
