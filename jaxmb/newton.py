"""Newton-Raphson position analysis: solve C(q, t) = 0 for q, one guess or many.

The kernel is a ``lax.while_loop`` written for one guess; batches come from ``jax.vmap``.
Every guess ends with an honest :class:`Status`; a NaN never counts as converged, and a guess
that fails keeps its last finite iterate without touching any other guess of the batch.

Differentiation: the solved ``q`` is differentiable with respect to ``t`` and ``params`` through
the implicit function theorem (``jax.lax.custom_root``): one linear solve with C_q at the
solution, never back-propagation through the iterations.
"""

from __future__ import annotations

import enum
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .constraints import Constraints, as_constraints

__all__ = ["Status", "Solution", "solve", "solve_batch", "unique_solutions", "default_tolerances"]

_RUNNING = -1


class Status(enum.IntEnum):
    """Outcome of one Newton solve. ``Status(code).message`` says what to do about it."""

    CONVERGED = 0
    MAX_ITERATIONS = 1
    SINGULAR_JACOBIAN = 2
    NONFINITE = 3

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.CONVERGED: "converged: the residual norm is within atol + rtol * scale.",
    Status.MAX_ITERATIONS: (
        "did not converge within max_iter iterations: raise max_iter, try damped=True, "
        "or start closer to a solution."
    ),
    Status.SINGULAR_JACOBIAN: (
        "the constraint Jacobian C_q is singular at the last iterate (a locked or toggle "
        "position, or redundant constraints in a square system): move the guess, or check the "
        "model with jaxmb.degrees_of_freedom."
    ),
    Status.NONFINITE: (
        "a NaN or inf appeared in q, C or C_q (q0 outside the domain of C, for instance "
        "sqrt of a negative number): check q0 and the model's domain."
    ),
}


