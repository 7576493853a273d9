"""Constraint terms of kinematic analysis from one function C(q, t[, params]).

A user writes the constraint equations of a mechanism once, as a pure JAX function

    fn(q, t)            or    fn(q, t, params)

with ``q`` of shape ``(n,)``, ``t`` a scalar and ``params`` any pytree, returning shape ``(m,)``.
:class:`Constraints` derives every term of position, velocity and acceleration analysis from it
by automatic differentiation: the results are exact to rounding, and the second-order terms are
directional derivatives (a ``jvp`` of a ``jvp``), so no ``m x n x n`` Hessian is ever built.

Convention: when ``params`` is ``None`` the function is called as ``fn(q, t)``; otherwise as
``fn(q, t, params)``.

Structural mistakes (``q`` not 1-D, ``fn`` returning a scalar or a 2-D array, ``fn`` taking the
wrong number of arguments) raise ``ValueError``/``TypeError`` when the function is traced, so
they surface under ``jit`` and ``vmap`` too. Problems with values (a NaN at some ``q``) never
raise under ``jit``; :meth:`Constraints.check` looks for them eagerly.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import math
import threading
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.extend.core as jcore
import jax.numpy as jnp
import numpy as np

from . import _compile
from ._validation import coordinates, float_array, is_traced, like, time_scalar

__all__ = ["BatchedTerm", "Constraints", "DegreesOfFreedom", "as_constraints", "degrees_of_freedom"]

_JACOBIAN_MODES = ("auto", "fwd", "rev")

# ``jacobian="auto"`` switches C_q and C_qt to reverse mode when m * _REV_FACTOR <= n: reverse
# mode costs m backward passes, each a few times dearer than one of the n forward passes.
_REV_FACTOR = 3


def _arity(fn):
    """(fewest, most) positional arguments fn accepts and its required keyword-only names.

    None when Python cannot tell (some builtins and C extensions); then nothing is checked.
    """
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return None
    lo, hi, kwonly = 0, 0, []
    for p in sig.parameters.values():
        if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD):
            hi += 1
            lo += p.default is p.empty
        elif p.kind is p.VAR_POSITIONAL:
            hi = math.inf
        elif p.kind is p.KEYWORD_ONLY and p.default is p.empty:
            kwonly.append(p.name)
    return lo, hi, tuple(kwonly), str(sig)


def jacobian_of(f, q, mode: str = "fwd", has_aux: bool = False):
    """The Jacobian of ``f`` (q (n,) -> (m,)) at q.

    ``mode``: "fwd" (``jax.jacfwd``, n forward passes), "rev" (``jax.jacrev``, m reverse passes)
    or "auto" (reverse mode, and forward mode when reverse mode cannot differentiate f: a
    ``lax.while_loop`` inside, or a ``custom_jvp`` that cannot be transposed; a genuine error
    in f raises again from forward mode). ``has_aux``: f returns (value, aux), and the result
    is (Jacobian, aux), as for ``jax.jacfwd``.
    """
    if mode == "fwd":
        return jax.jacfwd(f, has_aux=has_aux)(q)
    if mode == "rev":
        return jax.jacrev(f, has_aux=has_aux)(q)
    try:
        return jax.jacrev(f, has_aux=has_aux)(q)
    except (ValueError, TypeError, NotImplementedError):
        return jax.jacfwd(f, has_aux=has_aux)(q)


def _needs_forward_mode(method):
    """Turn JAX's error for a jvp through a ``jax.custom_vjp`` function into one that says
    which term needs forward mode and what to do instead."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except TypeError as err:
            if "forward-mode autodiff" not in str(err):
                raise
            raise TypeError(
                f"{method.__name__} of {self.name} needs forward-mode differentiation "
                f"(jax.jvp) of the constraint function, which it does not allow (it is, or "
                f"calls, a jax.custom_vjp function). C, C_q with Constraints(fn, "
                f"jacobian='rev'), solve and solve_batch work without it; for velocity and "
                f"acceleration terms give fn a jax.custom_jvp rule instead.") from None

    return wrapper


