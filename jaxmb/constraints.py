"""Constraint terms of kinematic analysis from one function C(q, t[, params]).

A user writes the constraint equations of a mechanism once, as a pure JAX function

    fn(q, t)            or    fn(q, t, params)

with ``q`` of shape ``(n,)``, ``t`` a scalar and ``params`` any pytree, returning shape ``(m,)``.
:class:`Constraints` derives every term of position, velocity and acceleration analysis from it
with forward-mode automatic differentiation (``jax.jvp`` / ``jax.jacfwd``): the results are exact
to rounding, and the second-order terms are directional derivatives, so no ``m x n x n`` Hessian
is ever built.

Convention: when ``params`` is ``None`` the function is called as ``fn(q, t)``; otherwise as
``fn(q, t, params)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

__all__ = ["Constraints", "as_constraints", "degrees_of_freedom"]


def _as_float_array(q):
    q = jnp.asarray(q)
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(jnp.result_type(float))
    return q


def _time_like(t, q):
    """``t`` as a scalar array of q's dtype, so tangents along t match it."""
    t = jnp.asarray(t)
    if t.ndim != 0:
        raise ValueError(f"t must be a scalar, got an array of shape {t.shape}")
    return t.astype(q.dtype)


class Constraints:
    """Every derivative term of the constraint equations C(q, t) from one function.

    Args:
      fn: ``fn(q, t)`` or ``fn(q, t, params)`` returning the constraint residuals, shape ``(m,)``.
      name: optional label used in error messages and reprs.

    All methods take ``params=None``; when given, it is passed to ``fn`` as the third argument.
    Every method is a pure function of its array arguments and works under ``jax.jit``,
    ``jax.vmap`` and ``jax.grad`` (with respect to ``q``, ``q_dot``, ``t`` and ``params``).

    Terms (n coordinates, m constraints):

    ==================================  ======================================  ==========
    method                              quantity                                shape
    ==================================  ======================================  ==========
    ``cons(q, t)``                      C                                       (m,)
    ``C_q(q, t)``                       dC/dq                                   (m, n)
    ``C_t(q, t)``                       dC/dt                                   (m,)
    ``C_qt(q, t)``                      d(C_t)/dq                               (m, n)
    ``C_tt(q, t)``                      d2C/dt2                                 (m,)
    ``quadratic_velocity_term``         (C_q q_dot)_q q_dot                     (m,)
    ``C_dot(q, q_dot, t)``              C_q q_dot + C_t                         (m,)
    ``C_ddot(q, q_dot, q_ddot, t)``     C_q q_ddot + (C_q q_dot)_q q_dot
                                        + 2 C_qt q_dot + C_tt                   (m,)
    ``velocity_rhs(q, t)``              nu = -C_t                               (m,)
    ``acceleration_rhs(q, q_dot, t)``   gamma = -(C_q q_dot)_q q_dot
                                        - 2 C_qt q_dot - C_tt                   (m,)
    ==================================  ======================================  ==========
    """

    def __init__(self, fn: Callable[..., Any], *, name: str | None = None):
        if isinstance(fn, Constraints):
            fn = fn.fn
        if not callable(fn):
            raise TypeError(f"Constraints expects a callable fn(q, t[, params]), got {type(fn)}")
        self.fn = fn
        self.name = name or getattr(fn, "__name__", "constraints")

    # Two wrappers of the same function are equal, so jit caches keyed on them are reused
    # when a user passes the same plain function again.
    def __eq__(self, other):
        return isinstance(other, Constraints) and other.fn is self.fn

    def __hash__(self):
        return hash((Constraints, id(self.fn)))

    def __repr__(self):
        return f"Constraints({self.name})"

    # -- evaluation ---------------------------------------------------------------------------

    def _call(self, q, t, params):
        out = self.fn(q, t) if params is None else self.fn(q, t, params)
        return jnp.asarray(out)

    def _bind(self, q, t):
        q = _as_float_array(q)
        return q, _time_like(t, q)

    def __call__(self, q, t=0.0, params=None):
        """C(q, t): the constraint residuals, shape (m,)."""
        q, t = self._bind(q, t)
        return self._call(q, t, params)

    # -- first derivatives --------------------------------------------------------------------

    def C_q(self, q, t=0.0, params=None):
        """The constraint Jacobian dC/dq, shape (m, n)."""
        q, t = self._bind(q, t)
        return jax.jacfwd(lambda q_: self._call(q_, t, params))(q)

    def C_t(self, q, t=0.0, params=None):
        """The explicit time derivative dC/dt at fixed q, shape (m,)."""
        q, t = self._bind(q, t)
        return self._dt(q, t, params)

    def _dt(self, q, t, params):
        one = jnp.ones_like(t)
        return jax.jvp(lambda t_: self._call(q, t_, params), (t,), (one,))[1]

    def C_dot(self, q, q_dot, t=0.0, params=None):
        """Total time derivative C_q q_dot + C_t, shape (m,)."""
        q, t = self._bind(q, t)
        q_dot = jnp.asarray(q_dot, q.dtype)
        return jax.jvp(lambda q_, t_: self._call(q_, t_, params), (q, t),
                       (q_dot, jnp.ones_like(t)))[1]

    def velocity_rhs(self, q, t=0.0, params=None):
        """Right-hand side of the velocity equations C_q q_dot = nu, with nu = -C_t."""
        return -self.C_t(q, t, params)

    # -- second derivatives -------------------------------------------------------------------

    def C_qt(self, q, t=0.0, params=None):
        """Mixed derivative d(C_t)/dq, shape (m, n)."""
        q, t = self._bind(q, t)
        return jax.jacfwd(lambda q_: self._dt(q_, t, params))(q)

    def C_tt(self, q, t=0.0, params=None):
        """Second explicit time derivative d2C/dt2 at fixed q, shape (m,)."""
        q, t = self._bind(q, t)
        one = jnp.ones_like(t)
        return jax.jvp(lambda t_: self._dt(q, t_, params), (t,), (one,))[1]

    def _second_directional(self, q, t, params, dq, dt):
        """d2/ds2 C(q + s dq, t + s dt) at s = 0, by a jvp of a jvp (no Hessian)."""

        def first(q_, t_):
            return jax.jvp(lambda a, b: self._call(a, b, params), (q_, t_), (dq, dt))[1]

        return jax.jvp(first, (q, t), (dq, dt))[1]

    def quadratic_velocity_term(self, q, q_dot, t=0.0, params=None):
        """(C_q q_dot)_q q_dot: the second derivative of C along q_dot at fixed t, shape (m,)."""
        q, t = self._bind(q, t)
        q_dot = jnp.asarray(q_dot, q.dtype)
        return self._second_directional(q, t, params, q_dot, jnp.zeros_like(t))

    def acceleration_rhs(self, q, q_dot, t=0.0, params=None):
        """gamma = -(C_q q_dot)_q q_dot - 2 C_qt q_dot - C_tt, shape (m,).

        This is minus the second derivative of C along the direction (q_dot, 1) in (q, t),
        computed with two nested jvps: a few evaluations of C, no Hessian.
        """
        q, t = self._bind(q, t)
        q_dot = jnp.asarray(q_dot, q.dtype)
        return -self._second_directional(q, t, params, q_dot, jnp.ones_like(t))

    def C_ddot(self, q, q_dot, q_ddot, t=0.0, params=None):
        """Second total time derivative C_q q_ddot - gamma, shape (m,)."""
        q, t = self._bind(q, t)
        q_dot = jnp.asarray(q_dot, q.dtype)
        q_ddot = jnp.asarray(q_ddot, q.dtype)
        jq = jax.jvp(lambda q_: self._call(q_, t, params), (q,), (q_ddot,))[1]
        return jq + self._second_directional(q, t, params, q_dot, jnp.ones_like(t))


def as_constraints(fn_or_cons) -> Constraints:
    """Wrap a plain function in :class:`Constraints` (a ``Constraints`` passes through)."""
    if isinstance(fn_or_cons, Constraints):
        return fn_or_cons
    return Constraints(fn_or_cons)


def degrees_of_freedom(fn_or_cons, q, t=0.0, params=None):
    """Degrees of freedom from the numerical rank of C_q at q.

    Returns ``(dof, rank, redundant)``: ``rank`` of the (m, n) Jacobian by SVD with the
    threshold ``max(m, n) * eps * sigma_max``, ``dof = n - rank`` and ``redundant = m - rank``
    (the number of constraint equations that repeat information of the others).
    Runs eagerly and returns Python ints.
    """
    import numpy as np

    cons = as_constraints(fn_or_cons)
    J = np.asarray(cons.C_q(q, t, params))
    m, n = J.shape
    s = np.linalg.svd(J, compute_uv=False)
    tol = max(m, n) * np.finfo(J.dtype).eps * (s[0] if s.size else 0.0)
    rank = int(np.sum(s > tol))
    return n - rank, rank, m - rank
