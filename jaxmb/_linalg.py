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
``band``   LU with partial pivoting of a square system whose C_q is banded once its rows and
           columns are permuted (:func:`band_structure`, from the sparsity pattern): a chain of
           bodies joined one to the next. O(n kl (kl + ku)) work per matrix instead of O(n^3),
           written for a whole chunk at once (:func:`band_newton_steps`), not for one lane,
           on the band rows of C_q, which the kernel gets from w + 1 jvps (:func:`band_seeds`)
           and checks (:func:`band_check`).
``btf``    block substitution for a square system whose structural sparsity pattern (read from
           the program of C, :mod:`jaxmb._sparsity`) orders block lower triangular with small
           diagonal blocks (:func:`btf_structure`), as a planar slider-crank's does (blocks of 1
           and 2): each block is eliminated with partial pivoting, unrolled, on C_q's entries
           as vectors over a chunk (:func:`btf_newton_steps`).

Square systems are first scaled so that every row and then every column has unit max-norm;
the singularity test is then a plain pivot threshold ``n * eps`` that does not depend on the
units of the equations or the coordinates. A zero row or column is singular.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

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


# --------------------------------------------------------------------------------------------
# banded LU: square C_q whose nonzeros lie in a narrow band once rows and columns are permuted


class Band(NamedTuple):
    """Band structure of a square C_q (static, hashable: part of the kernel's jit key).

    After reordering its rows to ``rows`` and its columns to ``cols`` (tuples of original
    indices), every structural nonzero of C_q lies at most ``kl`` below and ``ku`` above the
    diagonal.
    """

    rows: tuple
    cols: tuple
    kl: int
    ku: int

    @property
    def n(self) -> int:
        return len(self.cols)

    @property
    def width(self) -> int:
        """Columns of a row of the band, and of U (partial pivoting widens U's band to kl + ku)."""
        return self.kl + self.ku + 1

    def inside(self):
        """(n, n) bool numpy array, in the original row and column order: True inside the band."""
        d = _positions(self.cols)[None, :] - _positions(self.rows)[:, None]
        return (d >= -self.kl) & (d <= self.ku)


def _positions(order):
    """Where each original index sits in ``order`` (the inverse permutation)."""
    pos = np.empty(len(order), int)
    pos[list(order)] = np.arange(len(order))
    return pos


BAND_MIN_N = 16  # below this LAPACK's dense LU is as fast (0.7 us for n = 9)


def _reverse_cuthill_mckee(adj):
    """Reverse Cuthill-McKee order of a symmetric boolean adjacency matrix (every component
    from a lowest-degree node, neighbours by increasing degree): keeps neighbours close."""
    n = adj.shape[0]
    degree = adj.sum(axis=1)
    seen = np.zeros(n, bool)
    order = []
    for start in np.argsort(degree, kind="stable"):
        if seen[start]:
            continue
        seen[start] = True
        queue = [int(start)]
        head = 0
        while head < len(queue):
            v = queue[head]
            head += 1
            nbrs = np.flatnonzero(adj[v] & ~seen)
            nbrs = nbrs[np.argsort(degree[nbrs], kind="stable")]
            seen[nbrs] = True
            queue.extend(int(u) for u in nbrs)
        order.extend(queue)
    return np.array(order[::-1], int)


def band_structure(pattern) -> Band | None:
    """A row and column order that makes a square sparsity ``pattern`` banded, or None.

    Columns are tried in their given order (models usually number coordinates body by body
    along the chain) and in reverse Cuthill-McKee order of the graph that links two columns
    sharing a row; rows are then sorted by their first and last nonzero column. The order with
    the cheaper band, (kl + 1) (kl + ku + 1), wins. None for a non-square pattern or one with
    an empty row or column (structurally singular: the dense LU reports that).
    """
    P = np.asarray(pattern, bool)
    if P.ndim != 2 or P.shape[0] != P.shape[1] or P.shape[0] == 0:
        return None
    if not (P.any(axis=0).all() and P.any(axis=1).all()):
        return None
    n = P.shape[0]
    best = None
    for cols in (np.arange(n), _reverse_cuthill_mckee((P.T.astype(int) @ P.astype(int)) > 0)):
        Q = P[:, cols]
        first = Q.argmax(axis=1)
        last = n - 1 - Q[:, ::-1].argmax(axis=1)
        rows = np.lexsort((last, first))
        i, j = np.nonzero(Q[rows])
        kl, ku = max(int((i - j).max()), 0), max(int((j - i).max()), 0)
        band = Band(tuple(int(r) for r in rows), tuple(int(c) for c in cols), kl, ku)
        if best is None or band_cost(band) < band_cost(best):
            best = band
    return best


