"""Newton-Raphson position analysis: solve C(q, t) = 0 for q, one guess or many.

The kernel (``_run_lanes``) is a ``lax.while_loop`` over a chunk of guesses ("lanes"), each
pass written for one lane and batched by ``jax.vmap``; a single solve is a chunk of one. Every
guess ends with an honest :class:`Status`; a NaN never counts as converged, and a guess that
fails keeps its last finite iterate without touching any other guess of the batch.

Differentiation: the solved ``q`` is differentiable with respect to ``t`` and ``params`` through
the implicit function theorem (a ``jax.custom_jvp``, ``_implicit``): one linear solve with C_q
at the solution, never back-propagation through the iterations.
"""

from __future__ import annotations

import enum
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _linalg
from ._compile import is_traced, kernel_jit
from ._sparsity import jacobian_pattern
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
        "sqrt of a negative number), or the rows of C_q sum past the largest float: check "
        "q0, the model's domain and its units."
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
# the kernel: a chunk of lanes (guesses) advanced together; a single solve is a chunk of one


class _Config(NamedTuple):
    """Static options of the kernel (hashable: part of the jit cache key)."""

    max_iter: int
    damped: bool
    solver: str  # "gauss" | "lu" | "band" | "btf" | "lstsq", see jaxmb._linalg
    jacobian_every: int  # 1: Newton; k > 1: reuse C_q and its factors for k steps
    per_matrix: bool = False  # one LAPACK call per lane (see _linalg.svd_lanes): sharded CPU runs
    band: Any = None  # _linalg.Band of C_q for solver "band"
    blocks: Any = None  # _linalg.Blocks of C_q for solver "btf"


class _State(NamedTuple):
    q: Any  # current iterate
    q_prev: Any  # the iterate before it (q0 at the start)
    k: Any  # Newton updates taken
    status: Any  # _RUNNING or a Status code
    residual_norm: Any
    step_norm: Any


def _inf_norm(x):
    return jnp.max(jnp.abs(x)) if x.size else jnp.zeros((), x.dtype)


def _init_state(q0s):
    """State of a batch of lanes, leading axis = lanes."""
    B = q0s.shape[0]
    dt = q0s.dtype
    return _State(q0s, q0s, jnp.zeros((B,), jnp.int32), jnp.full((B,), _RUNNING, jnp.int32),
                  jnp.full((B,), jnp.inf, dt), jnp.zeros((B,), dt))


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


def _jacobian(f, q):
    """C_q at q (as evaluated: not masked), its infinity norm, whether it is finite, and its
    row max-norms, all from one pass over C_q (an overflowing row sum counts as non-finite)."""
    J = jax.jacfwd(f)(q)
    if not J.size:
        zero = jnp.zeros((), J.dtype)
        return J, zero, jnp.ones((), bool), jnp.zeros(J.shape[:1], J.dtype)
    row_sum, row_max = _linalg.row_norms(J)
    finite = jnp.all(jnp.isfinite(row_sum))
    return J, jnp.max(row_sum), finite, row_max


def _band_jacobians(f, band, q):
    """For a chunk q (B, n): C_q's band rows from w + 1 jvps per lane (not n), with the same
    norms and finiteness as :func:`_jacobian`, and whether each lane's C_q lies in the band
    (:func:`jaxmb._linalg.band_check`; a non-finite lane counts as inside, its step is
    discarded anyway)."""
    seeds = jnp.asarray(_linalg.band_seeds(band), q.dtype)

    def directional(q_):
        return jax.vmap(lambda s: jax.jvp(f, (q_,), (s,))[1], in_axes=1, out_axes=1)(seeds)

    T = jax.vmap(directional)(q)  # (B, n, w + 1)
    w = band.width
    G = _linalg.band_rows_compressed(T[:, :, :w], band)
    # band rows hold every entry of C_q's rows (padding rows are zero): the same norms
    row_sum, row_max = jax.vmap(_linalg.row_norms)(G)
    finite = jnp.all(jnp.isfinite(row_sum), axis=1) & jnp.all(jnp.isfinite(T[:, :, w]), axis=1)
    inside = _linalg.band_check(G, T[:, :, w], band) | ~finite
    return G, jnp.max(row_sum, axis=1), finite, row_max, inside


def _residual(f, q):
    """C at q, its max-norm and whether it is finite (one lane)."""
    r = f(q)
    return r, _inf_norm(r), jnp.all(jnp.isfinite(r))


def _tolerance(atol, rtol, scale, q):
    """atol + rtol ||C_q||_inf max(1, ||q||_inf); only atol where that overflows to inf (a C_q
    whose rows sum past the largest float), so an infinite tolerance never passes a residual.
    A NaN (C_q not finite) stays NaN: nothing passes it."""
    tol = atol + rtol * scale * jnp.maximum(1.0, _inf_norm(q))
    return jnp.where(tol == jnp.inf, atol, tol)