# ---------------------------------------------------------------------------------------------


class Constraints:
    """Every derivative term of the constraint equations C(q, t) from one function.

    Args:
      fn: ``fn(q, t)`` or ``fn(q, t, params)`` returning the constraint residuals, shape
        ``(m,)``, for ``q`` of shape ``(n,)`` and a scalar ``t``.
      name: optional label used in error messages and reprs.
      jacobian: how C_q and C_qt are formed: ``"fwd"`` (``jax.jacfwd``, n forward passes),
        ``"rev"`` (``jax.jacrev``, m reverse passes) or ``"auto"`` (the default: reverse mode
        when ``3 m <= n``, forward otherwise, and forward when reverse mode cannot
        differentiate fn, e.g. a ``lax.while_loop`` inside). The matrices agree to rounding.

    All methods take ``params=None``; when given, it is passed to ``fn`` as the third argument.
    Every method is a pure function of its array arguments and works under ``jax.jit``,
    ``jax.vmap`` (over ``q``, ``q_dot``, ``q_ddot``, ``t`` and ``params``) and ``jax.grad``.
    Methods take one configuration; batch with ``jax.vmap``, or with :meth:`batched`, which
    compiles a term over a batch itself.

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

    The second-order terms are second directional derivatives of C along ``(q_dot, 1)`` (or
    ``(q_dot, 0)``) in ``(q, t)``, taken with two nested ``jax.jvp``: gamma costs about four
    evaluations of C whatever n is.

    Example::

        def fn(q, t, params):
            x, y = q
            return jnp.stack([x**2 + y**2 - params["r"]**2, y - jnp.sin(t)])

        params = {"r": 1.0}
        cons = jaxmb.Constraints(fn).check(jnp.array([1.0, 0.0]), 0.0, params)  # eager check
        qs = jnp.array([[1.0, 0.0], [0.6, 0.8]])
        q_dots = jnp.array([[0.0, 1.0], [-0.8, 0.6]])
        gamma = jax.vmap(cons.acceleration_rhs, (0, 0, None, None))(qs, q_dots, 0.0, params)
    """

    def __init__(self, fn: Callable[..., Any], *, name: str | None = None,
                 jacobian: str = "auto"):
        if isinstance(fn, Constraints):
            fn = fn.fn
        if not callable(fn):
            raise TypeError(f"Constraints expects a callable fn(q, t[, params]), got {type(fn)}")
        if jacobian not in _JACOBIAN_MODES:
            raise ValueError(f"jacobian must be one of {_JACOBIAN_MODES}, got {jacobian!r}")
        self.fn = fn
        self.name = name or getattr(fn, "__name__", None) or type(fn).__name__
        self.jacobian = jacobian
        self._signature = _arity(fn)
        if self._signature is not None:
            lo, hi, kwonly, sig = self._signature
            if kwonly:
                raise TypeError(
                    f"constraint function {self.name}{sig} has required keyword-only "
                    f"arguments {list(kwonly)}; jaxmb calls fn(q, t) or fn(q, t, params)")
            if hi < 2 or lo > 3:
                raise TypeError(
                    f"constraint function {self.name}{sig} must take (q, t) or "
                    f"(q, t, params); it takes {_count(lo, hi)} positional arguments")

    # Two wrappers of the same function are equal, so jit caches keyed on them are reused
    # when a user passes the same plain function again.
    def __eq__(self, other):
        return (isinstance(other, Constraints) and other.fn is self.fn
                and other.jacobian == self.jacobian)

    def __hash__(self):
        return hash((Constraints, id(self.fn), self.jacobian))

    def __repr__(self):
        return f"Constraints({self.name})"

    # -- evaluation ---------------------------------------------------------------------------

    def _check_arguments(self, params):
        if self._signature is None:
            return
        lo, hi, _, sig = self._signature
        given = 2 if params is None else 3
        if lo <= given <= hi:
            return
        if params is None:
            raise TypeError(
                f"constraint function {self.name}{sig} needs params (it is called as "
                f"fn(q, t, params)), but params is None: pass params=...")
        raise TypeError(
            f"params were given, but constraint function {self.name}{sig} takes only "
            f"(q, t): define it as fn(q, t, params), or pass params=None")

    def _call(self, q, t, params):
        """fn(q, t[, params]) as a 1-D floating array, with structural checks (trace time);
        within :func:`replaying`, under a trace, the jaxpr of fn at these shapes replayed."""
        if getattr(_REPLAY, "depth", 0) and is_traced(q, t, params):
            out = self._replayed(q, t, params)
            if out is not None:
                return out
        return self._direct(q, t, params)

    def _replayed(self, q, t, params):
        """fn's jaxpr at the shapes of (q, t, params), traced once (``solvers.program``) and
        evaluated on them: binding its primitives costs a trace far less than running fn
        (jnp's wrappers, indexing), and a simulation traces C some twenty times under jvp
        and vmap. None where the jaxpr closes over a tracer of another trace."""
        from . import solvers  # (solvers imports this module; its program runs _direct)

        closed = solvers.program(self, q, t, params)
        if any(isinstance(c, jax.core.Tracer) for c in closed.consts):
            return None
        return jcore.jaxpr_as_fun(closed)(*jax.tree_util.tree_leaves((q, t, params)))[0]

    def _direct(self, q, t, params):
        if jnp.ndim(q) != 1:
            raise ValueError(f"q must be a 1-D array of shape (n,), got shape {jnp.shape(q)}")
        self._check_arguments(params)
        out = self.fn(q, t) if params is None else self.fn(q, t, params)
        try:
            out = jnp.asarray(out)
        except (TypeError, ValueError) as err:
            raise TypeError(
                f"constraint function {self.name} must return an array of shape (m,), "
                f"got {type(out).__name__} that is not an array: {err}") from None
        if out.ndim != 1:
            what = "a scalar (shape ())" if out.ndim == 0 else f"an array of shape {out.shape}"
            hint = ("wrap the equations as jnp.stack([...]) or jnp.atleast_1d(...)"
                    if out.ndim == 0 else "stack the equations into one vector, e.g. "
                    "jnp.concatenate([...]) or .reshape(-1)")
            raise ValueError(
                f"constraint function {self.name} must return a 1-D array of shape (m,), "
                f"got {what} for q of shape {q.shape}: {hint}")
        if not jnp.issubdtype(out.dtype, jnp.floating):
            raise TypeError(
                f"constraint function {self.name} must return a real floating-point array, "
                f"got dtype {out.dtype} (does it depend on q?)")
        return out

    def _bind(self, q, t):
        q = coordinates(q)
        return q, time_scalar(t, q.dtype)

    def _num_constraints(self, q, t, params):
        return jax.eval_shape(lambda q_: self._call(q_, t, params), q).shape[0]

    def _jacobian_mode(self, m: int, n: int) -> str:
        """How C_q of an (m, n) system is formed: "fwd", "rev", or "auto" (reverse mode with
        forward mode as fallback, see :func:`jacobian_of`), from ``self.jacobian``."""
        if self.jacobian != "auto":
            return self.jacobian
        return "auto" if m * _REV_FACTOR <= n else "fwd"

    def _jac(self, f, q, t, params):
        """Jacobian of f(q) (C or one of its derivatives) as ``self.jacobian`` asks."""
        return jacobian_of(f, q, self._jacobian_mode(self._num_constraints(q, t, params),
                                                     q.shape[0]))

    def __call__(self, q, t=0.0, params=None):
        """C(q, t): the constraint residuals, shape (m,)."""
        q, t = self._bind(q, t)
        return self._call(q, t, params)

    # -- first derivatives --------------------------------------------------------------------

    def C_q(self, q, t=0.0, params=None):
        """The constraint Jacobian dC/dq, shape (m, n)."""
        q, t = self._bind(q, t)
        return self._jac(lambda q_: self._call(q_, t, params), q, t, params)

    @_needs_forward_mode
    def C_t(self, q, t=0.0, params=None):
        """The explicit time derivative dC/dt at fixed q, shape (m,)."""
        q, t = self._bind(q, t)
        return self._dt(q, t, params)

    def _dt(self, q, t, params):
        return jax.jvp(lambda t_: self._call(q, t_, params), (t,), (jnp.ones_like(t),))[1]

    @_needs_forward_mode
    def C_dot(self, q, q_dot, t=0.0, params=None):
        """Total time derivative C_q q_dot + C_t, shape (m,) (one jvp)."""
        q, t = self._bind(q, t)
        q_dot = like(q_dot, q, "q_dot")
        return jax.jvp(lambda q_, t_: self._call(q_, t_, params), (q, t),
                       (q_dot, jnp.ones_like(t)))[1]

    def velocity_rhs(self, q, t=0.0, params=None):
        """Right-hand side of the velocity equations C_q q_dot = nu, with nu = -C_t."""
        return -self.C_t(q, t, params)

    # -- second derivatives -------------------------------------------------------------------

    @_needs_forward_mode
    def C_qt(self, q, t=0.0, params=None):
        """Mixed derivative d(C_t)/dq, shape (m, n)."""
        q, t = self._bind(q, t)
        return self._jac(lambda q_: self._dt(q_, t, params), q, t, params)

    @_needs_forward_mode
    def C_tt(self, q, t=0.0, params=None):
        """Second explicit time derivative d2C/dt2 at fixed q, shape (m,)."""
        q, t = self._bind(q, t)
        one = jnp.ones_like(t)
        return jax.jvp(lambda t_: self._dt(q, t_, params), (t,), (one,))[1]

    def _second(self, q, t, params, dq, dt, aq=None):
        """d2/ds2 C(q + s dq + s^2/2 aq, t + s dt) at s = 0, by a jvp of a jvp (no Hessian).

        The inner jvp is the directional derivative g(x, u) = C'(x) u; the outer one moves x
        along (dq, dt) and u along (aq, 0), giving C''(x)[v, v] + C'(x) a in one pass.
        """

        def inner(q_, t_, uq, ut):
            return jax.jvp(lambda a, b: self._call(a, b, params), (q_, t_), (uq, ut))[1]

        zero = jnp.zeros_like(t)
        if aq is None:
            return jax.jvp(lambda q_, t_: inner(q_, t_, dq, dt), (q, t), (dq, dt))[1]
        return jax.jvp(inner, (q, t, dq, dt), (dq, dt, aq, zero))[1]

    @_needs_forward_mode
    def quadratic_velocity_term(self, q, q_dot, t=0.0, params=None):
        """(C_q q_dot)_q q_dot: the second derivative of C along q_dot at fixed t, shape (m,)."""
        q, t = self._bind(q, t)
        q_dot = like(q_dot, q, "q_dot")
        return self._second(q, t, params, q_dot, jnp.zeros_like(t))

    @_needs_forward_mode
    def acceleration_rhs(self, q, q_dot, t=0.0, params=None):
        """gamma = -(C_q q_dot)_q q_dot - 2 C_qt q_dot - C_tt, shape (m,).

        This is minus the second derivative of C along the direction (q_dot, 1) in (q, t),
        computed with two nested jvps: a few evaluations of C, no Hessian.
        """
        q, t = self._bind(q, t)
        q_dot = like(q_dot, q, "q_dot")
        return -self._second(q, t, params, q_dot, jnp.ones_like(t))

    @_needs_forward_mode
    def C_ddot(self, q, q_dot, q_ddot, t=0.0, params=None):
        """Second total time derivative C_q q_ddot - gamma, shape (m,) (one nested jvp)."""
        q, t = self._bind(q, t)
        q_dot = like(q_dot, q, "q_dot")
        q_ddot = like(q_ddot, q, "q_ddot")
        return self._second(q, t, params, q_dot, jnp.ones_like(t), q_ddot)

    # -- eager validation ---------------------------------------------------------------------

    def check(self, q, t=0.0, params=None, *, m: int | None = None):
        """Evaluate C, C_q and C_t at one configuration and raise if anything is wrong.

        Runs eagerly (not under ``jit``), so it can read values: call it once on a model's
        initial guess. It raises ``ValueError`` naming the offending rows (constraint equations)
        and columns (coordinates) when

        - ``q``, ``t`` or ``params`` contain NaN or inf;
        - fn returns a shape other than ``(m,)`` (a scalar, a 2-D array, or, when ``m`` is
          given, the wrong number of equations);
        - fn returns a floating dtype other than q's (float32 from a float64 q silently loses
          precision);
        - C, C_q or C_t is not finite at q (for instance sqrt(z) at z < 0 gives NaN, and at
          z = 0 an infinite derivative).

        Structural errors (wrong number of arguments, q not 1-D, an integer or complex
        result) raise ``TypeError``/``ValueError`` as they would under ``jit``. Returns
        ``self``, so ``cons = Constraints(fn).check(q0)`` reads naturally.
        """
        if is_traced((q, t, params)):
            raise TypeError(
                f"{self!r}.check reads values, so it runs eagerly: call it outside jax.jit / "
                "jax.vmap / jax.grad (under jit, failures show up as a Newton Status instead)")
        q, t = self._bind(q, t)
        qv = np.asarray(q)
        if not np.all(np.isfinite(qv)):
            raise ValueError(f"{self.name}: q has non-finite entries at coordinates "
                             f"{_indices(~np.isfinite(qv))}: {qv}")
        if not np.isfinite(float(t)):
            raise ValueError(f"{self.name}: t is not finite: {float(t)}")
        for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
            arr = np.asarray(leaf)
            if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
                raise ValueError(f"{self.name}: params{jax.tree_util.keystr(path)} is not "
                                 f"finite: {arr}")

        c = self._call(q, t, params)
        if m is not None and c.shape != (m,):
            raise ValueError(f"constraint function {self.name} returned shape {c.shape}, "
                             f"expected ({m},) ({m} constraint equations)")
        if c.dtype != q.dtype:
            raise ValueError(
                f"constraint function {self.name} returned dtype {c.dtype} for q of dtype "
                f"{q.dtype}: a constant or cast inside fn changes the precision; build "
                f"constants with q.dtype (e.g. jnp.asarray(c, q.dtype))")
        cv = np.asarray(c)
        bad = ~np.isfinite(cv)
        if bad.any():
            rows = np.flatnonzero(bad)
            vals = ", ".join(f"C[{i}] = {cv[i]}" for i in rows)
            raise ValueError(
                f"constraint function {self.name} is not finite at q = {qv}, t = {float(t)}: "
                f"rows {rows.tolist()} ({vals}); is q inside the domain of C (square roots, "
                f"logs and fractional powers need non-negative or positive arguments)?")

        def f(q_):
            return self._call(q_, t, params)

        badJ = ~np.isfinite(np.asarray(jax.jacfwd(f)(q)))
        if badJ.any():
            # Forward mode smears an infinite partial over its whole row (inf * 0 = nan in
            # the other columns' tangents); reverse mode keeps it to the columns it comes from.
            try:
                badJ_rev = ~np.isfinite(np.asarray(jax.jacrev(f)(q)))
            except Exception:  # a fn reverse mode cannot differentiate: keep forward's mask
                badJ_rev = badJ
            both = badJ & badJ_rev
            badJ = np.where(both.any(axis=1, keepdims=True), both, badJ)
            rows = np.flatnonzero(badJ.any(axis=1))
            where = "; ".join(f"row {i}: columns {np.flatnonzero(badJ[i]).tolist()}"
                              for i in rows)
            raise ValueError(
                f"the Jacobian C_q of {self.name} is not finite at q = {qv}, t = {float(t)}: "
                f"{where} (C is finite there, so q is on the boundary of its domain, e.g. "
                f"sqrt(z) at z = 0, or a derivative blows up); move q inside the domain")
        ct = np.asarray(self._dt(q, t, params))
        badt = ~np.isfinite(ct)
        if badt.any():
            raise ValueError(
                f"the time derivative C_t of {self.name} is not finite at t = {float(t)}: "
                f"rows {np.flatnonzero(badt).tolist()}")
        return self

    # -- many states at once ------------------------------------------------------------------

    def batched(self, term: str = "acceleration_rhs", *, batch_axis: int = 0) -> BatchedTerm:
        """One term evaluated at a batch of states, in one compiled call.

        ``cons.batched("acceleration_rhs")(qs, q_dots, ts, params)`` is
        ``jax.jit(jax.vmap(cons.acceleration_rhs))`` over the leading axis of ``qs`` (B, n),
        of ``q_dots`` (B, n) and of ``ts`` (a scalar is shared by all states); ``params`` are
        shared. It returns the term for every state, with the batch as the leading axis.

        ``batch_axis=-1`` takes states as columns instead: ``qs`` of shape (n, B), and the
        batch as the last axis of the result ((m, B), or (m, n, B) for C_q). Which layout is
        faster depends on the function (``benchmarks/derivatives.py`` times both); pick the
        layout your data is in, since a transpose to the other costs a pass over the batch.

        Equal constraints (the same function) share the compiled program. Under a
        transformation (inside a user's ``jit``, ``vmap`` or ``grad``) it inlines into the
        caller and is differentiable like the plain ``vmap``.

        ``term`` names any of the methods in the class docstring's table (``"C"`` for C
        itself). The callable takes the method's own arguments and keywords.
        """
        if batch_axis not in (0, 1, -1):
            raise ValueError(f"batched: batch_axis must be 0 (states as rows, (B, n)) or -1 "
                             f"(states as columns, (n, B)), got {batch_axis!r}")
        return BatchedTerm(self, term, 0 if batch_axis == 0 else -1)


