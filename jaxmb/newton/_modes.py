"""Assembly modes: the distinct configurations a batch of guesses converged to."""

from __future__ import annotations

import numpy as np

from .._validation import is_traced, renamed
from ._types import Solution, Status

__all__ = ["unique_solutions"]


@renamed(tol="use atol=")
def unique_solutions(sols: Solution, atol: float = 1e-6, angles=None):
    """The distinct converged configurations of a batch, and how many guesses reached each.

    Args:
      sols: a batched :class:`Solution` (from :func:`solve_batch`).
      atol: two configurations are the same when every coordinate differs by at most
        ``atol``.
      angles: indices of coordinates compared modulo 2 pi (theta and theta + 2 pi are the same
        configuration); those coordinates are reported wrapped to [-pi, pi).

    Returns:
      ``(configurations, counts)``: NumPy arrays of shape ``(k, n)`` and ``(k,)``, sorted by
      decreasing count. Only converged guesses are counted.

    It reads the values (NumPy), so it runs outside ``jit``; a traced Solution is a
    TypeError.

    Example::

        m = jaxmb.models.four_bar()
        q0s = m.q0 + np.random.default_rng(1).normal(size=(200, m.q0.size))
        modes, counts = jaxmb.unique_solutions(jaxmb.solve_batch(m.constraints, q0s, 0.0,
                                                                 m.params), angles=[2, 5, 8])
    """
    if is_traced(sols):
        raise TypeError("unique_solutions reads the values of a Solution: call it on a "
                        "concrete one, outside jit")
    q = np.asarray(sols.q)
    if q.ndim != 2:
        raise ValueError(f"unique_solutions expects a batched Solution with q of shape (B, n), "
                         f"got {q.shape}")
    ok = np.asarray(sols.status).reshape(-1) == Status.CONVERGED
    q = q[ok].astype(np.float64)
    n = q.shape[1]
    ang = np.zeros(n, bool)
    if angles is not None:
        idx = np.atleast_1d(np.asarray(angles, dtype=int))
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise ValueError(f"angles must index coordinates 0..{n - 1}, got {list(idx)}")
        ang[idx] = True
        q[:, ang] = (q[:, ang] + np.pi) % (2 * np.pi) - np.pi
    if q.shape[0] == 0:
        return np.zeros((0, n)), np.zeros((0,), np.int64)

    # Coarse pass: identical cells of an atol-sized grid; then merge neighbouring cells.
    keys = np.floor(q / atol).astype(np.int64)
    _, first, cell_counts = np.unique(keys, axis=0, return_index=True, return_counts=True)
    reps = q[first]
    order = np.argsort(-cell_counts, kind="stable")
    group_of_cell = np.full(len(reps), -1)
    centres, counts = [], []
    for c in order:
        if group_of_cell[c] >= 0:
            continue
        d = reps - reps[c]
        d[:, ang] = (d[:, ang] + np.pi) % (2 * np.pi) - np.pi
        near = (np.max(np.abs(d), axis=1) <= atol) & (group_of_cell < 0)
        group_of_cell[near] = len(centres)
        centres.append(reps[c])
        counts.append(int(cell_counts[near].sum()))
    counts = np.asarray(counts, np.int64)
    centres = np.asarray(centres)
    order = np.argsort(-counts, kind="stable")
    return centres[order], counts[order]
