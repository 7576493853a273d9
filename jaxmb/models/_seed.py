"""The systems of the course assignment jaxmb started from (see docs/seed.md), as models."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..constraints import Constraints
from ._model import Model


def _task3(q, t):
    x, y, z, phi1, phi2, phi3 = q
    return jnp.stack([
        x**2 + y + jnp.sqrt(z) + jnp.sin(phi1),
        x * y + x * z + y * jnp.sin(phi3) + t**3,
        jnp.sin(phi2) + x**1.5 + t,
    ])


_TASK3 = Constraints(_task3, name="seed_task3")


def seed_task3() -> Model:
    """The seed's task 3 system (eq. 11): three constraints in q = [x, y, z, phi1, phi2, phi3].

    C = [x^2 + y + sqrt(z) + sin(phi1),
         x y + x z + y sin(phi3) + t^3,
         sin(phi2) + x^(3/2) + t]

    C is real only for z > 0 and x >= 0 (C_q is unbounded as z -> 0). No parameters.
    The given q0 is a point inside that domain, not a solution.
    """
    return Model(_TASK3, np.array([1.0, 0.5, 2.0, 0.3, 0.2, 0.1]),
                 ("x", "y", "z", "phi1", "phi2", "phi3"), None,
                 "seed task 3: a 3-equation, 6-coordinate system with explicit time dependence")


def _task4(q, t, params):
    r, phi = q
    c, h = params["c"], params["h"]
    return jnp.stack([c**2 + h**2 - r**2, c * jnp.tan(phi) - h])


_TASK4 = Constraints(_task4, name="seed_task4")


def seed_task4(c: float = 3.0, h: float = 4.0) -> Model:
    """The seed's task 4 system (eqs. 15-16): q = [r, phi], params = {"c": c, "h": h}.

    C1 = c^2 + h^2 - r^2,  C2 = c tan(phi) - h.

    A point at horizontal distance c and height h seen at range r and elevation phi. The
    solutions are r = +-sqrt(c^2 + h^2) and phi = atan(h / c) + k pi; with the defaults
    (c = 3, h = 4) Newton from the seed's guess q0 = [4, pi/4] reaches r = 5,
    phi = atan(4/3) = 0.927295 rad.
    """
    return Model(_TASK4, np.array([4.0, np.pi / 4]), ("r", "phi"),
                 {"c": float(c), "h": float(h)},
                 "seed task 4: range r and elevation phi of the point (c, h)")


def seed_task3_closed_form(q, q_dot, q_ddot, t):
    """The report's hand-derived C_dot and C_ddot of task 3, with row 2 of C_ddot corrected.

    Row 2 of C_ddot is the corrected form (the report prints a stray parenthesis there).
    NumPy, float64; a reference to compare the autodiff terms with, not used by the engine.
    Returns ``(C_dot, C_ddot)``, each of shape (3,).
    """
    x, y, z, p1, p2, p3 = np.asarray(q, dtype=np.float64)
    xd, yd, zd, p1d, p2d, p3d = np.asarray(q_dot, dtype=np.float64)
    xdd, ydd, zdd, p1dd, p2dd, p3dd = np.asarray(q_ddot, dtype=np.float64)
    c_dot = np.array([
        yd + 2 * xd * x + p1d * np.cos(p1) + zd / (2 * np.sqrt(z)),
        3 * t**2 + xd * (y + z) + zd * x + yd * (x + np.sin(p3)) + p3d * y * np.cos(p3),
        p2d * np.cos(p2) + 3 * xd * np.sqrt(x) / 2 + 1,
    ])
    c_ddot = np.array([
        ydd - p1d**2 * np.sin(p1) + 2 * xdd * x + p1dd * np.cos(p1) + zdd / (2 * np.sqrt(z))
        + 2 * xd**2 - zd**2 / (4 * z**1.5),
        6 * t + x * (ydd + zdd) + xdd * (y + z) + ydd * np.sin(p3)
        + y * (p3dd * np.cos(p3) - p3d**2 * np.sin(p3)) + 2 * yd * p3d * np.cos(p3)
        + 2 * xd * yd + 2 * xd * zd,
        p2dd * np.cos(p2) - p2d**2 * np.sin(p2) + 3 * xdd * np.sqrt(x) / 2
        + 3 * xd**2 / (4 * np.sqrt(x)),
    ])
    return c_dot, c_ddot