# per-state vectors each term takes after q
_BATCH_TERMS = {"C": 0, "C_q": 0, "C_t": 0, "C_qt": 0, "C_tt": 0, "velocity_rhs": 0,
                "C_dot": 1, "quadratic_velocity_term": 1, "acceleration_rhs": 1, "C_ddot": 2}


class BatchedTerm:
    """A term of :class:`Constraints` over a batch of states: see :meth:`Constraints.batched`."""

    def __init__(self, cons: Constraints, term: str, batch_axis: int = 0):
        if term not in _BATCH_TERMS:
            raise ValueError(f"batched: unknown term {term!r}; choose one of "
                             f"{sorted(_BATCH_TERMS)}")
        self.constraints, self.term, self.batch_axis = cons, term, batch_axis
        self._method = cons.__call__ if term == "C" else getattr(cons, term)
        self._signature = inspect.signature(self._method)
        self._vectors = _BATCH_TERMS[term]

    def __repr__(self):
        layout = "" if self.batch_axis == 0 else ", batch_axis=-1"
        return f"BatchedTerm({self.constraints.name}, {self.term!r}{layout})"

    def __call__(self, q, *args, **kwargs):
        try:
            bound = self._signature.bind(q, *args, **kwargs)
        except TypeError as err:
            raise TypeError(f"batched {self.term}: {err}; it takes the arguments of "
                            f"{self.constraints.name}.{self.term}{self._signature}") from None
        bound.apply_defaults()
        values = list(bound.arguments.values())
        q = _batch_array(values[0], "q")
        layout = "(B, n)" if self.batch_axis == 0 else "(n, B) (batch_axis=-1)"
        if q.ndim != 2:
            raise ValueError(f"batched {self.term}: q must have shape {layout}, a batch of "
                             f"configurations, got shape {q.shape}; for one configuration "
                             f"call {self.constraints.name}.{self.term} itself")
        B = q.shape[self.batch_axis]
        names = list(bound.arguments)
        vectors = []
        for name, v in zip(names[1:1 + self._vectors], values[1:1 + self._vectors], strict=True):
            v = _batch_array(v, name, q.dtype)
            if v.shape != q.shape:
                raise ValueError(f"batched {self.term}: {name} must have the shape of q, "
                                 f"{q.shape}, got {v.shape}")
            vectors.append(v)
        t, params = values[1 + self._vectors:]
        t = _batch_array(t, "t", q.dtype)
        if t.ndim == 0:
            t = jnp.broadcast_to(t, (B,))
        elif t.shape != (B,):
            raise ValueError(f"batched {self.term}: t must be a scalar or have shape "
                             f"({B},), one time per state, got shape {t.shape}")
        return _batched_kernel(self.constraints, self.term, self.batch_axis, q, *vectors, t,
                               params)