class Solution(NamedTuple):
    """Result of a Newton solve; a pytree, so it passes through ``jit`` and ``vmap``.

    Attributes:
      q: the last iterate, shape ``(n,)`` (``(B, n)`` from :func:`solve_batch`). For a failed
        solve this is the last finite iterate.
      status: :class:`Status` code (int32).
      iterations: number of Newton updates taken.
      residual_norm: max-norm of C at ``q``.
      step_norm: max-norm of the last Newton update.
    """

    q: Any
    status: Any
    iterations: Any
    residual_norm: Any
    step_norm: Any

    @property
    def converged(self):
        """Boolean (array): ``status == Status.CONVERGED``."""
        return self.status == Status.CONVERGED

    def summary(self) -> str:
        """A readable account of how many solves converged and why the others failed.

        Runs eagerly (it reads the values).
        """
        status = np.asarray(self.status).reshape(-1)
        total = status.size
        lines = []
        counts = {s: int(np.sum(status == s)) for s in Status}
        word = "solve" if total == 1 else "solves"
        lines.append(f"{counts[Status.CONVERGED]} of {total} {word} converged.")
        for s in Status:
            if s is Status.CONVERGED or counts[s] == 0:
                continue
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
    """
    eps = float(jnp.finfo(dtype).eps)
    return 10 * eps, 10 * eps


# --------------------------------------------------------------------------------------------
# linear algebra of one Newton step


def _safe_reciprocal(x):
    nonzero = x > 0
    return jnp.where(nonzero, 1.0 / jnp.where(nonzero, x, 1.0), 0.0)


def _step_square(J, r):
    """Solve J dq = -r by LU with partial pivoting; flag a numerically singular J.

    Rows and columns are first scaled to unit max-norm, so the singularity test does not depend
    on the units of the equations or of the coordinates (a badly scaled but regular Jacobian is
    not reported singular). A zero row or column is singular by definition.
    """
    n = J.shape[0]
    eps = jnp.finfo(J.dtype).eps
    row = _safe_reciprocal(jnp.max(jnp.abs(J), axis=1))
    Jr = J * row[:, None]
    col = _safe_reciprocal(jnp.max(jnp.abs(Jr), axis=0))
    Js = Jr * col[None, :]
    lu, piv = jax.scipy.linalg.lu_factor(Js)
    pivots = jnp.abs(jnp.diagonal(lu))
    singular = ~(jnp.min(pivots) > n * eps)
    # Keep the solve well defined on singular matrices so no inf/NaN leaks into other lanes.
    safe_lu = jnp.where(singular, jnp.eye(n, dtype=J.dtype), lu)
    y = jax.scipy.linalg.lu_solve((safe_lu, piv), -r * row)
    dq = y * col
    return jnp.where(singular, jnp.zeros_like(dq), dq), singular


def _step_lstsq(J, r, tol):
    """Least-squares / minimum-norm step -pinv(J) r by SVD with a dtype-aware cut-off.

    For m > n this is a Gauss-Newton step, for m < n the minimum-norm step. The Jacobian counts
    as singular only when it is rank deficient *and* the linearised equations J dq = -r cannot
    be met (the step leaves a residual above the tolerance).
    """
    m, n = J.shape
    eps = jnp.finfo(J.dtype).eps
    U, s, Vt = jnp.linalg.svd(J, full_matrices=False)
    cutoff = max(m, n) * eps * s[0]
    keep = s > cutoff
    s_inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
    dq = -(Vt.T @ (s_inv * (U.T @ r)))
    rank_deficient = jnp.sum(keep) < min(m, n)
    lin_res = jnp.max(jnp.abs(J @ dq + r))
    singular = rank_deficient & ~(lin_res <= tol)
    return jnp.where(singular, jnp.zeros_like(dq), dq), singular


def _newton_step(J, r, tol):
    m, n = J.shape
    if m == n:
        return _step_square(J, r)
    return _step_lstsq(J, r, tol)


# --------------------------------------------------------------------------------------------
# the kernel


class _State(NamedTuple):
    q: Any  # current iterate
    q_prev: Any  # the iterate before it (q0 at the start)
    k: Any
    status: Any
    residual_norm: Any
    step_norm: Any


def _inf_norm(x):
    return jnp.max(jnp.abs(x)) if x.size else jnp.zeros((), x.dtype)


def _init_state(q0):
    zero = jnp.zeros((), q0.dtype)
    return _State(q0, q0, jnp.zeros((), jnp.int32), jnp.full((), _RUNNING, jnp.int32),
                  jnp.full((), jnp.inf, q0.dtype), zero)


_ARMIJO = 1e-4  # sufficient-decrease constant of the line search
_MAX_HALVINGS = 12  # smallest step fraction 2**-12


def _backtrack(f, q, r, dq):
    """Damped update q + alpha dq, halving alpha until ||C||^2 decreases enough (Armijo).

    Along a Newton direction the slope of ||C||^2 / 2 is -||C||^2, so alpha is accepted when
    ||C(q + alpha dq)||^2 <= (1 - 2 c alpha) ||C(q)||^2. A non-finite trial counts as a failure.
    When no fraction down to 2**-12 is accepted, the smallest one is taken.
    """
    f0 = jnp.sum(r * r)

    def merit(alpha):
        rt = f(q + alpha * dq)
        v = jnp.sum(rt * rt)
        return jnp.where(jnp.isfinite(v), v, jnp.inf)

    def cond(carry):
        alpha, value, i = carry
        return (value > (1.0 - 2.0 * _ARMIJO * alpha) * f0) & (i < _MAX_HALVINGS)

    def body(carry):
        alpha, _, i = carry
        alpha = alpha * 0.5
        return alpha, merit(alpha), i + 1

    one = jnp.ones((), q.dtype)
    alpha, _, _ = jax.lax.while_loop(cond, body, (one, merit(one), jnp.zeros((), jnp.int32)))
    return q + alpha * dq


def _newton_body(f, atol, rtol, max_iter, damped, state: _State) -> _State:
    """One Newton iteration: evaluate at q_k, decide whether to stop, otherwise update."""
    q = state.q
    r = f(q)
    J = jax.jacfwd(f)(q)
    rnorm = _inf_norm(r)
    finite = jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(J))
    scale = jnp.max(jnp.sum(jnp.abs(J), axis=1)) * jnp.maximum(1.0, _inf_norm(q))
    tol = atol + rtol * scale
    converged = finite & (rnorm <= tol)
    out_of_iters = state.k >= max_iter

    dq, singular = _newton_step(J, jnp.where(finite, r, 0.0), tol)
    if damped:
        q_new = _backtrack(f, q, r, dq)
    else:
        q_new = q + dq
    step_ok = jnp.all(jnp.isfinite(q_new))

    status = jnp.where(
        ~finite, Status.NONFINITE,
        jnp.where(converged, Status.CONVERGED,
                  jnp.where(out_of_iters, Status.MAX_ITERATIONS,
                            jnp.where(singular, Status.SINGULAR_JACOBIAN,
                                      jnp.where(step_ok, _RUNNING, Status.NONFINITE)))))
    status = status.astype(jnp.int32)
    update = status == _RUNNING
    # When C or C_q is not finite at q_k, q_k is no use to anyone: hand back q_{k-1}, the last
    # iterate where both were finite, with its residual norm (inf if q0 itself is bad).
    back = ~finite
    return _State(
        q=jnp.where(update, q_new, jnp.where(back, state.q_prev, q)),
        q_prev=q,
        k=state.k + update.astype(jnp.int32),
        status=status,
        residual_norm=jnp.where(finite, rnorm, state.residual_norm),
        step_norm=jnp.where(update, _inf_norm(dq), state.step_norm),
    )


def _newton_loop(f, q0, atol, rtol, max_iter, damped=False):
    body = functools.partial(_newton_body, f, atol, rtol, max_iter, damped)
    state = jax.lax.while_loop(lambda s: s.status == _RUNNING, body, _init_state(q0))
    return state


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _implicit(cons: Constraints, q_star, t, params):
    """Identity on a solved ``q_star`` that carries the implicit-function-theorem tangent.

    With C(q*(t, p), t, p) = 0, the tangent is dq* = -pinv(C_q) (C_t dt + C_p dp): one linear
    solve with the Jacobian at the solution (LU for square systems, least squares otherwise),
    linear in (dt, dp), so reverse mode (``jax.grad``) works too.
    """
    return q_star


@_implicit.defjvp
def _implicit_jvp(cons, primals, tangents):
    q_star, t, params = primals
    _, t_dot, params_dot = tangents
    q_star = jax.lax.stop_gradient(q_star)

    def c_of(t_, p_):
        return cons._call(q_star, t_, p_)

    _, rhs = jax.jvp(c_of, (t, params), (t_dot, params_dot))
    J = jax.jacfwd(lambda q: cons._call(q, t, params))(q_star)
    m, n = J.shape
    dq = jnp.linalg.solve(J, -rhs) if m == n else -(jnp.linalg.pinv(J) @ rhs)
    return q_star, dq


def _solve_core(cons: Constraints, q0, t, params, atol, rtol, max_iter, damped=False):
    """Newton solve of one guess; the returned q is differentiable by :func:`_implicit`."""
    q0, t_, params_ = jax.lax.stop_gradient((q0, t, params))

    def f(q):
        return cons._call(q, t_, params_)

    st = _newton_loop(f, q0, atol, rtol, max_iter, damped)
    q = _implicit(cons, st.q, t, params)
    return Solution(q, st.status, st.k, st.residual_norm, st.step_norm)


def _resolve_tolerances(dtype, atol, rtol):
    da, dr = default_tolerances(dtype)
    atol = da if atol is None else atol
    rtol = dr if rtol is None else rtol
    return jnp.asarray(atol, dtype), jnp.asarray(rtol, dtype)


@functools.partial(jax.jit, static_argnames=("cons", "max_iter", "damped"))
def _solve_jit(cons, q0, t, params, atol, rtol, max_iter, damped):
    atol, rtol = _resolve_tolerances(q0.dtype, atol, rtol)
    return _solve_core(cons, q0, t, params, atol, rtol, max_iter, damped)


@functools.partial(jax.jit, static_argnames=("cons", "max_iter", "damped"))
def _solve_batch_jit(cons, q0s, t, params, atol, rtol, max_iter, damped):
    atol, rtol = _resolve_tolerances(q0s.dtype, atol, rtol)

    def one(q0):
        return _solve_core(cons, q0, t, params, atol, rtol, max_iter, damped)

    return jax.vmap(one)(q0s)


# --------------------------------------------------------------------------------------------
# public API


def _prepare(q0, batched: bool):
    q0 = jnp.asarray(q0)
    if not jnp.issubdtype(q0.dtype, jnp.floating):
        q0 = q0.astype(jnp.result_type(float))
    want = 2 if batched else 1
    if q0.ndim != want:
        shape = "(B, n)" if batched else "(n,)"
        raise ValueError(f"q0{'s' if batched else ''} must have shape {shape}, got {q0.shape}")
    return q0


def _check_max_iter(max_iter):
    if not isinstance(max_iter, (int, np.integer)) or isinstance(max_iter, bool) or max_iter < 0:
        raise ValueError(f"max_iter must be a non-negative int, got {max_iter!r}")
    return int(max_iter)


def _check_tolerances(atol, rtol):
    for name, v in (("atol", atol), ("rtol", rtol)):
        if v is not None and isinstance(v, (int, float, np.floating, np.integer)) and not v >= 0:
            raise ValueError(f"{name} must be a number >= 0 or None, got {v!r}")
    return atol, rtol


def _time_array(t, dtype):
    t = jnp.asarray(t)
    if t.ndim != 0:
        raise ValueError(f"t must be a scalar, got shape {t.shape}")
    return t.astype(dtype)


def solve(fn_or_cons, q0, t=0.0, params=None, *, atol=None, rtol=None, max_iter: int = 50,
          damped: bool = False):
    """Solve C(q, t[, params]) = 0 for q by Newton-Raphson from one initial guess.

    Args:
      fn_or_cons: ``fn(q, t)`` / ``fn(q, t, params)`` or a :class:`jaxmb.Constraints`.
      q0: initial guess, shape ``(n,)``; its dtype sets the precision.
      t: time (scalar).
      params: pytree passed to ``fn`` as the third argument (omit for ``fn(q, t)``).
      atol, rtol: stop when ``max|C| <= atol + rtol * ||C_q||_inf * max(1, ||q||_inf)``.
        ``None`` uses :func:`default_tolerances` of q0's dtype.
      max_iter: maximum number of Newton updates.
      damped: backtrack each step on ||C||^2 (Armijo halving, at most 12 halvings). Rescues
        guesses where plain Newton cycles or overshoots (near toggle positions, or across the
        poles of tan); costs extra evaluations of C per iteration. Off by default.

    Returns:
      :class:`Solution`. Square systems (m = n) take LU steps; m > n takes least-squares
      (Gauss-Newton) steps and m < n minimum-norm steps.

    Jit-compiled; also works inside user ``jit``/``vmap``, and ``jax.grad``/``jax.jacfwd`` of
    ``sol.q`` with respect to ``t`` and ``params`` follow the implicit function theorem.
    Gradients are meaningful only where ``sol.converged``.
    """
    cons = as_constraints(fn_or_cons)
    q0 = _prepare(q0, batched=False)
    max_iter = _check_max_iter(max_iter)
    atol, rtol = _check_tolerances(atol, rtol)
    return _solve_jit(cons, q0, _time_array(t, q0.dtype), params, atol, rtol, max_iter,
                      bool(damped))


def solve_batch(fn_or_cons, q0s, t=0.0, params=None, *, atol=None, rtol=None,
                max_iter: int = 50, damped: bool = False):
    """Solve C(q, t) = 0 from many initial guesses ``q0s`` of shape ``(B, n)``.

    ``t`` and ``params`` are shared by all guesses (``jax.vmap`` :func:`solve` to batch them
    too). Returns a :class:`Solution` whose fields have the batch as their leading axis; every
    guess has its own status, and a failed guess never changes the result of another.
    """
    cons = as_constraints(fn_or_cons)
    q0s = _prepare(q0s, batched=True)
    max_iter = _check_max_iter(max_iter)
    atol, rtol = _check_tolerances(atol, rtol)
    return _solve_batch_jit(cons, q0s, _time_array(t, q0s.dtype), params, atol, rtol, max_iter,
                            bool(damped))


def unique_solutions(sols: Solution, tol: float = 1e-6, angles=None):
    """The distinct converged configurations of a batch, and how many guesses reached each.

    Args:
      sols: a batched :class:`Solution` (from :func:`solve_batch`).
      tol: two configurations are the same when every coordinate differs by at most ``tol``.
      angles: indices of coordinates compared modulo 2 pi (theta and theta + 2 pi are the same
        configuration); those coordinates are reported wrapped to [-pi, pi).

    Returns:
      ``(configurations, counts)``: NumPy arrays of shape ``(k, n)`` and ``(k,)``, sorted by
      decreasing count. Only converged guesses are counted.
    """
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

    # Coarse pass: identical cells of a tol-sized grid; then merge neighbouring cells greedily.
    keys = np.floor(q / tol).astype(np.int64)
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
        near = (np.max(np.abs(d), axis=1) <= tol) & (group_of_cell < 0)
        group_of_cell[near] = len(centres)
        centres.append(reps[c])
        counts.append(int(cell_counts[near].sum()))
    counts = np.asarray(counts, np.int64)
    centres = np.asarray(centres)
    order = np.argsort(-counts, kind="stable")
    return centres[order], counts[order]
