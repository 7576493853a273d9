"""Banded LU for square systems whose pattern is banded once rows and columns are permuted.

A chain of bodies joined one to the next has such a C_q (:func:`._ordering.band_order` finds
the order). The elimination with partial pivoting stays inside the band: O(n kl (kl + ku))
work instead of O(n^3), written batch-last, so each elimination step is one vector operation
over the chunk.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._compile import structural_cache
from ._base import pivot_is_small
from ._ordering import Band, entries
from ._sparse import PatternSolver

__all__ = ["Banded", "MIN_N"]

MIN_N = 16  # below this LAPACK's dense LU is as fast (0.7 us for n = 9)


class _Layout(NamedTuple):
    """Static index arrays that lay C_q's entries out as n + kl band rows of ``width``.

    Band row s is permuted row s from permuted column max(s - kl, 0) on: rows 0..kl-1 start
    the elimination's window, row kl + k joins it at step k.
    """

    entry: np.ndarray  # (n + kl, w) index of the entry at each band position, k if none
    row_of: np.ndarray  # (n + kl,) original row of each band row (0 for padding)
    row_valid: np.ndarray  # (n + kl,) the band row is a real row
    position: np.ndarray  # (n,) where each original column sits in the band's order


@structural_cache(64)
def _layout(band: Band, pattern: tuple, shape: tuple) -> _Layout:
    n, kl, w = band.n, band.kl, band.width
    rows, cols = np.asarray(band.rows), np.asarray(band.cols)
    lay = entries(pattern, shape)
    index = {(int(i), int(j)): e for e, (i, j) in enumerate(zip(lay.rows, lay.cols,
                                                                strict=True))}
    s = np.arange(n + kl)
    row_valid = s < n
    row_of = np.where(row_valid, rows[np.minimum(s, n - 1)], 0)
    entry = np.full((n + kl, w), lay.rows.size, np.int32)
    for r in range(n):
        for c in range(w):
            pc = max(r - kl, 0) + c
            if pc < n:
                entry[r, c] = index.get((int(rows[r]), int(cols[pc])), lay.rows.size)
    position = np.empty(n, np.int32)
    position[cols] = np.arange(n)
    return _Layout(entry, row_of, row_valid, position)


def _eliminate(window, rows, rhs_window, rhs):
    """Forward elimination with partial pivoting over the band, batch-last.

    ``window`` (kl, w, B) and ``rhs_window`` (kl, B) are the first kl band rows, ``rows``
    (n, w, B) and ``rhs`` (n, B) the rows that join one per step. Returns U's rows (n, w, B),
    entry c of row k at column k + c, and L^-1 P b (n, B).
    """
    kl = window.shape[0]
    slot = jnp.arange(kl + 1)[:, None]

    def step(carry, incoming):
        W, Wb = carry
        row, b = incoming
        full = jnp.concatenate([W, row[None]], axis=0)  # the kl + 1 candidates for pivot k
        full_b = jnp.concatenate([Wb, b[None]], axis=0)
        pick = slot == jnp.argmax(jnp.abs(full[:, 0]), axis=0)[None]  # (kl + 1, B) one-hot
        prow = jnp.sum(jnp.where(pick[:, None], full, 0.0), axis=0)
        pb = jnp.sum(jnp.where(pick, full_b, 0.0), axis=0)
        # the pivot row leaves; the row in slot 0 takes its place
        rest = jnp.where(pick[1:, None], full[:1], full[1:])
        rest_b = jnp.where(pick[1:], full_b[:1], full_b[1:])
        piv = prow[0]
        mult = rest[:, 0] / jnp.where(piv != 0, piv, 1.0)
        rest = rest - mult[:, None] * prow[None]
        rest_b = rest_b - mult * pb
        # column k is eliminated: shift the window one column left
        W = jnp.concatenate([rest[:, 1:], jnp.zeros_like(rest[:, :1])], axis=1)
        return (W, rest_b), (prow, pb)

    _, (U, y) = jax.lax.scan(step, (window, rhs_window), (rows, rhs))
    return U, y


def _back_substitute(U, y):
    """x with U x = y for U's band rows (n, w, B) from :func:`_eliminate`; batch-last.
    Zero pivots are replaced by 1 (such a lane is singular and its step discarded)."""
    w = U.shape[1]
    if w == 1:  # a diagonal matrix
        return y / jnp.where(U[:, 0] != 0, U[:, 0], 1.0)

    def step(after, inputs):
        u, yk = inputs  # after: x_{k+1} .. x_{k+w-1}
        xk = (yk - jnp.sum(u[1:] * after, axis=0)) / jnp.where(u[0] != 0, u[0], 1.0)
        return jnp.concatenate([xk[None], after[:-1]], axis=0), xk

    after = jnp.zeros((w - 1,) + y.shape[1:], y.dtype)
    return jax.lax.scan(step, after, (U, y), reverse=True)[1]


@dataclasses.dataclass(frozen=True, repr=False)
class Banded(PatternSolver):
    """Banded LU steps (``linear_solver="band"``): ``band`` gives the row and column order
    and the widths kl, ku below and above the diagonal."""

    name = "band"
    m: int
    n: int
    pattern: tuple
    band: Band
    mode: str = "fwd"

    def solve(self, lin, rhs, tol=None):
        n, kl = self.n, self.band.kl
        lay = _layout(self.band, self.pattern, (self.m, n))
        A, row, col = self.scaled(lin)
        zero = jnp.zeros((1,) + A.shape[1:], A.dtype)
        G = jnp.concatenate([A, zero])[lay.entry]  # (n + kl, w, B)
        b = jnp.where(lay.row_valid[:, None], (rhs.T * row)[lay.row_of], 0.0)  # (n + kl, B)
        U, y = _eliminate(G[:kl], G[kl:], b[:kl], b[kl:])
        singular = pivot_is_small(jnp.min(jnp.abs(U[:, 0]), axis=0), n)
        x = _back_substitute(U, y)[lay.position] * col  # (n, B), original column order
        return jnp.where(singular[:, None], jnp.zeros_like(x.T), x.T), singular

    def lane_words(self):
        # the colour jvps, the entries and the band rows, no dense C_q; 32 n (w + 1) words
        # put the 30- and 90-coordinate loops at 512 and 128 lanes, the best of 64-2048 in
        # A/B runs
        words = 32 * self.n * (self.band.width + 1)
        return words, words