def _batch_array(x, name, dtype=None):
    """x as a floating array (of ``dtype`` if given), without a dispatch when it already is one:
    this runs on every call of a batched term."""
    if not (isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating)):
        x = float_array(x, name)
    return x if dtype is None or x.dtype == dtype else x.astype(dtype)


@_compile.kernel(static_argnames=("cons", "term", "batch_axis"))
def _batched_kernel(cons, term, batch_axis, q, *args):
    """``term`` of ``cons`` under ``jax.vmap`` over the states of ``q`` and of the per-state
    vectors and times in ``args`` (the last of which, params, is shared)."""
    method = cons.__call__ if term == "C" else getattr(cons, term)
    in_axes = (batch_axis,) * (1 + _BATCH_TERMS[term]) + (0, None)
    return jax.vmap(method, in_axes=in_axes, out_axes=batch_axis)(q, *args)


def _count(lo, hi):
    if hi == math.inf:
        return f"at least {lo}"
    return str(lo) if lo == hi else f"{lo} to {hi}"


def _indices(mask):
    return np.flatnonzero(mask).tolist()


def as_constraints(fn_or_cons) -> Constraints:
    """Wrap a plain function in :class:`Constraints` (a ``Constraints`` passes through)."""
    if isinstance(fn_or_cons, Constraints):
        return fn_or_cons
    return Constraints(fn_or_cons)