def _lane_update(f, cfg: _Config, st: _State, r, rnorm, r_finite, tol, dq, singular,
                 j_finite):
    """One pass for one lane at q_k: stop it, or step to q_{k+1} and evaluate C there.

    ``r`` is C at q_k (zeroed where not finite), ``tol`` comes from the C_q just evaluated at
    q_k (or kept, for chord steps), ``dq`` and ``singular`` from the linear solve with it.
    Returns the new state and C at the lane's (possibly new) q, its max-norm and finiteness.
    """
    q = st.q
    converged = r_finite & (rnorm <= tol)
    out_of_iters = st.k >= cfg.max_iter
    q_new = _backtrack(f, q, r, dq) if cfg.damped else q + dq
    r_new, rnorm_new, r_new_finite = _residual(f, q_new)
    step_ok = jnp.all(jnp.isfinite(q_new)) & r_new_finite
    # C at q_{k+1} decides at once whether q_{k+1} solves, with the tolerance of C_q at q_k,
    # so the pass that finishes a lane needs no further Jacobian.
    conv_new = rnorm_new <= tol
    wants_step = r_finite & ~converged & ~out_of_iters
    tried = wants_step & j_finite & ~singular
    stepped = tried & step_ok
    status = jnp.select(
        [~r_finite, converged, out_of_iters, ~j_finite, singular, ~step_ok, conv_new],
        [Status.NONFINITE, Status.CONVERGED, Status.MAX_ITERATIONS, Status.NONFINITE,
         Status.SINGULAR_JACOBIAN, Status.NONFINITE, Status.CONVERGED],
        _RUNNING).astype(jnp.int32)
    # q_k is returned when C is not finite at q_k (only q0 can be: a later iterate with a
    # non-finite C is never accepted) or C_q is not finite there: then q_{k-1}, the last
    # iterate where both were finite, goes back, with its residual norm (inf for q0).
    bad_here = ~r_finite | (wants_step & ~j_finite)
    new = _State(
        q=jnp.where(stepped, q_new, jnp.where(bad_here, st.q_prev, q)),
        q_prev=jnp.where(stepped, q, st.q_prev),
        k=st.k + tried.astype(jnp.int32),  # a step into non-finite C counts as taken
        status=status,
        residual_norm=jnp.where(stepped, rnorm_new,
                                jnp.where(r_finite & ~bad_here, rnorm, st.residual_norm)),
        step_norm=jnp.where(tried, _inf_norm(dq), st.step_norm),
    )
    return new, jnp.where(stepped, r_new, r), jnp.where(stepped, rnorm_new, rnorm), \
        stepped | r_finite