def band_cost(band: Band) -> int:
    """Entries one elimination step touches: (kl + 1) rows of width kl + ku + 1."""
    return (band.kl + 1) * band.width


def band_pays(band: Band | None) -> bool:
    """Whether the banded LU beats LAPACK's dense one, as measured on the CPU: a band step
    costs about 2.5 ns per entry and lane (chunks of 64 to 4096 lanes), so for n = 30 to 90 it
    wins while (kl + 1)(kl + ku + 1) stays below about 3 n; 2 n leaves a margin."""
    return band is not None and band.n >= BAND_MIN_N and band_cost(band) <= 2 * band.n


class _BandLayout(NamedTuple):
    """Static index arrays of a band (numpy, built at trace time)."""

    row_of: Any  # (n + kl,) original row of each band row (0 for padding)
    row_valid: Any  # (n + kl,) band row is a real row
    col: Any  # (n + kl, w) permuted column of each entry (clipped to n - 1)
    valid: Any  # (n + kl, w) entry lies in the matrix and inside the band
    col_pos: Any  # (n, depth) flat band positions holding each permuted column, padded
    dense: Any  # (n + kl, w) flat index of each entry into the original (n, n) matrix
    compressed: Any  # (n + kl, w) flat index into the compressed Jacobian (n, w)


@functools.lru_cache(maxsize=64)
def _band_layout(band: Band) -> _BandLayout:
    """Lay a matrix with this band out as n + kl band rows of ``width`` entries.

    Band row s is permuted row s from permuted column max(s - kl, 0) on: rows 0..kl-1 start
    the elimination's window, row kl + k joins it at step k.
    """
    n, kl, ku, w = band.n, band.kl, band.ku, band.width
    rows, cols = np.asarray(band.rows), np.asarray(band.cols)
    s = np.arange(n + kl)
    pr = np.broadcast_to(s[:, None], (n + kl, w))
    pc = np.maximum(s - kl, 0)[:, None] + np.arange(w)[None, :]
    valid = (pr < n) & (pc < n) & (pc - pr <= ku) & (pr - pc <= kl)
    r_, c_ = rows[np.minimum(pr, n - 1)], np.minimum(pc, n - 1)
    where_col = [np.flatnonzero((pc == j) & valid) for j in range(n)]
    col_pos = np.full((n, max(len(p) for p in where_col)), (n + kl) * w)
    for j, p in enumerate(where_col):
        col_pos[j, :len(p)] = p
    row_valid = s < n
    return _BandLayout(np.where(row_valid, rows[np.minimum(s, n - 1)], 0), row_valid, c_, valid,
                       col_pos, np.where(valid, r_ * n + cols[c_], 0),
                       np.where(valid, r_ * w + c_ % w, 0))


def band_seeds(band: Band):
    """(n, w + 1) tangent directions that give a banded C_q in w + 1 jvps instead of n.

    Column c < w sums the unit vectors of the permuted columns j with j % w == c: inside the
    band no row touches two of them, so C_q times it holds each of their entries unmixed
    (a compressed Jacobian, as Curtis, Powell and Reid colour columns). The last column is
    the probe of :func:`band_check`, :func:`_band_probe` in permuted order.
    """
    n, w = band.n, band.width
    cols = np.asarray(band.cols)
    S = np.zeros((n, w + 1))
    S[cols, np.arange(n) % w] = 1.0
    S[cols, w] = _band_probe(n)
    return S


def _band_probe(n):
    """n fixed pseudo-random values in [1, 2]: no linear relation among them (a probe linear in
    j would let outside entries at j - w and j + w cancel each other exactly)."""
    return np.random.default_rng(20261215).uniform(1.0, 2.0, n)