class DegreesOfFreedom(NamedTuple):
    """Result of :func:`degrees_of_freedom`; unpacks as ``dof, rank, redundant``."""

    dof: Any
    """n - rank: how many coordinates stay free once the constraints hold."""
    rank: Any
    """numerical rank of C_q."""
    redundant: Any
    """m - rank: equations that repeat information of the others."""

    @property
    def ok(self):
        """Boolean: C_q was finite at q, so the counts mean something (else all three are -1)."""
        return self.rank >= 0

    def summary(self) -> str:
        """A readable account (eagerly: it reads the values)."""
        if not np.all(np.asarray(self.ok)):
            return "C_q is not finite at q: no rank (check the model with Constraints.check)."
        if np.ndim(self.dof):
            return f"{np.size(self.dof)} configurations: dof {np.asarray(self.dof).tolist()}."
        return (f"{int(self.dof)} degree(s) of freedom: rank {int(self.rank)}, "
                f"{int(self.redundant)} redundant equation(s).")


_REPLAY = threading.local()  # depth: how many replaying() this thread is within


@contextlib.contextmanager
def replaying():
    """Within: constraint functions called under a trace are replayed from their jaxprs (see
    ``Constraints._replayed``); what a simulation's program enters (the ``replay`` device)."""
    depth = getattr(_REPLAY, "depth", 0)
    _REPLAY.depth = depth + 1
    try:
        yield
    finally:
        _REPLAY.depth = depth


