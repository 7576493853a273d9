"""Block substitution for square systems whose pattern orders block lower triangular.

The blocks (:func:`._ordering.block_triangular`) are solved in order, each after subtracting
the columns of earlier blocks, and each by elimination with partial pivoting on C_q's entries
as vectors over the chunk. The code is unrolled entry by entry, so its size (and compile time)
grows with the pattern: blocks of at most 8 and at most 32 coordinates.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .._compile import structural_cache
from ._base import eliminate
from ._dense import dense_lane_words
from ._ordering import Blocks, entries
from ._sparse import PatternSolver

__all__ = ["BlockTriangular", "MAX_BLOCK", "MAX_N"]

MAX_BLOCK = 8  # a k x k block is eliminated unrolled: k^3 / 3 vector operations
MAX_N = 32  # a triangular pattern of 5 entries a row compiled in 5 s at n = 50, 44 s at 200


@structural_cache(64)
def _positions(pattern, shape):
    """(row, column) -> index of that entry in the layout's entry order."""
    lay = entries(pattern, shape)
    return {(int(i), int(k)): e for e, (i, k) in enumerate(zip(lay.rows, lay.cols,
                                                                   strict=True))}


@dataclasses.dataclass(frozen=True, repr=False)
class BlockTriangular(PatternSolver):
    """Block substitution steps (``linear_solver="btf"``).

    A block pivot at most ``n * eps`` makes the lane singular. In exact arithmetic that is
    when C_q is singular (its determinant is the product of the blocks'); in floating point the
    block pivots are not those of a dense LU, so near a singular C_q (a toggle position) the two
    tests can flag different guesses.
    """

    name = "btf"
    m: int
    n: int
    blocks: Blocks
    mode: str = "fwd"

    @property
    def pattern(self):
        return tuple((i, k) for i, cols in enumerate(self.blocks.pattern) for k in cols)

    def solve(self, lin, rhs, tol=None):
        n = self.n
        pos = _positions(self.pattern, (self.m, n))
        A, row, col = self.scaled(lin)
        b = rhs.T * row
        x = [None] * n
        singular = ~lin.finite
        zero = jnp.zeros_like(lin.scale)
        for block_rows, block_cols in self.blocks.blocks:
            rhs_block = []
            for i in block_rows:
                s = b[i]
                for k in self.blocks.pattern[i]:
                    if x[k] is not None:  # a column of an earlier block
                        s = s - A[pos[i, k]] * x[k]
                rhs_block.append(s)
            sub = [[A[pos[i, c]] if (i, c) in pos else zero for c in block_cols]
                   for i in block_rows]
            y, small = eliminate(sub, rhs_block, n)
            singular = singular | small
            for k, c in enumerate(block_cols):
                x[c] = y[k]
        dq = (jnp.stack(x) * col).T
        return jnp.where(singular[:, None], jnp.zeros_like(dq), dq), singular

    def lane_words(self):
        words = dense_lane_words(self.m, self.n)
        return words, words