def band_rows(J, band: Band):
    """The band rows (B, n + kl, w) of dense Jacobians J (B, n, n); entries outside ignored."""
    lay = _band_layout(band)
    B, n, _ = J.shape
    return jnp.where(lay.valid, J.reshape(B, n * n)[:, lay.dense], 0.0)


def band_rows_compressed(T, band: Band):
    """The band rows (B, n + kl, w) from compressed Jacobians T (B, n, w) = C_q times the
    first w columns of :func:`band_seeds`."""
    lay = _band_layout(band)
    B, n, w = T.shape
    return jnp.where(lay.valid, T.reshape(B, n * w)[:, lay.compressed], 0.0)


def band_check(G, probe, band: Band):
    """Per lane: does C_q lie in the band? ``probe`` (B, n) is C_q v for the last column v of
    :func:`band_seeds`, evaluated by the caller; here it is compared with G v. An entry e of
    C_q outside the band is either missing from G or mixed into an entry of G in a column
    with another v_j, so G v misses it by e (v_j' - v_j) or e v_j'. The values of v are
    random, so several outside entries in one row cancel only by coincidence. The test allows
    for rounding, 16 eps (sum_j |C_ij| v_j + |C_q v|_i): an outside entry of about that size
    relative to its row can pass (in float64 1e-14; in float32 1e-5, which can slow Newton's
    convergence but not change a status, which C decides).
    """
    lay = _band_layout(band)
    v = _band_probe(band.n)[lay.col]  # (n + kl, w)
    recon = jnp.sum(G * v, axis=2)  # band-row order
    bound = jnp.sum(jnp.abs(G) * v, axis=2)
    want = probe[:, lay.row_of]
    eps = jnp.finfo(G.dtype).eps
    ok = ~(jnp.abs(recon - want) > 16 * eps * (bound + jnp.abs(want))) | ~lay.row_valid
    return jnp.all(ok, axis=1)


def _band_eliminate(window, rows, rhs_window, rhs):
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