@_compile.kernel(static_argnames=("cons",))
def _jacobian_jit(cons, q, t, params):
    return cons.C_q(q, t, params)


def dependent_rows(cons: Constraints, q, t, params) -> int:
    """``degrees_of_freedom(cons, q, t, params).redundant`` for a concrete q, with the singular
    values computed by NumPy on the host (XLA's SVD costs a fresh process about 0.3 s to
    compile; this compiles C_q alone); -1 where C_q is not finite."""
    q = coordinates(q)
    J = np.asarray(_jacobian_jit(cons, q, time_scalar(t, q.dtype), params))
    m, n = J.shape
    if not m or not n:
        return 0
    if not np.all(np.isfinite(J)):
        return -1
    s = np.linalg.svd(J, compute_uv=False)
    return int(m - np.sum(s > _rank_tolerance(m, n, J.dtype, None) * s[0]))


def _rank_tolerance(m, n, dtype, rtol):
    """The relative singular value below which :func:`degrees_of_freedom` counts no rank."""
    return max(m, n) * float(jnp.finfo(dtype).eps) if rtol is None else rtol


@_compile.kernel(static_argnames=("cons",))
def _dof_jit(cons, q, t, params, rtol):
    J = cons.C_q(q, t, params)
    m, n = J.shape
    minus_one = jnp.int32(-1)
    if not m or not n:
        rank = jnp.zeros((), jnp.int32)
        return DegreesOfFreedom(jnp.int32(n) - rank, rank, jnp.int32(m) - rank)
    finite = jnp.all(jnp.isfinite(J))
    s = jnp.linalg.svd(jnp.where(finite, J, 0.0), compute_uv=False)
    rank = jnp.sum(s > _rank_tolerance(m, n, J.dtype, rtol) * s[0]).astype(jnp.int32)
    return DegreesOfFreedom(jnp.where(finite, n - rank, minus_one),
                            jnp.where(finite, rank, minus_one),
                            jnp.where(finite, m - rank, minus_one))