def _run_lanes(cons: Constraints, cfg: _Config, state: _State, t, params, atol, rtol,
               exit_active):
    """Advance the lanes of ``state`` (leading axis) until none is running, or until at most
    ``exit_active`` are (then the caller repacks the running ones into fewer lanes).

    Each pass evaluates C_q at every lane's q_k, solves for the Newton step, takes it and
    evaluates C at q_{k+1}, which also decides convergence there; finished lanes are carried
    unchanged. With ``cfg.jacobian_every = k > 1`` C_q is evaluated and factored only every
    k-th pass (chord steps reuse the kept factors in between).
    """

    def f(q):
        # the guesses' dtype sets the precision: float64 params must not promote a float32 C
        return cons._call(q, t, params).astype(q.dtype)

    B = state.q.shape[0]
    # Under shard_map on the CPU, a batched LAPACK call spreads its matrices over the thread
    # pool shared by all host devices, and the devices' calls can starve each other into a
    # deadlock (jax 0.10.2); one matrix per call (lax.map) never enters the pool.
    per_matrix = cfg.per_matrix and cfg.solver in ("lu", "band")  # "gauss" calls no LAPACK
    lanes = (lambda fn: (lambda *a: jax.lax.map(lambda x: fn(*x), a))) if per_matrix \
        else jax.vmap
    jacobians = jax.vmap(lambda q: _jacobian(f, q))
    tolerances = jax.vmap(lambda s, q: _tolerance(atol, rtol, s, q))
    chord = cfg.jacobian_every > 1

    def dense_steps(J, r, row_max, j_finite):
        solver = "lu" if cfg.solver == "band" else cfg.solver
        return lanes(lambda J_, r_, m_, f_: _linalg.newton_step(J_, r_, solver, m_, f_))(
            J, r, row_max, j_finite)

    def newton_steps(q, r, active):
        """Fresh C_q at every lane and the full Newton step from it (``active``: the lanes
        still running, whose C_q decides whether a structured pass is exact)."""
        if cfg.solver == "btf":
            # C_q batch-last, (n, n, B): each entry one contiguous vector over the lanes
            J = jax.vmap(jax.jacfwd(f), out_axes=-1)(q)
            dq, singular, scale, j_finite = _linalg.btf_newton_steps(J, r, cfg.blocks)
            return dq, singular, scale, j_finite, tolerances(scale, q)
        if cfg.solver == "band":
            G, scale, j_finite, row_max, inside = _band_jacobians(f, cfg.band, q)

            def banded(q, r):
                dq, singular = _linalg.band_newton_steps(G, r, cfg.band, row_max, j_finite)
                return dq, singular, scale, j_finite

            def dense(q, r):
                J, scale_, j_finite_, row_max_ = jacobians(q)
                return (*dense_steps(J, r, row_max_, j_finite_), scale_, j_finite_)

            # The band came from C_q's sparsity at a few points. Should some lane's C_q leave
            # it (a branch in C that the samples missed), this pass takes dense LU steps.
            dq, singular, scale, j_finite = jax.lax.cond(jnp.all(inside | ~active), banded,
                                                         dense, q, r)
            return dq, singular, scale, j_finite, tolerances(scale, q)
        J, scale, j_finite, row_max = jacobians(q)
        tol = tolerances(scale, q)
        if cfg.solver == "lstsq":
            J = jnp.where(j_finite[:, None, None], J, 0.0)
            dq, singular = jax.vmap(_linalg.lstsq_step)(J, _linalg.svd_lanes(J), r, tol)
        else:
            dq, singular = dense_steps(J, r, row_max, j_finite)
        return dq, singular, scale, j_finite, tol

    def refresh(q):
        J, scale, j_finite, row_max = jacobians(q)
        keep = lanes(lambda J_, m_, f_: _linalg.factor(J_, cfg.solver, m_, f_))(
            J, row_max, j_finite)
        return keep, scale, j_finite

    update_all = jax.vmap(functools.partial(_lane_update, f, cfg))

    def running(st):
        return st.status == _RUNNING

    def cond(carry):
        count = jnp.sum(running(carry[0]).astype(jnp.int32))
        keep_going = count > exit_active
        if chord:
            # Hand back only between chord cycles: every running lane has then taken a multiple
            # of jacobian_every steps, so the refresh that starts the next call falls where its
            # own schedule puts one, whatever the other lanes did.
            keep_going = keep_going | (carry[-1] != cfg.jacobian_every)
        return (count > 0) & keep_going

    def body(carry):
        st, r, rnorm, r_finite, keep, scale, j_finite, age = carry
        active = running(st)
        r_in = jnp.where(r_finite[:, None], r, 0.0)
        if chord:
            redo = age >= cfg.jacobian_every
            keep, scale, j_finite = jax.lax.cond(
                redo, refresh, lambda q: (keep, scale, j_finite), st.q)
            tol = tolerances(scale, st.q)
            dq, singular = lanes(lambda k_, r_: _linalg.solve(k_, r_, cfg.solver))(keep, r_in)
            age = jnp.where(redo, 1, age + 1)
        else:
            dq, singular, scale, j_finite, tol = newton_steps(st.q, r_in, active)
        new, r2, rn2, rf2 = update_all(st, r_in, rnorm, r_finite, tol, dq, singular,
                                       j_finite)

        def pick(a, b):
            return jnp.where(active.reshape((B,) + (1,) * (a.ndim - 1)), a, b)

        st = jax.tree_util.tree_map(pick, new, st)
        return (st, pick(r2, r), pick(rn2, rnorm), pick(rf2, r_finite), keep, scale, j_finite,
                age)

    r, rnorm, r_finite = jax.vmap(lambda q: _residual(f, q))(state.q)
    if chord:
        keep, scale, j_finite = jax.eval_shape(refresh, state.q)
        keep, scale, j_finite = jax.tree_util.tree_map(
            lambda s: jnp.zeros(s.shape, s.dtype), (keep, scale, j_finite))
    else:
        keep, scale, j_finite = (), jnp.zeros((B,), state.q.dtype), jnp.ones((B,), bool)
    age = jnp.asarray(cfg.jacobian_every, jnp.int32)  # the first pass evaluates C_q
    carry = (state, r, rnorm, r_finite, keep, scale, j_finite, age)
    return jax.lax.while_loop(cond, body, carry)[0]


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
    return q_star, dq.astype(q_star.dtype)  # float64 params must not promote a float32 q


def _solve_one(cons: Constraints, cfg: _Config, q0, t, params, atol, rtol):
    """Newton solve of one guess (traceable); the returned q is differentiable."""
    q0_, t_, params_ = jax.lax.stop_gradient((q0, t, params))
    st = _run_lanes(cons, cfg, _init_state(q0_[None]), t_, params_, atol, rtol,
                    jnp.zeros((), jnp.int32))
    st = jax.tree_util.tree_map(lambda a: a[0], st)
    q = _implicit(cons, st.q, t, params)
    return Solution(q, st.status, st.k, st.residual_norm, st.step_norm)


def _solve_core(cons: Constraints, q0, t, params, atol, rtol, max_iter, damped=False):
    """One traceable solve with default options (kept for callers inside jaxmb)."""
    m = jax.eval_shape(lambda q: cons._call(q, t, params), q0).shape[0]
    cfg = _Config(int(max_iter), bool(damped), _linalg.choose_solver(m, q0.shape[0]), 1)
    return _solve_one(cons, cfg, q0, t, params, atol, rtol)


