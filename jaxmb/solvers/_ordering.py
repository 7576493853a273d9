"""Orderings of a sparsity pattern: bands, block triangular forms and column colourings.

Everything here runs once per pattern, on the host, with ``scipy.sparse.csgraph`` doing the
graph work (reverse Cuthill-McKee, bipartite matching, strongly connected components). The
results are small hashable tuples, so the solvers built from them are static arguments of the
compiled kernels.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from .._compile import structural_cache

__all__ = ["Band", "Blocks", "Entries", "band_order", "block_triangular", "colouring",
           "entries"]


def _full_rank_structure(P) -> bool:
    """Square, non-empty and no empty row or column: otherwise C_q is structurally singular."""
    return (P.ndim == 2 and P.shape[0] == P.shape[1] and P.shape[0] > 0
            and bool(P.any(axis=0).all()) and bool(P.any(axis=1).all()))


def structural_rank(pattern) -> int:
    """The largest number of rows of ``pattern`` that a matching of rows to columns they have
    entries in can cover: no values give C_q a larger rank."""
    P = np.asarray(pattern, bool)
    if not P.size:
        return 0
    matched = csgraph.maximum_bipartite_matching(sp.csr_matrix(P), perm_type="column")
    return int(np.sum(matched >= 0))


# --------------------------------------------------------------------------------------------
# bands


class Band(NamedTuple):
    """Band structure of a square pattern: after reordering its rows to ``rows`` and its
    columns to ``cols`` (tuples of original indices), every entry lies at most ``kl`` below and
    ``ku`` above the diagonal."""

    rows: tuple
    cols: tuple
    kl: int
    ku: int

    @property
    def n(self) -> int:
        return len(self.cols)

    @property
    def width(self) -> int:
        """Entries of a band row, and of U (partial pivoting widens U's band to kl + ku)."""
        return self.kl + self.ku + 1

    @property
    def cost(self) -> int:
        """Entries one elimination step touches: (kl + 1) rows of width kl + ku + 1."""
        return (self.kl + 1) * self.width


def band_order(pattern) -> Band | None:
    """A row and column order that makes a square ``pattern`` banded, or None when it is not
    square or structurally singular (an empty row or column).

    Columns are tried in their given order (models usually number coordinates body by body
    along a chain) and in reverse Cuthill-McKee order of the graph that links two columns
    sharing a row; rows are then sorted by their first and last entry. The cheaper band wins.
    """
    P = np.asarray(pattern, bool)
    if not _full_rank_structure(P):
        return None
    n = P.shape[0]
    linked = sp.csr_matrix((P.T.astype(np.int32) @ P.astype(np.int32)) > 0)
    best = None
    for cols in (np.arange(n), csgraph.reverse_cuthill_mckee(linked, symmetric_mode=True)):
        Q = P[:, cols]
        first = Q.argmax(axis=1)
        last = n - 1 - Q[:, ::-1].argmax(axis=1)
        rows = np.lexsort((last, first))
        i, j = np.nonzero(Q[rows])
        band = Band(tuple(int(r) for r in rows), tuple(int(c) for c in cols),
                    max(int((i - j).max()), 0), max(int((j - i).max()), 0))
        if best is None or band.cost < best.cost:
            best = band
    return best


# --------------------------------------------------------------------------------------------
# block triangular form


class Blocks(NamedTuple):
    """Block lower triangular structure of a square pattern (Dulmage-Mendelsohn's fine form).

    ``blocks``: ((rows, cols), ...) in solving order: the rows of a block have no entry in the
    columns of a later block. ``pattern``: per row, the columns of its entries.
    """

    blocks: tuple
    pattern: tuple

    @property
    def n(self) -> int:
        return len(self.pattern)

    @property
    def largest(self) -> int:
        return max(len(cols) for _, cols in self.blocks)


def block_triangular(pattern) -> Blocks | None:
    """The block lower triangular form of a square ``pattern``, or None (not square, or
    structurally singular: no order of rows and columns puts an entry on the whole diagonal).

    A maximum bipartite matching gives each column the row that determines it; the strongly
    connected components of "column j needs column k" (j's row has an entry in column k) are
    the diagonal blocks (Duff and Reid's method, as sparse direct solvers such as KLU use it),
    put in an order in which every block needs only earlier ones.
    """
    P = np.asarray(pattern, bool)
    if not _full_rank_structure(P):
        return None
    n = P.shape[0]
    row_of = csgraph.maximum_bipartite_matching(sp.csr_matrix(P), perm_type="row")
    if np.any(row_of < 0):
        return None
    needs = P[row_of].copy()  # needs[j, k]: column j's row has an entry in column k
    np.fill_diagonal(needs, False)
    count, label = csgraph.connected_components(sp.csr_matrix(needs), directed=True,
                                                connection="strong")
    # the components form a DAG; order it so that what a block needs comes first (Kahn)
    between = np.zeros((count, count), bool)
    j, k = np.nonzero(needs)
    between[label[j], label[k]] = True
    np.fill_diagonal(between, False)
    waiting = between.sum(axis=1)
    ready = [c for c in range(count) if waiting[c] == 0]
    order = []
    while ready:
        c = min(ready)  # deterministic: lowest label first
        ready.remove(c)
        order.append(c)
        for d in np.flatnonzero(between[:, c]):
            waiting[d] -= 1
            if waiting[d] == 0:
                ready.append(int(d))
    blocks = []
    for c in order:
        cols = np.flatnonzero(label == c)
        blocks.append((tuple(int(row_of[j]) for j in cols), tuple(int(j) for j in cols)))
    rows_nz = tuple(tuple(int(k) for k in np.flatnonzero(P[i])) for i in range(n))
    return Blocks(tuple(blocks), rows_nz)


# --------------------------------------------------------------------------------------------
# compressed Jacobians: colourings and the entries they give


def colouring(pattern, by: str = "columns"):
    """Colours for a compressed Jacobian: a tuple with a colour for every column (``by=
    "columns"``: no two columns of one colour share a row, so one jvp along their summed unit
    vectors gives each of their entries unmixed) or every row (``"rows"``: no two rows of one
    colour share a column, for vjps). Greedy, in the natural order and largest-first; the one
    with fewer colours wins (Curtis, Powell and Reid's idea, as sparse Jacobian codes use it).
    """
    P = np.asarray(pattern, bool)
    if by == "rows":
        P = P.T
    elif by != "columns":
        raise ValueError(f"colouring: by must be 'columns' or 'rows', got {by!r}")
    n = P.shape[1]
    clash = (P.T.astype(np.int32) @ P.astype(np.int32)) > 0
    best = None
    for order in (np.arange(n), np.argsort(-clash.sum(axis=1), kind="stable")):
        colour = -np.ones(n, int)
        for j in order:
            taken = set(colour[clash[j] & (colour >= 0)].tolist())
            colour[j] = next(c for c in range(n + 1) if c not in taken)
        if best is None or colour.max() < best.max():
            best = colour
    return tuple(int(c) for c in best)


class Entries(NamedTuple):
    """Static index arrays for C_q's entries on a pattern, laid out as (entries, lanes).

    ``rows``/``cols`` (k,) the row and column of each entry (row-major); ``by_row`` (m, w_r)
    and ``by_col`` (n, w_c) the entries of each row and column, padded with the index ``k`` of
    an appended zero; ``colour`` (n,) or (m,) the colouring the entries are read through;
    ``count`` the number of colours; ``by`` "columns" (jvps) or "rows" (vjps).
    """

    rows: np.ndarray
    cols: np.ndarray
    by_row: np.ndarray
    by_col: np.ndarray
    colour: np.ndarray
    count: int
    by: str


@structural_cache(128)
def entries(pattern: tuple, shape: tuple, by: str = "columns") -> Entries:
    """The :class:`Entries` of a pattern given as a tuple of (row, col) pairs and its shape."""
    m, n = shape
    P = np.zeros((m, n), bool)
    if pattern:
        P[tuple(np.asarray(pattern).T)] = True
    rows, cols = np.nonzero(P)
    k = rows.size

    def padded(groups):
        width = max([len(g) for g in groups] + [1])
        return np.array([list(g) + [k] * (width - len(g)) for g in groups], np.int32)

    index = np.arange(k)
    by_row = padded([index[rows == i] for i in range(m)])
    by_col = padded([index[cols == j] for j in range(n)])
    colour = np.asarray(colouring(P, by), np.int32)
    return Entries(rows.astype(np.int32), cols.astype(np.int32), by_row, by_col, colour,
                   int(colour.max()) + 1 if colour.size else 0, by)
