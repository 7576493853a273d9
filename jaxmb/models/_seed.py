"""The systems of the seed assignment (``shared/seed``), as jaxmb models."""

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