def _resolve_tolerances(dtype, atol, rtol):
    da, dr = default_tolerances(dtype)
    atol = da if atol is None else atol
    rtol = dr if rtol is None else rtol
    return jnp.asarray(atol, dtype), jnp.asarray(rtol, dtype)


@kernel_jit(static_argnames=("cons", "cfg"))
def _solve_jit(cons, cfg, q0, t, params, atol, rtol):
    atol, rtol = _resolve_tolerances(q0.dtype, atol, rtol)
    return _solve_one(cons, cfg, q0, t, params, atol, rtol)


@kernel_jit(static_argnames=("cons", "cfg"))
def _solve_vmap_jit(cons, cfg, q0s, t, params, atol, rtol):
    atol, rtol = _resolve_tolerances(q0s.dtype, atol, rtol)
    return jax.vmap(lambda q0: _solve_one(cons, cfg, q0, t, params, atol, rtol))(q0s)


@kernel_jit(static_argnames=("cons", "cfg"))
def _segment_jit(cons, cfg, state, t, params, atol, rtol, exit_active):
    return _run_lanes(cons, cfg, state, t, params, atol, rtol, exit_active)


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


def _check_nonnegative(**values):
    """Each named value must be None or a number >= 0 (traced values pass unchecked)."""
    for name, v in values.items():
        if v is not None and isinstance(v, (int, float, np.floating, np.integer)) and not v >= 0:
            raise ValueError(f"{name} must be a number >= 0 or None, got {v!r}")


def _check_tolerances(atol, rtol):
    _check_nonnegative(atol=atol, rtol=rtol)
    return atol, rtol


def _time_array(t, dtype):
    t = jnp.asarray(t)
    if t.ndim != 0:
        raise ValueError(f"t must be a scalar, got shape {t.shape}")
    return t.astype(dtype)


def _num_constraints(cons, q, t, params):
    return jax.eval_shape(lambda q_: cons._call(q_, t, params), q).shape[0]


def _config(cons, q, t, params, max_iter, damped, jacobian_every, linear_solver="auto", m=None):
    max_iter = _check_max_iter(max_iter)
    n = q.shape[-1]
    m = _num_constraints(cons, q, t, params) if m is None else m
    if linear_solver == "auto":
        solver = _linalg.choose_solver(m, n)
    elif linear_solver in ("gauss", "lu", "band", "btf"):
        if m != n:
            raise ValueError(f"linear_solver={linear_solver!r} needs a square system, got m={m} "
                             f"equations for n={n} coordinates: use 'auto' or 'lstsq'")
        solver = linear_solver
    elif linear_solver == "lstsq":
        solver = "lstsq"
    else:
        raise ValueError(f"linear_solver must be 'auto', 'gauss', 'lu', 'band', 'btf' or "
                         f"'lstsq', got {linear_solver!r}")
    if jacobian_every is None:
        jacobian_every = 1
    if (not isinstance(jacobian_every, (int, np.integer)) or isinstance(jacobian_every, bool)
            or jacobian_every < 1):
        raise ValueError(f"jacobian_every must be an int >= 1, got {jacobian_every!r}")
    if solver == "lstsq" and jacobian_every != 1:
        raise ValueError("jacobian_every > 1 (chord steps) needs a square system")
    if solver in ("band", "btf") and jacobian_every != 1:
        raise ValueError(f"linear_solver={solver!r} takes full Newton steps only: chord steps "
                         f"(jacobian_every > 1) keep dense LU factors; use 'lu' or 'auto'")
    return _Config(max_iter, bool(damped), solver, int(jacobian_every))


@kernel_jit(static_argnames=("cons",))
def _jacobians_jit(cons, qs, t, params):
    return jax.vmap(jax.jacfwd(lambda q: cons._call(q, t, params)))(qs)


_PATTERN_SAMPLES = 4


def _sparsity(cons, q0s, t, params):
    """C_q's sparsity pattern, (m, n) bool, from up to four finite guesses of ``q0s`` (host
    array), each also nudged by a random relative 1e-3 so that no entry is zero by accident of
    the guess (a cos at exactly pi / 2); a non-finite entry counts as nonzero. None when no
    guess is finite."""
    finite = np.flatnonzero(np.all(np.isfinite(q0s), axis=1))
    if not finite.size:
        return None
    picks = q0s[finite[np.linspace(0, finite.size - 1, _PATTERN_SAMPLES).astype(int)]]
    rng = np.random.default_rng(0)
    nudged = picks + 1e-3 * (1.0 + np.abs(picks)) * rng.standard_normal(picks.shape)
    J = np.asarray(_jacobians_jit(cons, jnp.asarray(np.concatenate([picks, nudged]),
                                                    q0s.dtype), t, params))
    return np.any((J != 0) | ~np.isfinite(J), axis=0)


def _block_structure(cons, q, t, params):
    """:func:`jaxmb._linalg.btf_structure` of C_q's structural pattern, cached per function and
    per shapes and dtypes of the arguments (all the pattern depends on): reading it walks C's
    jaxpr, 20 ms for the slider-crank and 190 ms for the spatial one."""
    leaves, tree = jax.tree_util.tree_flatten((q, t, params))
    return _block_structure_of(cons, tree, tuple((np.shape(x), jnp.result_type(x))
                                                 for x in leaves))