def _band_back_substitute(U, y):
    """x with U x = y for U's band rows (n, w, B) from :func:`_band_eliminate`; batch-last.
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


def band_newton_steps(G, r, band: Band, row_max=None, finite=None):
    """Newton steps dq with C_q dq = -r for a chunk, from C_q's band rows G (B, n + kl, w)
    (:func:`band_rows`, :func:`band_rows_compressed`) and r (B, n); zero where singular.

    The same contract as :func:`newton_step` (row and column equilibration, pivot test
    ``n * eps``, a non-finite lane zeroed): C_q is taken to lie inside ``band``, so the caller
    checks that it does. ``row_max``: the row maxima of |G| (:func:`row_norms` of G), if the
    caller has them. The elimination runs batch-last, each step one vector operation over the
    lanes.
    """
    B = G.shape[0]
    n, kl = band.n, band.kl
    lay = _band_layout(band)
    if row_max is None:
        row_max = jnp.max(jnp.abs(G), axis=2)
    row_scale = _safe_reciprocal(row_max)  # (B, n + kl); padding rows are 0
    G = G * row_scale[:, :, None]
    # column max-norms of the row-scaled band, in permuted column order
    padded = jnp.concatenate([jnp.abs(G).reshape(B, -1), jnp.zeros((B, 1), G.dtype)], axis=1)
    col_scale = _safe_reciprocal(jnp.max(padded[:, lay.col_pos], axis=2))
    G = G * col_scale[:, lay.col]
    if finite is not None:
        G = jnp.where(finite[:, None, None], G, 0.0)
    b = jnp.where(lay.row_valid, -r[:, lay.row_of], 0.0) * row_scale
    G, b = jnp.moveaxis(G, 0, -1), jnp.moveaxis(b, 0, -1)  # batch-last
    U, y = _band_eliminate(G[:kl], G[kl:], b[:kl], b[kl:])
    eps = jnp.finfo(G.dtype).eps
    singular = ~(jnp.min(jnp.abs(U[:, 0]), axis=0) > n * eps)
    x = jnp.moveaxis(_band_back_substitute(U, y), 0, -1) * col_scale  # (B, n), permuted order
    dq = x[:, _positions(band.cols)]
    return jnp.where(singular[:, None], jnp.zeros_like(dq), dq), singular


# --------------------------------------------------------------------------------------------
# block triangular form: a square C_q whose rows and columns can be ordered block lower
# triangular, from its structural pattern (jaxmb._sparsity)


class Blocks(NamedTuple):
    """Block lower triangular structure of a square C_q (static, hashable).

    ``blocks``: ((rows, cols), ...) in solving order: the rows of a block have no entry in the
    columns of a later block. ``pattern``: per row, the columns of its possible nonzeros.
    """

    blocks: tuple
    pattern: tuple

    @property
    def n(self) -> int:
        return len(self.pattern)

    @property
    def largest(self) -> int:
        return max(len(cols) for _, cols in self.blocks)


BTF_MAX_BLOCK = 8  # a diagonal block is eliminated unrolled: k^3 / 3 vector operations


def _perfect_matching(P):
    """For a square boolean P: match[j] = a row i with P[i, j], each row used once, or None
    when there is none (P structurally singular). Augmenting paths (Kuhn's algorithm)."""
    n = P.shape[0]
    match = -np.ones(n, int)
    adj = [np.flatnonzero(P[i]) for i in range(n)]

    def augment(i, seen):
        stack, path = [(i, iter(adj[i]))], []
        while stack:
            row, cols = stack[-1]
            for j in cols:
                if seen[j]:
                    continue
                seen[j] = True
                path.append((row, j))
                if match[j] < 0:
                    for r_, c_ in path:  # flip the alternating path
                        match[c_] = r_
                    return True
                stack.append((int(match[j]), iter(adj[match[j]])))
                break
            else:
                stack.pop()
                if path:
                    path.pop()
        return False

    for i in range(n):
        if not augment(i, np.zeros(n, bool)):
            return None
    return match


def _strong_components(succ):
    """Strongly connected components of a directed graph (successor lists), each listed after
    every component it reaches (Tarjan's algorithm, iterative)."""
    n = len(succ)
    index, low = -np.ones(n, int), np.zeros(n, int)
    on_stack = np.zeros(n, bool)
    stack, out, counter = [], [], 0
    for root in range(n):
        if index[root] >= 0:
            continue
        work = [(root, 0)]
        while work:
            v, k = work.pop()
            if k == 0:
                index[v] = low[v] = counter
                counter += 1
                stack.append(v)
                on_stack[v] = True
            if k < len(succ[v]):
                work.append((v, k + 1))
                w = succ[v][k]
                if index[w] < 0:
                    work.append((w, 0))
                elif on_stack[w]:
                    low[v] = min(low[v], index[w])
                continue
            for w in succ[v]:
                if on_stack[w]:
                    low[v] = min(low[v], low[w])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack[w] = False
                    comp.append(w)
                    if w == v:
                        break
                out.append(sorted(comp))
    return out


def btf_structure(pattern) -> Blocks | None:
    """The block lower triangular form of a square sparsity ``pattern``, or None (not square,
    or structurally singular: no order of rows and columns puts a nonzero on the diagonal).

    A perfect matching gives each column the row that determines it; the strongly connected
    components of "column j needs column k" (j's row has an entry in column k) are the diagonal
    blocks, in an order in which each block needs only earlier ones (Duff and Reid's method, the
    one sparse direct solvers such as KLU use).
    """
    P = np.asarray(pattern, bool)
    if P.ndim != 2 or P.shape[0] != P.shape[1] or P.shape[0] == 0:
        return None
    match = _perfect_matching(P)
    if match is None:
        return None
    n = P.shape[0]
    rows_nz = [tuple(int(k) for k in np.flatnonzero(P[i])) for i in range(n)]
    succ = [[k for k in rows_nz[match[j]] if k != j] for j in range(n)]
    blocks = tuple((tuple(int(match[j]) for j in comp), tuple(int(j) for j in comp))
                   for comp in _strong_components(succ))
    return Blocks(blocks, tuple(rows_nz))


BTF_MAX_N = 32  # the substitution is unrolled: compile time grows with the entries (a
# triangular pattern of 5 entries a row compiled in 5 s at n = 50, 44 s at n = 200)


def btf_pays(blocks: Blocks | None) -> bool:
    """Whether block substitution beats one dense LU: more than one diagonal block, none larger
    than BTF_MAX_BLOCK (the 21-coordinate spatial slider-crank has one of 10: dense), and at
    most BTF_MAX_N coordinates."""
    return (blocks is not None and len(blocks.blocks) > 1 and blocks.largest <= BTF_MAX_BLOCK
            and blocks.n <= BTF_MAX_N)


def _eliminate_block(A, b, threshold):
    """Solve the k x k system A x = b, A and b lists of (lanes,) vectors, by unrolled
    elimination with partial pivoting (row swaps by selects): (x, a pivot at most
    ``threshold``)."""
    k = len(b)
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
        small = small | ~(jnp.abs(piv) > threshold)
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


@functools.lru_cache(maxsize=64)
def _btf_layout(blocks: Blocks):
    """Static index arrays of a block structure: the pattern's entries in row order, and for
    every row and every column the positions of its entries, padded with the index of an
    appended zero entry."""
    n = blocks.n
    entries = [(i, k) for i in range(n) for k in blocks.pattern[i]]
    pos = {ik: e for e, ik in enumerate(entries)}
    pad = len(entries)

    def padded(groups):
        width = max(len(g) for g in groups)
        return np.array([list(g) + [pad] * (width - len(g)) for g in groups], np.int32)

    by_row = padded([[pos[i, k] for k in blocks.pattern[i]] for i in range(n)])
    by_col = padded([[e for e, (_, k) in enumerate(entries) if k == c] for c in range(n)])
    rows = np.array([i for i, _ in entries], np.int32)
    cols = np.array([k for _, k in entries], np.int32)
    return entries, pos, by_row, by_col, rows, cols


def btf_newton_steps(J, r, blocks: Blocks):
    """Newton steps for a chunk from C_q in block triangular form: (dq, singular, scale, finite).

    ``J``: C_q with the lanes last, (n, n, B) (``vmap(jacfwd(f), out_axes=-1)``); only the
    entries of ``blocks.pattern`` are read, which is exact because that pattern is structural
    (:mod:`jaxmb._sparsity`). ``r``: (B, n).

    The same contract as :func:`newton_step` and the dense pass's norms: rows, then columns
    scaled to unit max-norm; ``scale`` = ||C_q||_inf and ``finite`` from the same entries; a
    non-finite lane or a pivot of a diagonal block at most ``n * eps`` is singular, and its step
    is zero. Blocks are solved in order, each after subtracting the columns of earlier blocks;
    within a block, partial pivoting. The scaling works on all entries at once ((entries, B)
    arrays, static gathers), the substitution entry by entry. The pivots are those of each
    block, not of a dense LU of the whole matrix, so near a singular C_q the two tests can
    disagree on which guesses are singular (they agree in exact arithmetic: the determinant is
    the product of the blocks').
    """
    n = blocks.n
    entries, pos, by_row, by_col, rows, cols = _btf_layout(blocks)
    E = J[rows, cols]  # (entries, B)
    zero = jnp.zeros((1,) + E.shape[1:], E.dtype)
    absE = jnp.concatenate([jnp.abs(E), zero])
    row_sum, row_max = row_norms(absE[by_row])  # (n, B) each
    finite = jnp.all(jnp.isfinite(row_sum), axis=0)
    scale = jnp.max(row_sum, axis=0)
    row = _safe_reciprocal(row_max)
    scaled = absE * jnp.concatenate([row[rows], zero])
    col = _safe_reciprocal(jnp.max(scaled[by_col], axis=1))
    A = jnp.where(finite, E * row[rows] * col[cols], 0.0)
    b = -r.T * row
    threshold = n * jnp.finfo(J.dtype).eps
    x = [None] * n
    singular = ~finite
    for block_rows, block_cols in blocks.blocks:
        rhs = []
        for i in block_rows:
            s = b[i]
            for k in blocks.pattern[i]:
                if x[k] is not None:  # a column of an earlier block
                    s = s - A[pos[i, k]] * x[k]
            rhs.append(s)
        sub = [[A[pos[i, c]] if (i, c) in pos else jnp.zeros_like(scale) for c in block_cols]
               for i in block_rows]
        y, small = _eliminate_block(sub, rhs, threshold)
        singular = singular | small
        for k, c in enumerate(block_cols):
            x[c] = y[k]
    dq = (jnp.stack(x) * col).T
    return jnp.where(singular[:, None], jnp.zeros_like(dq), dq), singular, scale, finite
