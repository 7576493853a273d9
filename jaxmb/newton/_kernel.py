"""The kernel: a ``lax.while_loop`` that advances a chunk of lanes (guesses) together.

A Newton pass linearizes C at every running lane's q_k (the step solver's form of C_q and its
norm), solves C_q dq = -C for the step, takes it, and evaluates C at q_{k+1}, which decides at
once whether q_{k+1} solves; finished lanes are carried unchanged. The globalised methods add
Levenberg-Marquardt passes (``_lm``): ``method="lm"`` takes only those, ``method="auto"``
Newton passes until a lane's Newton step is singular or leaves the domain of C, or max|C| has
not improved for ``STALL`` passes, or ``NEWTON_PASSES`` have not converged, and then
Levenberg-Marquardt passes from the lane's own guess: a guess converges when either method
takes it to a root. Every lane ends with an honest :class:`Status`: a NaN never counts as
converged, and a lane that fails keeps its last finite iterate without touching any other lane.

:func:`run_lanes` is the one loop every entry point runs (solve, solve_batch, the kinematic
sweeps, the projections of a simulation); :func:`run_queue` runs the same passes over lanes
that refill themselves from a queue (the speed device ``queue``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import solvers
from ..solvers import StepSolver
from ..solvers._base import max_and_finite
from ._lm import init_lm, lm_pass
from ._program import buffered, buffers, flatten, replay
from ._types import HANDOFF, RUNNING, Status, default_tolerances, first_true

__all__ = ["DEFAULT_MAX_ITER", "METHODS", "NEWTON_PASSES", "STALL", "Options", "State",
           "init_state", "merge_lanes", "phases", "resolve_tolerances", "restart", "run_lanes",
           "run_phases", "run_queue"]

METHODS = ("auto", "newton", "lm")
DEFAULT_MAX_ITER = {"newton": 50, "auto": 100, "lm": 100}
# When "auto" hands a lane to Levenberg-Marquardt: after STALL Newton passes without a new
# best max|C|, or NEWTON_PASSES without converging. On the well-started guesses of
# benchmarks/newton.py no lane that Newton converges goes more than 15 passes without a new
# best (the 30-link loop; task 4's wanderers reach 13) or takes more than 22 passes.
STALL = 16
NEWTON_PASSES = 25


class Options(NamedTuple):
    """Static options of the kernel (hashable: part of the jit cache key).

    ``method``: the passes the kernel takes, "newton", "lm", or "handoff" (Newton passes that
    stop a lane in trouble with the internal status HANDOFF: the first phase of the public
    method "auto", whose second phase is "lm" from the lane's guess).
    """

    max_iter: int
    damped: bool = False
    method: str = "newton"
    per_matrix: bool = False  # LAPACK one matrix per call (sharded CPU devices)
    buffered: bool = True  # the speed device "buffering" (see _program.py)


class State(NamedTuple):
    """Per-lane state; leading axis = lanes."""

    q: Any  # current iterate
    q_prev: Any  # the iterate before it (q0 at the start)
    k: Any  # updates taken
    status: Any  # RUNNING or a Status code
    residual_norm: Any
    step_norm: Any
    extra: Any = ()  # the globalised methods' carry (_lm.LM), () for Newton


def init_state(q0s, opts: Options | None = None, k=None):
    """The state of lanes starting at the rows of ``q0s``: JAX arrays, or for a NumPy ``q0s``
    NumPy arrays of its own (the scheduler's host state, updated in place). ``k``: the
    updates already taken (a lane handed from Newton to Levenberg-Marquardt passes)."""
    B = q0s.shape[0]
    xp = np if isinstance(q0s, np.ndarray) else jnp
    method = "newton" if opts is None else opts.method
    dt = q0s.dtype
    extra = {"newton": (), "lm": lambda: init_lm(q0s, xp),
             "handoff": lambda: Watch(xp.full((B,), xp.inf, dt), xp.zeros((B,), xp.int32))}
    extra = extra[method]() if callable(extra[method]) else extra[method]
    k = xp.zeros((B,), xp.int32) if k is None else k
    return State(xp.array(q0s, copy=True), xp.array(q0s, copy=True), k,
                 xp.full((B,), RUNNING, xp.int32), xp.full((B,), xp.inf, dt),
                 xp.zeros((B,), dt), extra)


def resolve_tolerances(dtype, atol, rtol):
    """(atol, rtol) as arrays of ``dtype``, :func:`default_tolerances` where None."""
    da, dr = default_tolerances(dtype)
    atol = da if atol is None else atol
    rtol = dr if rtol is None else rtol
    if isinstance(atol, jax.core.Tracer) or isinstance(rtol, jax.core.Tracer):
        return jnp.asarray(atol, dtype), jnp.asarray(rtol, dtype)
    return np.asarray(atol, dtype), np.asarray(rtol, dtype)  # no eager JAX operation


def _inf_norm(x):
    return jnp.max(jnp.abs(x)) if x.size else jnp.zeros((), x.dtype)


def _described(r):
    """C of one lane with its max-norm and whether it is finite (one pass for both)."""
    return (r, *max_and_finite(jnp.abs(r), tuple(range(r.ndim))))


def _residual(f, q):
    """C at q, its max-norm and whether it is finite (one lane)."""
    return _described(f(q))


def _tolerance(atol, rtol, scale, q):
    """atol + rtol ||C_q||_inf max(1, ||q||_inf); only atol where that overflows to inf (a C_q
    whose rows sum past the largest float), so an infinite tolerance never passes a residual.
    A NaN (C_q not finite) stays NaN: nothing passes it."""
    tol = atol + rtol * scale * jnp.maximum(1.0, _inf_norm(q))
    return jnp.where(tol == jnp.inf, atol, tol)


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


def _lane_step(f, opts: Options, q, r, dq):
    """One lane's trial point q_{k+1}: the Newton step, or its damped fraction."""
    return _backtrack(f, q, r, dq) if opts.damped else q + dq


def _residuals(f, q):
    """C at every lane of ``q``, its max-norms and whether it is finite."""
    return jax.vmap(lambda x: _residual(f, x))(q)


def _evaluated(f, solver: StepSolver, joint: bool, q):
    """(C at every lane of ``q``, its max-norms, whether finite, and C_q there or None): what
    a pass carries. With ``joint`` (see :func:`_lane_functions`) C and C_q come from one
    evaluation, and the next Newton pass reads that C_q; otherwise the pass forms its own."""
    if not joint:
        return (*_residuals(f, q), None)
    r, lin = solver.value_and_linearize(f, q)
    return (*jax.vmap(_described)(r), lin)


class Watch(NamedTuple):
    """Per-lane carry of Newton passes that may hand a lane over (``"handoff"``): the
    smallest max|C| so far and the passes since it last improved."""

    best_norm: Any
    since: Any


class Decision(NamedTuple):
    """What a Newton pass does with a lane (:func:`_lane_decide`)."""

    status: Any  # the lane's new status
    tried: Any  # a step was taken (counts as an update)
    stepped: Any  # ... and accepted: the lane moves to q_{k+1}
    back: Any  # the lane goes back to q_{k-1}
    extra: Any  # the method's new carry (the hand-over watch, or ())


def _lane_decide(opts: Options, st: State, rnorm, r_finite, tol, singular, j_finite, q_new,
                 rnorm_new, r_new_finite) -> Decision:
    """Stop a lane at q_k or take its step to q_{k+1} (one lane).

    ``rnorm`` and ``r_finite`` describe C at q_k, ``tol`` comes from C_q at q_k, ``singular``
    from the linear solve with it, and ``rnorm_new`` and ``r_new_finite`` describe C at the
    trial point ``q_new``. With ``method="handoff"`` a lane in trouble that
    Levenberg-Marquardt can do something about stops with the internal status HANDOFF.
    """
    active = st.status == RUNNING  # a finished lane keeps every field as it is
    converged = r_finite & (rnorm <= tol)
    out_of_iters = st.k >= opts.max_iter
    step_ok = jnp.all(jnp.isfinite(q_new)) & r_new_finite
    # C at q_{k+1} decides at once whether q_{k+1} solves, with the tolerance of C_q at q_k,
    # so the pass that finishes a lane needs no further Jacobian.
    conv_new = rnorm_new <= tol
    wants_step = active & r_finite & ~converged & ~out_of_iters
    tried = wants_step & j_finite & ~singular
    status = first_true(
        [~r_finite, converged, out_of_iters, ~j_finite, singular, ~step_ok, conv_new],
        [Status.NONFINITE, Status.CONVERGED, Status.MAX_STEPS, Status.NONFINITE,
         Status.SINGULAR_JACOBIAN, Status.NONFINITE, Status.CONVERGED],
        jnp.int32(RUNNING))
    # q_k is returned when C is not finite at q_k (only q0 can be: a later iterate with a
    # non-finite C is never accepted) or C_q is not finite there: then q_{k-1}, the last
    # iterate where both were finite, goes back, with its residual norm (inf for q0).
    back = active & (~r_finite | (wants_step & ~j_finite))
    status = jnp.where(active, status, st.status)
    extra = st.extra
    if opts.method == "handoff":
        watch = st.extra
        better = active & r_finite & (rnorm < watch.best_norm)
        since = jnp.where(better, 0, jnp.where(active, watch.since + 1, watch.since))
        # a singular C_q, a step out of the domain of C (C and C_q were finite at q_k), no
        # progress for STALL passes, or NEWTON_PASSES without converging
        step_failed = (status == Status.NONFINITE) & r_finite & j_finite
        running = status == RUNNING
        hand = active & ((status == Status.SINGULAR_JACOBIAN) | step_failed
                         | (running & ((since >= STALL)
                                       | (st.k + tried >= NEWTON_PASSES))))
        status = jnp.where(hand, HANDOFF, status)
        extra = Watch(jnp.where(better, rnorm, watch.best_norm), since)
    return Decision(status, tried, tried & step_ok, back, extra)


def _lane_apply(st: State, r, rnorm, r_finite, dq, q_new, r_new, rnorm_new, d: Decision):
    """The lane's new state, and C at its (possibly new) q with its max-norm and finiteness."""
    new = st._replace(
        q=jnp.where(d.stepped, q_new, jnp.where(d.back, st.q_prev, st.q)),
        q_prev=jnp.where(d.stepped, st.q, st.q_prev),
        k=st.k + d.tried.astype(jnp.int32),  # a step into non-finite C counts as taken
        status=d.status,
        residual_norm=jnp.where(d.stepped, rnorm_new,
                                jnp.where((st.status == RUNNING) & r_finite & ~d.back, rnorm,
                                          st.residual_norm)),
        step_norm=jnp.where(d.tried, _inf_norm(dq), st.step_norm),
        extra=d.extra,
    )
    return new, jnp.where(d.stepped, r_new, r), jnp.where(d.stepped, rnorm_new, rnorm), \
        d.stepped | r_finite


def _newton_pass(f, solver, opts, joint, st, r, rnorm, r_finite, lin, tolerance):
    """A Newton pass of every lane of ``st`` from C and C_q (``lin``; None: formed here) at its
    q: the new state, and C (its max-norms, finiteness) and, with ``joint``, C_q at the lanes'
    new q (that of the trial point for every lane: a lane still running has taken its step, and
    a finished one never reads C_q again)."""
    lin = solver.linearize(f, st.q) if lin is None else lin
    tol = jax.vmap(tolerance)(lin.scale, st.q)
    dq, singular = solver.solve(lin, -r, tol)
    q_new = jax.vmap(lambda *a: _lane_step(f, opts, *a))(st.q, r, dq)
    r_new, rnorm_new, r_new_finite, lin_new = _evaluated(f, solver, joint, q_new)

    # the decision feeds every field's update: computed once, as buffers
    def decide(a):
        return jax.vmap(lambda *x: _lane_decide(opts, *x))(*a)

    args = (st, rnorm, r_finite, tol, singular, lin.finite, q_new, rnorm_new, r_new_finite)
    decision = buffered(decide, args, rnorm) if opts.buffered else decide(args)
    return (*jax.vmap(_lane_apply)(st, r, rnorm, r_finite, dq, q_new, r_new, rnorm_new,
                                   decision), lin_new)


def _lane_functions(cons, opts: Options, t, params, atol, rtol, q):
    """C of one lane at the guesses' dtype, the tolerance of a lane, and whether Newton passes
    take C and C_q at each trial point from one evaluation (``q``: the lanes' guesses).

    With the speed device ``buffering`` (``opts.buffered``) and a traced t, C is replayed from
    its jaxpr with its transcendental functions of scalars evaluated in conditionals
    (``_program``), so that XLA does not recompute them in every fusion that reads them; C is
    traced from Python once per lane shape and dtype, and every further use (the residual, the
    linearization's jvps, the trial point) replays that jaxpr. Otherwise it is the user's C.
    Where the replay buffers some function, Newton passes also take C and C_q at the trial
    point from one evaluation (``joint``, part of the same device): C then costs about what
    its functions cost, and the linearization evaluates them anyway. Elsewhere evaluating C_q
    at the trial point costs more than the residual it saves (a call also forms C_q at its
    last iterate, which the lanes finishing there never use).
    """
    def tolerance(scale, q):
        return _tolerance(atol, rtol, scale, q)

    leaves = jax.tree_util.tree_leaves((t, params))
    if not (opts.buffered and isinstance(t, jax.core.Tracer)):
        def plain(q):
            return cons._call(q, t, params).astype(q.dtype)

        return plain, tolerance, False
    cache = {}

    def program(shape, dtype):
        key = (tuple(shape), dtype)
        if key not in cache:
            lane = jax.ShapeDtypeStruct(shape, dtype)
            cache[key] = flatten(solvers.program(cons, lane, t, params))
        return cache[key]

    def f(q):
        r = replay(program(q.shape, q.dtype), [q, *leaves], t)[0]
        return r.astype(q.dtype)  # the guesses' dtype: float64 params must not promote C

    joint = opts.method != "lm" and buffers(program(q.shape[1:], q.dtype))
    return f, tolerance, joint


def _where_lanes(mask, new, old):
    """Per lane, the leaves of ``new`` where ``mask``, else those of ``old``."""
    return jax.tree_util.tree_map(
        lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), new, old)


def _count(mask):
    """The number of true lanes of ``mask``, summed in float32 (exact below 2**24 lanes):
    XLA:CPU splits an integer sum over a chunk into a tree of three reductions, where a float
    sum is one."""
    return jnp.sum(mask, dtype=jnp.float32).astype(jnp.int32)


def _running(status):
    return _count(status == RUNNING)


def _pass(f, solver, opts, tolerance, joint, carry):
    """One pass of every running lane of ``carry`` = (state, C, max|C|, C finite, C_q or None:
    see :func:`_evaluated`); finished lanes are carried unchanged."""
    st, r, rnorm, r_finite, lin = carry
    active = st.status == RUNNING
    carry = (st, jnp.where(r_finite[:, None], r, 0.0), rnorm, r_finite)
    if opts.method == "lm":
        new = lm_pass(f, solver.mode, opts, *carry, tolerance)
        return (*_where_lanes(active, new, (st, r, rnorm, r_finite)), None)
    # a Newton pass leaves a finished lane as it is by itself (no second masking), except the
    # residual, zeroed above where not finite
    new, r2, rn2, rf2, lin2 = _newton_pass(f, solver, opts, joint, *carry, lin, tolerance)
    return new, jnp.where(active[:, None], r2, r), rn2, rf2, lin2


def run_lanes(cons, solver: StepSolver, opts: Options, state: State, t, params, atol, rtol,
              exit_active):
    """Advance the lanes of ``state`` until none is running, or until at most ``exit_active``
    are (then the caller repacks the running ones into fewer lanes)."""
    f, tolerance, joint = _lane_functions(cons, opts, t, params, atol, rtol, state.q)

    def cond(carry):
        count = _running(carry[0].status)
        return (count > 0) & (count > exit_active)

    return jax.lax.while_loop(cond, lambda c: _pass(f, solver, opts, tolerance, joint, c),
                              (state, *_evaluated(f, solver, joint, state.q)))[0]


_RESULT_FIELDS = ("q", "k", "status", "residual_norm", "step_norm")


def run_queue(cons, solver: StepSolver, opts: Options, queue: State, count, t, params, atol,
              rtol, lanes: int, refill_at, exit_active):
    """Advance the first ``count`` rows of ``queue`` (fresh guesses: rows of
    :func:`init_state` or :func:`restart`) through ``lanes`` lanes that refill
    themselves: once ``refill_at`` lanes have finished (or none is running), the finished ones
    are written back to their rows and take the next rows of the queue. Returns the queue with
    every loaded row written back: finished, or still running where the queue ran dry and at
    most ``exit_active`` lanes were left running (the caller packs those into fewer lanes).

    One call serves many chunks' worth of guesses: no host round trip between them, and no
    lane waits for a chunk's slowest guess while the queue has work.
    """
    f, tolerance, _ = _lane_functions(cons, opts, t, params, atol, rtol, queue.q)
    S = queue.q.shape[0]
    count = jnp.minimum(jnp.asarray(count, jnp.int32), S)

    def write_back(queue, st, mask, slot, fields=State._fields):
        idx = jnp.where(mask, slot, S)  # S is out of bounds: dropped
        return queue._replace(**{
            name: jax.tree_util.tree_map(lambda a, x: a.at[idx].set(x, mode="drop"),
                                         getattr(queue, name), getattr(st, name))
            for name in fields})

    def refill(c):
        (st, r, rnorm, r_finite), slot, nxt, queue = c
        finished = (st.status != RUNNING) & (slot >= 0)
        # a finished lane's result; q_prev and the method's carry matter only while running
        queue = write_back(queue, st, finished, slot, _RESULT_FIELDS)
        src = nxt + jnp.cumsum(finished, dtype=jnp.int32) - 1
        load = finished & (src < count)
        row = jnp.minimum(src, S - 1)
        # a queued row is a fresh guess (its q0 and the updates it has taken)
        fresh = init_state(queue.q[row], opts, k=queue.k[row])
        fresh = fresh._replace(status=queue.status[row])
        st = _where_lanes(load, fresh, st)
        r, rnorm, r_finite = _where_lanes(load, _residuals(f, st.q), (r, rnorm, r_finite))
        slot = jnp.where(load, src, jnp.where(finished, -1, slot))
        nxt = jnp.minimum(nxt + _count(finished), count)
        return (st, r, rnorm, r_finite), slot, nxt, queue

    def cond(c):
        (st, *_), _, nxt, _ = c
        running = _running(st.status)
        return (nxt < count) | ((running > 0) & (running > exit_active))

    def body(c):
        lanes_c, slot, nxt, queue = c
        st = lanes_c[0]
        n_finished = _count((st.status != RUNNING) & (slot >= 0))
        idle = _running(st.status) == 0
        c = jax.lax.cond((nxt < count) & ((n_finished >= refill_at) | idle), refill,
                         lambda c: c, c)
        lanes_c, slot, nxt, queue = c
        return _pass(f, solver, opts, tolerance, False, (*lanes_c, None))[:4], slot, nxt, queue

    slot = jnp.arange(lanes, dtype=jnp.int32)
    first = jax.tree_util.tree_map(lambda a: a[:lanes], queue)
    loaded = slot < count
    first = first._replace(status=jnp.where(loaded, first.status, Status.CONVERGED))
    slot = jnp.where(loaded, slot, -1)
    nxt = jnp.minimum(jnp.asarray(lanes, jnp.int32), count)
    c = ((first, *_residuals(f, first.q)), slot, nxt, queue)
    (st, *_), slot, _, queue = jax.lax.while_loop(cond, body, c)
    return write_back(queue, st, slot >= 0, slot)


def phases(opts: Options) -> tuple[Options, ...]:
    """The kernel runs behind a public method: "auto" is Newton passes that hand a lane in
    trouble over ("handoff"), then Levenberg-Marquardt passes from the guesses handed over."""
    if opts.method == "auto":
        return opts._replace(method="handoff"), opts._replace(method="lm")
    return (opts,)


def restart(status, k, q0s, later: Options, xp=jnp) -> State:
    """Lanes back at their guesses ``q0s`` for the passes of ``later``, counting on from the
    ``k`` updates they took: running where ``status`` is HANDOFF, finished elsewhere."""
    fresh = init_state(q0s, later, k=k)
    return fresh._replace(status=xp.where(status == HANDOFF, RUNNING, status))


def run_phases(cons, solver, opts: Options, q0s, t, params, atol, rtol) -> State:
    """Every row of ``q0s`` through all phases of ``opts.method``, each to the end: one
    traceable program (what a single solve, a traced batch and a kinematic sweep run)."""
    first, *rest = phases(opts)
    done = jnp.zeros((), jnp.int32)
    st = run_lanes(cons, solver, first, init_state(q0s, first), t, params, atol, rtol, done)
    for later in rest:
        hand = st.status == HANDOFF

        def run_later(st=st, hand=hand, later=later):
            out = run_lanes(cons, solver, later, restart(st.status, st.k, q0s, later), t,
                            params, atol, rtol, done)
            return merge_lanes(hand, out, st)

        # only when a lane was handed on: a phase costs an evaluation of C and C_q even with
        # no lane to run (a kinematic sweep's time, where Newton converges, skips it)
        st = jax.lax.cond(jnp.any(hand), run_later, lambda st=st: st)
    return st


def merge_lanes(mask, new: State, old: State, xp=jnp) -> State:
    """Per lane, the fields of ``new`` where ``mask``, else those of ``old`` (``old``'s
    extra: the carry of a finished phase is not needed)."""
    def pick(a, b):
        return xp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return State(*(pick(a, b) for a, b in zip(new[:-1], old[:-1], strict=True)), old.extra)