@functools.lru_cache(maxsize=256)
def _block_structure_of(cons, tree, avals):
    q, t, params = jax.tree_util.tree_unflatten(
        tree, [jax.ShapeDtypeStruct(shape, dtype) for shape, dtype in avals])
    pattern = jacobian_pattern(lambda q_, t_, p_: cons._call(q_, t_, p_), q, t, params)
    return _linalg.btf_structure(pattern)


def _with_blocks(cons, cfg: _Config, q, t, params, linear_solver):
    """``cfg`` with block substitution when C_q's structural pattern (read from the program of
    C: shapes only, so ``q``, ``t`` and ``params`` may be traced) orders block triangular with
    more than one block, none larger than ``BTF_MAX_BLOCK``, in at most ``BTF_MAX_N``
    coordinates (``"auto"``, in place of dense LU or unrolled elimination: task 4's two 1x1
    blocks ran 1.25x faster than the elimination), or with no block larger than
    ``BTF_MAX_BLOCK`` (``"btf"``; dense LU otherwise)."""
    auto = linear_solver == "auto" and cfg.solver in ("lu", "gauss")
    if not (auto or linear_solver == "btf") or cfg.jacobian_every != 1:
        return cfg
    blocks = _block_structure(cons, q, t, params)
    if auto:
        return cfg._replace(solver="btf", blocks=blocks) if _linalg.btf_pays(blocks) else cfg
    if blocks is None or blocks.largest > _linalg.BTF_MAX_BLOCK:  # unrolled: compile time
        return cfg._replace(solver="lu")
    return cfg._replace(solver="btf", blocks=blocks)


def _with_band(cons, cfg: _Config, q0s, t, params, linear_solver):
    """``cfg`` with the banded LU when C_q has a band that pays (``"auto"``) or any band
    (``"band"``); otherwise the dense LU. ``q0s`` are the guesses, a host array."""
    if (cfg.solver not in ("lu", "band") or cfg.jacobian_every != 1
            or linear_solver not in ("auto", "band")):
        return cfg
    if linear_solver == "auto" and q0s.shape[-1] < _linalg.BAND_MIN_N:
        return cfg
    pattern = _sparsity(cons, q0s, t, params)
    band = None if pattern is None else _linalg.band_structure(pattern)
    if band is None or (linear_solver == "auto" and not _linalg.band_pays(band)):
        return cfg._replace(solver="lu")
    return cfg._replace(solver="band", band=band)


_OPTIONS_DOC = """
      atol, rtol: stop when ``max|C| <= atol + rtol * ||C_q||_inf * max(1, ||q||_inf)``.
        ``None`` uses :func:`default_tolerances` of the guesses' dtype.
      max_iter: maximum number of Newton updates.
      damped: backtrack each step on ||C||^2 (Armijo halving, at most 12 halvings). Rescues
        guesses where plain Newton cycles or overshoots (near toggle positions, or across the
        poles of tan); costs extra evaluations of C per iteration. Off by default.
      jacobian_every: evaluate and factor C_q every this many iterations and take chord steps
        with the kept factors in between (1, the default, is full Newton). Chord steps cost one
        evaluation of C and two triangular solves; convergence slows from quadratic, so this
        pays off only when factorising is dear (large n). Square systems only.
      linear_solver: "auto" (default: unrolled elimination for square n <= 4, LU above, SVD
        least squares for non-square systems; :func:`solve_batch` takes banded LU steps for
        square n >= 16 when C_q is banded after reordering its rows and columns, as chains of
        bodies are, and otherwise block substitution when C_q's structural pattern orders
        block triangular with several blocks of at most 8 (n <= 32), as small mechanisms'
        do), or one of "gauss", "lu" (dense LU), "band", "btf", "lstsq". "band" reads the
        sparsity of C_q at a few guesses and finds a row and column order that makes it
        banded; each pass checks every running guess's C_q against that band (one extra jvp
        along a random probe), and a pass where one leaves it takes dense LU steps instead.
        With traced arguments (inside a user's jit, vmap or grad) there is no pattern to
        read, and "band" takes dense LU steps. "btf" reads the pattern from the program of C
        (no values needed, so also under transformations) and solves block by block, with
        partial pivoting inside each block; dense LU when a block is larger than 8. "band"
        and "btf": full Newton steps only (``jacobian_every=1``)."""


