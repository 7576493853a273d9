"""The benchmark problems, each in two forms: the JAX model jaxmb solves, and the NumPy residual
with a hand-derived Jacobian that the NumPy and scipy peers use.

Planar bodies carry (x, y, theta); a body-fixed point s sits at r + A(theta) s, whose derivative
with respect to theta is B(theta) s with B = dA/dtheta = [[-sin, -cos], [cos, -sin]].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

import jaxmb


@dataclass
class Problem:
    name: str
    model: jaxmb.models.Model
    t: float
    guesses: Callable[[int, np.random.Generator], np.ndarray]
    residual_jacobian: Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray]]
    angles: tuple[int, ...]

    @property
    def n(self):
        return len(self.model.q0)


# ----------------------------------------------------------------------------- seed task 4


def _task4_np(q, t, c=3.0, h=4.0):
    """q: (B, 2). Returns C (B, 2) and C_q (B, 2, 2)."""
    r, phi = q[:, 0], q[:, 1]
    C = np.stack([c**2 + h**2 - r**2, c * np.tan(phi) - h], axis=1)
    J = np.zeros((q.shape[0], 2, 2))
    J[:, 0, 0] = -2 * r
    J[:, 1, 1] = c / np.cos(phi) ** 2
    return C, J


def _task4_guesses(B, rng):
    return np.column_stack([rng.uniform(-10, 10, B), rng.uniform(-np.pi, np.pi, B)])


# ------------------------------------------------------------------ planar points


def _point(q, body, s):
    """Global point and its derivative block for body-fixed s = (sx, sy); q: (B, n)."""
    x, y, th = q[:, 3 * body], q[:, 3 * body + 1], q[:, 3 * body + 2]
    c, sn = np.cos(th), np.sin(th)
    sx, sy = s
    p = np.stack([x + c * sx - sn * sy, y + sn * sx + c * sy], axis=1)
    dp_dth = np.stack([-sn * sx - c * sy, c * sx - sn * sy], axis=1)
    return p, dp_dth


def _add_point(J, rows, body, dp_dth, sign=1.0):
    """Add sign * d(point)/d(body coordinates) into rows (two of them) of J."""
    J[:, rows[0], 3 * body] += sign
    J[:, rows[1], 3 * body + 1] += sign
    J[:, rows[0]:rows[0] + 2, 3 * body + 2] += sign * dp_dth


# ----------------------------------------------------------------------------- slider-crank


def _slider_crank_np(q, t, l1=0.2, l2=0.5, omega=2.0):
    B = q.shape[0]
    C = np.zeros((B, 9))
    J = np.zeros((B, 9, 9))
    p, d = _point(q, 0, (-l1 / 2, 0.0))
    C[:, 0:2] = p
    _add_point(J, (0, 1), 0, d)
    p1, d1 = _point(q, 0, (l1 / 2, 0.0))
    p2, d2 = _point(q, 1, (-l2 / 2, 0.0))
    C[:, 2:4] = p1 - p2
    _add_point(J, (2, 3), 0, d1)
    _add_point(J, (2, 3), 1, d2, -1.0)
    p1, d1 = _point(q, 1, (l2 / 2, 0.0))
    p2, d2 = _point(q, 2, (0.0, 0.0))
    C[:, 4:6] = p1 - p2
    _add_point(J, (4, 5), 1, d1)
    _add_point(J, (4, 5), 2, d2, -1.0)
    C[:, 6] = q[:, 7]
    J[:, 6, 7] = 1.0
    C[:, 7] = q[:, 8]
    J[:, 7, 8] = 1.0
    C[:, 8] = q[:, 2] - omega * t
    J[:, 8, 2] = 1.0
    return C, J


# ----------------------------------------------------------------------------- closed chain


def _closed_chain_np(params):
    lengths = np.asarray(params["lengths"])
    ground = float(params["ground"])
    theta0 = np.asarray(params["theta0"])
    omega = np.asarray(params["omega"])
    N = len(lengths)

    def fn(q, t):
        B = q.shape[0]
        n = 3 * N
        C = np.zeros((B, n))
        J = np.zeros((B, n, n))
        p, d = _point(q, 0, (-lengths[0] / 2, 0.0))
        C[:, 0:2] = p
        _add_point(J, (0, 1), 0, d)
        row = 2
        for i in range(N - 1):
            p1, d1 = _point(q, i, (lengths[i] / 2, 0.0))
            p2, d2 = _point(q, i + 1, (-lengths[i + 1] / 2, 0.0))
            C[:, row:row + 2] = p1 - p2
            _add_point(J, (row, row + 1), i, d1)
            _add_point(J, (row, row + 1), i + 1, d2, -1.0)
            row += 2
        p, d = _point(q, N - 1, (lengths[-1] / 2, 0.0))
        C[:, row] = p[:, 0] - ground
        C[:, row + 1] = p[:, 1]
        _add_point(J, (row, row + 1), N - 1, d)
        row += 2
        for i in range(N - 2):
            C[:, row] = q[:, 3 * i + 2] - theta0[i] - omega[i] * t
            J[:, row, 3 * i + 2] = 1.0
            row += 1
        return C, J

    return fn


def _noisy(model, sigma):
    def guesses(B, rng):
        return model.q0 + sigma * rng.normal(size=(B, len(model.q0)))

    return guesses


def problems(pkg=jaxmb):
    """The problems by key, their models built by ``pkg`` (jaxmb, or a copy of another revision
    of it: benchmarks/ab_solve.py)."""
    sc = pkg.models.slider_crank()
    ch10 = pkg.models.closed_chain(10)
    ch30 = pkg.models.closed_chain(30)
    return {
        "seed_task4": Problem("seed task 4", pkg.models.seed_task4(), 0.0, _task4_guesses,
                              _task4_np, (1,)),
        "slider_crank": Problem("slider-crank", sc, 0.0, _noisy(sc, 0.05), _slider_crank_np,
                                (2, 5, 8)),
        "chain10": Problem("closed loop of 10 links", ch10, 0.0, _noisy(ch10, 0.1),
                           _closed_chain_np(ch10.params), tuple(range(2, 30, 3))),
        "chain30": Problem("closed loop of 30 links", ch30, 0.0, _noisy(ch30, 0.1),
                           _closed_chain_np(ch30.params), tuple(range(2, 90, 3))),
    }
