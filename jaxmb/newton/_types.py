"""What a solve returns: the :class:`Status` of every guess and the :class:`Solution` pytree."""

from __future__ import annotations

import enum
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from .._validation import removed_field

__all__ = ["HANDOFF", "RUNNING", "Solution", "Status", "default_tolerances", "first_true"]

RUNNING = -1  # the status of a lane still iterating (never returned to a user)
HANDOFF = -2  # a lane that Newton passes give up on for Levenberg-Marquardt ones (internal)


class _StatusType(enum.EnumMeta):
    """Names a status's new spelling when an old one is asked for."""

    _RENAMED = {"MAX_ITERATIONS": "MAX_STEPS"}

    @staticmethod
    def _renamed(name):
        return (f"Status.{name} was renamed: use Status.{_StatusType._RENAMED[name]} (see "
                f"docs/changelog.md)")

    def __getattr__(cls, name):
        if name in _StatusType._RENAMED:
            raise AttributeError(_StatusType._renamed(name))
        parent = getattr(super(), "__getattr__", None)  # EnumType has one on Python 3.11
        if parent is None:
            raise AttributeError(name)
        return parent(name)

    def __getitem__(cls, name):
        if name in _StatusType._RENAMED:
            raise KeyError(_StatusType._renamed(name))
        return super().__getitem__(name)


class Status(enum.IntEnum, metaclass=_StatusType):
    """Outcome of one solve. ``Status(code).message`` says what to do about it."""

    CONVERGED = 0
    MAX_STEPS = 1
    SINGULAR_JACOBIAN = 2
    NONFINITE = 3
    LOCAL_MINIMUM = 4

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.CONVERGED: "converged: the residual norm is within atol + rtol * scale.",
    Status.MAX_STEPS: (
        "did not converge within max_steps steps: raise max_steps, try method='lm', "
        "or start closer to a solution."
    ),
    Status.SINGULAR_JACOBIAN: (
        "the constraint Jacobian C_q is singular at the last iterate (a locked or toggle "
        "position, redundant constraints in a square system, or a maximum or saddle point of "
        "|C|, where the globalised methods stop because the gradient of |C|^2 vanishes off a "
        "root): move the guess, or check the model with jaxmb.degrees_of_freedom."
    ),
    Status.NONFINITE: (
        "a NaN or inf appeared in q, C or C_q (q0 outside the domain of C, for instance "
        "sqrt of a negative number), or the rows of C_q sum past the largest float: check "
        "q0, the model's domain and its units."
    ),
    Status.LOCAL_MINIMUM: (
        "stopped at a local minimum of |C| that is not a root: there is no configuration "
        "near this guess. Try other guesses; if none assembles, the mechanism may not "
        "assemble with these parameters (check its dimensions)."
    ),
}


class Solution(NamedTuple):
    """Result of a solve; a pytree, so it passes through ``jit`` and ``vmap``.

    Attributes:
      q: the last iterate, shape ``(n,)`` (``(B, n)`` from :func:`jaxmb.solve_batch`). For a
        failed solve this is the last finite iterate.
      status: :class:`Status` code (int32).
      steps: number of updates taken (Newton steps and Levenberg-Marquardt passes).
      residual_norm: max-norm of C at ``q``.
      step_norm: max-norm of the last update.
    """

    q: Any
    status: Any
    steps: Any
    residual_norm: Any
    step_norm: Any

    @property
    def ok(self):
        """Boolean (array) per guess: ``status == Status.CONVERGED``."""
        return self.status == Status.CONVERGED

    converged = removed_field("Solution", "converged", "ok")
    iterations = removed_field("Solution", "iterations", "steps")

    def summary(self) -> str:
        """A readable account of how many solves converged and why the others failed.

        Runs eagerly (it reads the values).
        """
        status = np.asarray(self.status).reshape(-1)
        total = status.size
        counts = {s: int(np.sum(status == s)) for s in Status}
        word = "solve" if total == 1 else "solves"
        lines = [f"{counts[Status.CONVERGED]} of {total} {word} converged."]
        for s in Status:
            if s is not Status.CONVERGED and counts[s]:
                lines.append(f"{counts[s]} {s.name}: {s.message}")
        unknown = total - sum(counts.values())
        if unknown:
            lines.append(f"{unknown} with an unknown status code.")
        return "\n".join(lines)


def default_tolerances(dtype) -> tuple[float, float]:
    """Default ``(atol, rtol)`` for a dtype: both ``10 * eps``.

    float64: about 2.2e-15; float32: about 1.2e-6. A solve stops when
    ``max|C| <= atol + rtol * scale`` with ``scale = ||C_q||_inf * max(1, ||q||_inf)``, the size
    of the terms whose rounding the residual carries.

    Example::

        atol, rtol = jaxmb.default_tolerances(np.float32)    # about 1.2e-6 each
    """
    eps = float(jnp.finfo(dtype).eps)
    return 10 * eps, 10 * eps


def first_true(conditions, values, default):
    """Per lane, the value of the first true condition, else ``default``: ``jnp.select`` as a
    chain of selects (``jnp.select`` stacks the conditions and reduces them with an argmax,
    which XLA then computes again in every fusion that reads the result)."""
    out = default
    for c, v in zip(reversed(conditions), reversed(values), strict=True):
        out = jnp.where(c, v, out)
    return out