def solve(fn_or_cons, q0, t=0.0, params=None, *, atol=None, rtol=None, max_iter: int = 50,
          damped: bool = False, jacobian_every: int | None = None, linear_solver: str = "auto"):
    cons = as_constraints(fn_or_cons)
    q0 = _prepare(q0, batched=False)
    t = _time_array(t, q0.dtype)
    atol, rtol = _check_tolerances(atol, rtol)
    cfg = _config(cons, q0, t, params, max_iter, damped, jacobian_every, linear_solver)
    if linear_solver == "btf":
        cfg = _with_blocks(cons, cfg, q0, t, params, linear_solver)
    if cfg.solver == "band":
        # the band is read from C_q's sparsity at q0, which needs concrete values
        cfg = cfg._replace(solver="lu") if is_traced(q0, t, params) else \
            _with_band(cons, cfg, np.asarray(q0)[None], t, params, linear_solver)
    return _solve_jit(cons, cfg, q0, t, params, atol, rtol)


solve.__doc__ = """Solve C(q, t[, params]) = 0 for q by Newton-Raphson from one initial guess.

    Args:
      fn_or_cons: ``fn(q, t)`` / ``fn(q, t, params)`` or a :class:`jaxmb.Constraints`.
      q0: initial guess, shape ``(n,)``; its dtype sets the precision.
      t: time (scalar).
      params: pytree passed to ``fn`` as the third argument (omit for ``fn(q, t)``).""" + \
    _OPTIONS_DOC + """

    Returns:
      :class:`Solution`. Square systems (m = n) take LU steps; m > n takes least-squares
      (Gauss-Newton) steps and m < n minimum-norm steps.

    Jit-compiled; also works inside user ``jit``/``vmap``, and ``jax.grad``/``jax.jacfwd`` of
    ``sol.q`` with respect to ``t`` and ``params`` follow the implicit function theorem.
    Gradients are meaningful only where ``sol.converged``.
    """


# A chunk returns to the host for repacking once its running guesses are down to this fraction.
_EXIT_FRACTION = 0.75
_SMALL_CHUNK = 64
_MAX_CHUNK = 4096
_DEFAULT_MEMORY = 256 * 2**20


_CACHE_TARGET = 32 * 2**20  # working set per chunk: larger chunks pay less per-call overhead,
# smaller ones stay in cache. 16 MiB was the best of 4-32 MiB for the kernel before the one-pass
# row norms; with them the 30-coordinate loop ran 3-10 % faster in 1024-lane chunks (32 MiB)
# than in 512 in four A/B runs, and the other problems' chunks do not change (4096 lanes for
# n = 9 is the cap, 64 for n = 90 the floor).