def degrees_of_freedom(fn_or_cons, q, t=0.0, params=None, *, rtol=None) -> DegreesOfFreedom:
    """Degrees of freedom from the numerical rank of C_q at q.

    Returns ``DegreesOfFreedom(dof, rank, redundant)`` (a NamedTuple of int32 scalars, so
    ``dof, rank, redundant = degrees_of_freedom(...)`` works): the ``rank`` of the (m, n)
    Jacobian from its singular values, counting those above ``rtol * sigma_max`` with
    ``rtol = max(m, n) * eps`` of the dtype by default (float64: about 1e-15 per row; float32:
    about 1e-7), ``dof = n - rank`` and ``redundant = m - rank``, the number of constraint
    equations that repeat information of the others (a closed planar loop written with
    spatial joints, say). Where C_q is not finite at q all three are -1 (check the model
    with ``Constraints.check``).

    The rank is local: it is that of C_q at this q. Evaluate it at a consistent (assembled)
    configuration, not at an arbitrary guess, where a toggle position can lower it.

    The same types and values eagerly and under ``jit``/``vmap``; ``int(dof.dof)`` gives a
    Python int.

    Example::

        m = jaxmb.models.four_bar()
        dof, rank, redundant = jaxmb.degrees_of_freedom(m.constraints, m.q0, 0.0, m.params)
    """
    cons = as_constraints(fn_or_cons)
    q = coordinates(q)
    return _dof_jit(cons, q, time_scalar(t, q.dtype), params, rtol)