def _chunk_size(m, n, itemsize, memory_budget, band=None):
    """Guesses per kernel call: a power of two in [64, 4096].

    Small enough that one chunk's working set (C_q, its factors, the jvp temporaries) stays
    near the CPU caches, where the kernel runs fastest, and never above ``memory_budget``.
    Banded steps (``band``) keep no dense C_q, so more lanes fit the cache; the budget still
    allows for the dense C_q of a pass that falls back to it.
    """
    per_lane = itemsize * (3 * m * n + n * n + 10 * n + 4 * m + 16)
    # banded: the w + 1 jvps and the band rows; 32 n (w + 1) words put the 30- and
    # 90-coordinate loops at 512 and 128 lanes, the best of 64-2048 in A/B runs (128 lanes ran
    # 1.3x faster than 64 on the 90-coordinate loop; 512 and 1024 were level on the other)
    cached = per_lane if band is None else itemsize * 32 * n * (band.width + 1)
    c = max(min(_CACHE_TARGET // cached, int(memory_budget) // per_lane), 1)
    c = 1 << (c.bit_length() - 1)
    return int(min(max(c, _SMALL_CHUNK), _MAX_CHUNK))


def solve_batch(fn_or_cons, q0s, t=0.0, params=None, *, atol=None, rtol=None,
                max_iter: int = 50, damped: bool = False, jacobian_every: int | None = None,
                linear_solver: str = "auto", chunk_size: int | None = None,
                memory_budget: int | None = None, progress=False, devices=None):
    cons = as_constraints(fn_or_cons)
    mesh, out_sharding = _resolve_devices(devices, q0s)
    if is_traced(q0s, t, params):
        # Inside a user's jit / grad: one traced vmap (runs every guess to the slowest one).
        q0s = _prepare(q0s, batched=True)
        t = _time_array(t, q0s.dtype)
        atol, rtol = _check_tolerances(atol, rtol)
        cfg = _config(cons, q0s[0], t, params, max_iter, damped, jacobian_every,
                      linear_solver)
        cfg = cfg._replace(solver="lu") if cfg.solver == "band" else cfg  # no pattern to read
        cfg = _with_blocks(cons, cfg, q0s[0], t, params, linear_solver)  # structural: works
        return _solve_vmap_jit(cons, cfg, q0s, t, params, atol, rtol)

    q0s = np.asarray(q0s)
    if not np.issubdtype(q0s.dtype, np.floating):
        q0s = q0s.astype(np.asarray(jnp.zeros((), jnp.result_type(float))).dtype)
    if q0s.ndim != 2:
        raise ValueError(f"q0s must have shape (B, n), got {q0s.shape}")
    B, n = q0s.shape
    dtype = np.asarray(jnp.zeros((), q0s.dtype)).dtype  # what JAX makes of it (x64 off: f32)
    q0s = q0s.astype(dtype, copy=False)
    t = _time_array(t, dtype)
    atol, rtol = _check_tolerances(atol, rtol)
    atol, rtol = _resolve_tolerances(dtype, atol, rtol)
    params = jax.tree_util.tree_map(jnp.asarray, params)
    m = _num_constraints(cons, jnp.zeros(n, dtype), t, params)
    cfg = _config(cons, jnp.zeros(n, dtype), t, params, max_iter, damped, jacobian_every,
                  linear_solver, m=m)
    # chains: banded steps (C_q from w + 1 jvps) beat block substitution (all n jvps), 2x on
    # the 90-coordinate loop; elsewhere block substitution where it pays
    cfg = _with_band(cons, cfg, q0s, t, params, linear_solver)
    if cfg.solver != "band":
        cfg = _with_blocks(cons, cfg, jnp.zeros(n, dtype), t, params, linear_solver)
    if chunk_size is None:
        chunk_size = _chunk_size(m, n, dtype.itemsize, memory_budget or _DEFAULT_MEMORY,
                                 cfg.band)
    elif not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    chunk_size = int(chunk_size)
    report = _progress_reporter(progress, B)

    state = _State(q0s.copy(), q0s.copy(), np.zeros(B, np.int32),
                   np.full(B, _RUNNING, np.int32), np.full(B, np.inf, dtype),
                   np.zeros(B, dtype))
    pending = np.arange(B)
    n_dev = 1 if mesh is None else mesh.devices.size
    small = min(_SMALL_CHUNK, chunk_size)
    rounds = 0
    while pending.size:
        rounds += 1
        # Big chunks (chunk_size lanes per device, each device running its own loop) while
        # the running guesses fill them at least half; then chunks of `small` lanes.
        big = pending.size * 2 >= chunk_size * n_dev and chunk_size > small
        sharded = mesh is not None and pending.size > small
        size = (chunk_size if big else small) * (n_dev if sharded else 1)
        # Each chunk stops once a quarter of its guesses have finished, and its survivors are
        # packed into fewer chunks; the last chunk runs to the end.
        last = pending.size <= size
        outs = []
        for lo in range(0, pending.size, size):
            idx = pending[lo:lo + size]
            exit_active = np.int32(0 if last
                                   else (idx.size * _EXIT_FRACTION) // (n_dev if sharded else 1))
            chunk = _gather(state, idx, size)
            if sharded:
                out = _segment_sharded(cons, cfg, mesh, _put_sharded(chunk, mesh), t, params,
                                       atol, rtol, exit_active)
            else:
                out = _segment_jit(cons, cfg, chunk, t, params, atol, rtol, exit_active)
            outs.append((idx, out))
        for i, (idx, out) in enumerate(outs):
            _scatter(state, idx, out)
            report(rounds, i + 1, len(outs), state.status)
        pending = pending[state.status[pending] == _RUNNING]
    fields = [state.q, state.status, state.k, state.residual_norm, state.step_norm]
    if out_sharding is not None:
        q_sharding, lane_sharding = out_sharding
        return Solution(jax.device_put(fields[0], q_sharding),
                        *(jax.device_put(f, lane_sharding) for f in fields[1:]))
    return Solution(*(jnp.asarray(f) for f in fields))


solve_batch.__doc__ = """Solve C(q, t) = 0 from many initial guesses ``q0s`` of shape ``(B, n)``.

    ``t`` and ``params`` are shared by all guesses (``jax.vmap`` :func:`solve` to batch them
    too). Returns a :class:`Solution` whose fields have the batch as their leading axis; every
    guess has its own status, and a failed guess never changes the result of another.

    How it runs: the guesses go through one compiled kernel in chunks of ``chunk_size`` lanes.
    A chunk returns once a quarter of its guesses have finished, and the guesses still running
    are packed into fewer chunks (of 64 lanes once they no longer half fill a big one), so
    finished and slow guesses never keep a whole chunk iterating. Chunk sizes are fixed powers
    of two, so a new batch size reuses the compiled kernel instead of recompiling, and memory
    stays bounded by the chunk, whatever B is. With ``jacobian_every > 1`` a chunk hands back
    only between chord cycles, so a guess's refresh schedule never depends on the others.

    Called inside a user's ``jit`` or ``grad`` (traced arguments), it falls back to one
    ``jax.vmap`` of :func:`solve`: differentiable, but every guess then runs as long as the
    slowest.

    Args:
      fn_or_cons, q0s, t, params: as for :func:`solve`, with ``q0s`` of shape ``(B, n)``.""" + \
    _OPTIONS_DOC + """
      chunk_size: guesses per kernel call; default from ``memory_budget``, at most 4096.
      memory_budget: bytes the working set of one chunk may take (default 256 MiB); sets the
        default chunk size from the sizes of C and C_q.
      progress: ``True`` prints progress to stderr when a batch runs longer than 2 s; or a
        callable ``progress(done, total)`` called after each chunk.
      devices: ``None`` (one device, or the devices ``q0s`` is already sharded over), ``"all"``
        (``jax.devices()``), or a list of devices. The guesses are spread over the devices,
        ``chunk_size`` lanes per device per call, each device iterating on its own lanes; a
        batch that does not divide evenly is padded and the padding removed. The sharded
        program is compiled apart from the single-device one, and XLA may round its lane
        arithmetic differently in the last bit (and on CPU devices, systems that need LAPACK
        run one matrix per call there: jaxlib's batched CPU kernels can deadlock across host
        devices). So guesses where Newton is well conditioned end with the same status and
        iteration count and floats equal to a few ulps; a guess that wanders chaotically for
        many iterations may take another path. A ``q0s`` that is a sharded ``jax.Array`` gives
        results with the same sharding.
    """


_BATCH_AXIS = "batch"


def _resolve_devices(devices, q0s):
    """(mesh over the devices to use or None, (q sharding, per-lane sharding) to return or None).

    ``devices=None`` uses the sharding of ``q0s`` when it is a ``jax.Array`` spread over several
    devices (and returns results with the same sharding), and one device otherwise.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    if devices is None:
        sharding = getattr(q0s, "sharding", None)
        if not isinstance(q0s, jax.Array) or is_traced(q0s) or sharding is None \
                or len(sharding.device_set) < 2:
            return None, None
        if isinstance(sharding, NamedSharding):
            devs = list(sharding.mesh.devices.flat)
            spec = sharding.spec
            lane = NamedSharding(sharding.mesh, PartitionSpec(spec[0] if len(spec) else None))
        else:
            devs = sorted(sharding.device_set, key=lambda d: d.id)
            lane = None
        mesh = Mesh(np.array(devs), (_BATCH_AXIS,))
        if lane is None:
            lane = NamedSharding(mesh, PartitionSpec(_BATCH_AXIS))
        return mesh, (sharding, lane)
    if isinstance(devices, str):
        if devices != "all":
            raise ValueError(f"devices must be None, 'all' or a list of jax devices, got "
                             f"{devices!r}")
        devs = jax.devices()
    else:
        devs = list(devices)
        if not devs or not all(isinstance(d, jax.Device) for d in devs):
            raise ValueError(f"devices must be None, 'all' or a non-empty list of jax devices "
                             f"(e.g. jax.devices()), got {devices!r}")
        if len({d.id for d in devs}) != len(devs):
            raise ValueError("devices lists the same device twice")
    return Mesh(np.array(devs), (_BATCH_AXIS,)), None


def _put_sharded(chunk, mesh):
    from jax.sharding import NamedSharding, PartitionSpec

    def put(a):
        spec = PartitionSpec(_BATCH_AXIS, *([None] * (a.ndim - 1)))
        return jax.device_put(a, NamedSharding(mesh, spec))

    return _State(*(put(a) for a in chunk))


@kernel_jit(static_argnames=("cons", "cfg", "mesh"))
def _segment_sharded(cons, cfg, mesh, state, t, params, atol, rtol, exit_active):
    """_run_lanes on every device's share of the lanes, each device with its own loop."""
    from jax.sharding import PartitionSpec

    specs = _State(*(PartitionSpec(_BATCH_AXIS, *([None] * (a.ndim - 1))) for a in state))

    cfg = cfg._replace(per_matrix=mesh.devices.flat[0].platform == "cpu")

    def local(st):
        return _run_lanes(cons, cfg, st, t, params, atol, rtol, exit_active)

    return jax.shard_map(local, mesh=mesh, in_specs=(specs,), out_specs=specs,
                         check_vma=False)(state)


def _gather(state, idx, size):
    """The lanes idx of the host state as one chunk of ``size`` lanes (padding inactive)."""
    pad = size - idx.size
    out = []
    for name, a in zip(_State._fields, state, strict=True):
        x = a[idx]
        if pad:
            filler = np.repeat(x[:1], pad, axis=0)
            if name == "status":
                filler = np.full(pad, Status.CONVERGED, np.int32)  # inactive padding
            x = np.concatenate([x, filler])
        out.append(x)
    return _State(*out)


def _scatter(state, idx, out):
    for a, b in zip(state, out, strict=True):
        a[idx] = np.asarray(b)[: idx.size]


def _progress_reporter(progress, total):
    if callable(progress):
        def report(rounds, i, n_chunks, status):
            progress(int(np.sum(status != _RUNNING)), total)
        return report
    if not progress:
        return lambda *a: None
    import sys
    import time

    start = time.perf_counter()
    last = [start]

    def report(rounds, i, n_chunks, status):
        now = time.perf_counter()
        if now - start < 2.0 or (now - last[0] < 1.0 and i < n_chunks):
            return
        last[0] = now
        done = int(np.sum(status != _RUNNING))
        print(f"\rsolve_batch: {done:,}/{total:,} guesses finished (round {rounds}, "
              f"chunk {i}/{n_chunks}), {now - start:.1f} s", end="", file=sys.stderr,
              flush=True)
        if i == n_chunks and done == total:
            print(file=sys.stderr)

    return report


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
