"""The host loop of :func:`jaxmb.solve_batch`: chunks, straggler packing, progress.

The guesses go through one compiled kernel in chunks of a fixed power-of-two size, so a new
batch size reuses the compiled kernel and memory stays bounded by the chunk. A chunk returns
once a quarter of its lanes have finished, and the lanes still running are packed into fewer
chunks (of 64 lanes once they no longer half fill a big one): neither finished nor slow guesses
keep a chunk iterating. On a CPU the chunks of a round run on several host threads at once
(one XLA execution each, returning once three quarters of their lanes have finished, and run
to the end once the round has no more chunks than threads), since one execution of the kernel
keeps about one core busy. Over several devices, each device first takes a queue of up to
QUEUE_CHUNKS chunks' worth of guesses through lanes that refill themselves (one call instead of
one per chunk), and the stragglers it leaves go through the chunks as above.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, wait

import jax
import jax.extend.core as jcore
import numpy as np

from .. import _speed, solvers
from .._compile import abstract_key, kernel, per_function
from .._jaxpr import subjaxprs
from ..solvers import StepSolver
from ._kernel import init_state, phases, restart, run_lanes
from ._lm import UNROLL_MAX_N as LM_UNROLL_MAX_N
from ._sharding import put_sharded, queue_sharded, segment_sharded
from ._types import HANDOFF, RUNNING, Status

logger = logging.getLogger("jaxmb")

__all__ = ["chunk_threads", "lanes_per_chunk", "run_batch"]

EXIT_FRACTION = 0.75  # a chunk returns once its running lanes are down to this fraction
# ... when chunks run concurrently: a call's host work (gathering, handing over, writing back)
# then holds up the other threads, so fewer, longer calls pay (task 4 and the slider-crank ran
# 10-25 % faster at 0.25 or 0.1 than at 0.75 on 2 cores; the 30-link loop best at 0.25)
CONCURRENT_EXIT_FRACTION = 0.25
SMALL_CHUNK = 64
MAX_CHUNK = 4096
DEFAULT_MEMORY = 256 * 2**20
# working set per chunk: larger chunks pay less per-call overhead, smaller ones stay in cache;
# the 30-coordinate loop ran 3-10 % faster in 1024-lane chunks (32 MiB) than in 512
CACHE_TARGET = 32 * 2**20


def lanes_per_chunk(solver: StepSolver, itemsize: int, memory_budget: int) -> int:
    """Lanes per kernel call: a power of two in [64, 4096], small enough that a chunk's
    working set stays near the CPU caches, where the kernel runs fastest, and never above
    ``memory_budget`` bytes."""
    cached, needed = solver.lane_words()
    c = max(min(CACHE_TARGET // (itemsize * cached), int(memory_budget) // (itemsize * needed)),
            1)
    c = 1 << (c.bit_length() - 1)
    return int(min(max(c, SMALL_CHUNK), MAX_CHUNK))


def chunk_threads(solver: StepSolver, itemsize: int, lanes: int, memory_budget: int,
                  threads: int | None) -> int:
    """How many chunks may run at once: ``threads``, or by default one per CPU core this
    process may use when the default backend is the CPU (1 on accelerators, whose executions
    queue on the device anyway), and never more than ``memory_budget`` holds."""
    if threads is None:
        if jax.default_backend() != "cpu" or not _speed.enabled("threads"):
            return 1
        threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") \
            else os.cpu_count() or 1
    _, needed = solver.lane_words()
    fit = int(memory_budget) // max(lanes * itemsize * needed, 1)
    return int(max(1, min(threads, fit)))


# primitives XLA compiles into its own code on the CPU (no call into a library such as LAPACK,
# nor back into Python); any other primitive in C makes its chunks run one at a time
_XLA_NATIVE = frozenset("""
    abs acos acosh add and argmax argmin asin asinh atan atan2 atanh bitcast_convert_type
    broadcast_in_dim cbrt ceil clamp closed_call complex concatenate cond conj
    convert_element_type copy
    copy_p cos cosh cumlogsumexp cummax cummin cumprod cumsum custom_jvp_call custom_vjp_call
    custom_vjp_call_jaxpr digamma div dot_general dynamic_slice dynamic_update_slice eq erf
    erf_inv erfc exp exp2 expand_dims expm1 floor gather ge gt igamma imag integer_pow iota
    is_finite jit le lgamma log log1p logistic lt max min mul ne neg nextafter not or pad pjit
    optimization_barrier population_count pow real reduce_and reduce_max reduce_min reduce_or
    reduce_precision reduce_prod reduce_sum reduce_xor rem remat reshape rev round rsqrt scan
    scatter scatter-add scatter_add scatter_max scatter_min scatter_mul select_and_gather_add
    select_n shift_left shift_right_arithmetic
    shift_right_logical sign sin sinh slice sort split sqrt square squeeze stack stop_gradient
    sub tan tanh transpose while xor
""".split())


def _foreign(jaxpr: jcore.Jaxpr) -> set:
    """The primitives of a jaxpr, and of those nested in it (a cond's branches, a loop's
    body), that are not in ``_XLA_NATIVE``."""
    names = set()
    for eqn in jaxpr.eqns:
        if eqn.primitive.name not in _XLA_NATIVE:
            names.add(eqn.primitive.name)
        for sub in subjaxprs(eqn.params):
            names |= _foreign(sub)
    return names


def _identity(cons):
    return cons.fn, cons.jacobian


@per_function(_identity)
def _foreign_in_c(cons, tree, avals):
    """:func:`_foreign` of the program of C, once per function and shapes (the walk would
    otherwise cost every call about 0.15 ms)."""
    return frozenset(_foreign(solvers._program(cons, tree, avals).jaxpr))


def _not_concurrent(cons, solver: StepSolver, opts, lane, t, params) -> str | None:
    """Why a phase's chunks may not run as concurrent executions, or None where they may:
    only where their passes stay inside XLA's own code. The dense and least-squares step
    solvers, Levenberg-Marquardt's damped solve above UNROLL_MAX_N and a C that uses
    ``jax.numpy.linalg`` call LAPACK, whose batched CPU kernels spread a call over the thread
    pool that the executions themselves run on: concurrent calls can starve each other into a
    deadlock. A primitive jaxmb does not know counts as such a call."""
    if solver.calls_lapack:
        return f"the {solver.name!r} step solver calls LAPACK"
    if opts.method == "lm" and lane.shape[0] > LM_UNROLL_MAX_N:
        return f"Levenberg-Marquardt's damped solve calls LAPACK above {LM_UNROLL_MAX_N} " \
               "coordinates"
    foreign = _foreign_in_c(cons, *abstract_key((lane, t, params)))
    if foreign:
        return f"C uses {', '.join(sorted(foreign))}, which may call outside XLA's own code"
    return None


_POOLS: dict = {}  # threads -> the pool chunks run on, made at the first concurrent round
_POOL_LOCK = threading.Lock()
# held by a phase's first call of a chunk size (tracing, compiling and loading or storing
# the kernel, not its execution), so that concurrent chunks never race a kernel's first compile
_FIRST_CALL = threading.Lock()


def _pool(threads: int) -> ThreadPoolExecutor:
    with _POOL_LOCK:
        pool = _POOLS.get(threads)
        if pool is None:
            pool = _POOLS[threads] = ThreadPoolExecutor(threads,
                                                        thread_name_prefix="jaxmb-chunk")
        return pool


QUEUE_CHUNKS = 16  # a queue call takes up to this many chunks' worth of guesses
REFILL_FRACTION = 8  # lanes refill once 1/REFILL_FRACTION of them have finished


@kernel(static_argnames=("cons", "solver", "opts"))
def _segment(cons, solver, opts, state, t, params, atol, rtol, exit_active):
    return run_lanes(cons, solver, opts, state, t, params, atol, rtol, exit_active)


def _run_queues(cons, solver, opts, state, t, params, atol, rtol, lanes, mesh, report):
    """The rows of the host state through every device's refilling lanes
    (:func:`~jaxmb.newton._kernel.run_queue`), in calls of a power-of-two number of chunks'
    worth of rows per device (at most QUEUE_CHUNKS, the last call padded), so a new batch size
    reuses the compiled kernels. Rows left running come back RUNNING."""
    B = state.q.shape[0]
    n_dev = mesh.devices.size
    per_dev = lanes * min(QUEUE_CHUNKS, 1 << (-(-B // (lanes * n_dev)) - 1).bit_length())
    rows = per_dev * n_dev
    refill_at = np.int32(max(1, lanes // REFILL_FRACTION))
    exit_active = np.int32(int(lanes * (1.0 - EXIT_FRACTION)))
    outs = []
    for lo in range(0, B, rows):
        n = min(rows, B - lo)
        # each device's share: an equal part of the n rows, padded to per_dev
        share = -(-n // n_dev)
        counts = np.clip(n - share * np.arange(n_dev), 0, share).astype(np.int32)

        def take(a, lo=lo, counts=counts, share=share):
            parts = []
            for d, c in enumerate(counts):
                x = a[lo + d * share:lo + d * share + c]
                x = x if c else a[:1]
                parts.append(x if c == per_dev else np.concatenate(
                    [x, np.repeat(x[:1], per_dev - len(x), axis=0)]))
            return np.concatenate(parts)

        sub = jax.tree_util.tree_map(take, state)
        out = queue_sharded(cons, solver, opts, mesh, put_sharded(sub, mesh),
                            put_sharded(counts, mesh), t, params, atol, rtol, lanes, refill_at,
                            exit_active)
        outs.append((lo, counts, share, out))
    for lo, counts, share, out in outs:
        for a, b in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(out),
                        strict=True):
            b = np.asarray(b)
            for d, c in enumerate(counts):
                a[lo + d * share:lo + d * share + c] = b[d * per_dev:d * per_dev + c]
        report(0, 1, 1, state.status)


def _lanes(idx):
    """``idx`` (sorted lane numbers) as a slice when it is a contiguous run: slicing copies
    nothing, fancy indexing copies every lane."""
    if idx.size and idx[-1] - idx[0] + 1 == idx.size:
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def _rows(a):
    """``a`` (lanes first) as a 1-D array with one opaque item per lane, a view of the same
    memory, where ``a`` is C-contiguous with more than one axis: NumPy's fancy indexing moves
    such items about ten times faster than the rows of a 2-D array (4096 rows of two floats:
    7 instead of 80 us), and the bytes are the same."""
    if a.ndim < 2 or not a.flags.c_contiguous or not a.size:
        return a
    flat = a.reshape(a.shape[0], -1)
    return flat.view(np.dtype((np.void, a.itemsize * flat.shape[1]))).reshape(a.shape[0])


def _gather(state, idx, size):
    """The lanes idx of the host state as one chunk of ``size`` lanes (padding inactive)."""
    pad = size - idx.size
    sel = _lanes(idx)

    def take(a):
        x = a[sel] if isinstance(sel, slice) else np.take(a, sel, axis=0)
        return np.concatenate([x, np.repeat(x[:1], pad, axis=0)]) if pad else x

    chunk = jax.tree_util.tree_map(take, state)
    if pad:  # the padding lanes are finished from the start
        chunk = chunk._replace(status=np.concatenate(
            [chunk.status[:idx.size], np.full(pad, Status.CONVERGED, np.int32)]))
    return chunk


def _scatter(state, idx, out):
    """Write the first idx.size lanes of the chunk ``out`` to the lanes idx of the host
    state (each call its own lanes: concurrent chunks never write the same rows)."""
    sel = _lanes(idx)
    for a, b in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(out),
                    strict=True):
        b = np.asarray(b)[: idx.size]
        rows = _rows(a)
        if isinstance(sel, slice) or rows is a:
            a[sel] = b
        else:
            rows[sel] = _rows(np.ascontiguousarray(b, a.dtype))


def run_batch(cons, solver, opts, q0s, t, params, atol, rtol, lanes, mesh, progress,
              threads=1):
    """Solve the rows of the host array ``q0s`` in chunks of ``lanes`` (per device when
    ``mesh`` is given), through every phase of ``opts.method``: the guesses a phase hands over
    go through the next as a batch of their own, so its kernel compiles only when some guess
    needs it. Up to ``threads`` chunks run at once on one device. Returns the final host
    :class:`State` (without the phases' carries)."""
    report = _progress_reporter(progress, q0s.shape[0])
    first, *rest = phases(opts)
    state = _run_phase(cons, solver, first, init_state(q0s, first), t, params, atol, rtol,
                       lanes, mesh, report, threads)
    for later in rest:
        hand = np.flatnonzero(state.status == HANDOFF)
        if not hand.size:
            continue
        sub = restart(state.status[hand], state.k[hand], q0s[hand], later, xp=np)

        def seen(rounds, i, n_chunks, status, hand=hand):
            whole = state.status.copy()
            whole[hand] = status
            report(rounds, i, n_chunks, whole)

        sub = _run_phase(cons, solver, later, sub, t, params, atol, rtol, lanes, mesh, seen,
                         threads)
        for a, b in zip(state[:-1], sub[:-1], strict=True):
            a[hand] = b
    return state


def _run_phase(cons, solver, opts, state, t, params, atol, rtol, lanes, mesh, report,
               threads):
    """The chunk loop of one phase over the host state (updated in place)."""
    B, n = state.q.shape
    n_dev = 1 if mesh is None else mesh.devices.size
    if mesh is not None and B > lanes * n_dev and _speed.enabled("queue"):
        # over several devices, refilling lanes: one call per device for many chunks, where
        # a call per chunk spends more time handing lanes to the devices than they save
        _run_queues(cons, solver, opts, state, t, params, atol, rtol, lanes, mesh, report)
        pending = np.flatnonzero(state.status == RUNNING)
    else:
        pending = np.arange(B)
    if threads > 1 and mesh is None:
        why = _not_concurrent(cons, solver, opts, jax.ShapeDtypeStruct((n,), state.q.dtype),
                              t, params)
        if why:
            logger.info("jaxmb: solve_batch runs its chunks one at a time, not on %d threads: "
                        "%s", threads, why)
            threads = 1
    elif threads > 1:
        threads = 1  # over several devices each device runs an execution of its own
    exit_fraction = EXIT_FRACTION if threads == 1 else CONCURRENT_EXIT_FRACTION
    small = min(SMALL_CHUNK, lanes)
    rounds = 0
    called = set()  # chunk sizes whose kernel this phase has called
    while pending.size:
        rounds += 1
        # big chunks (``lanes`` per device, each device running its own loop) while the
        # running guesses fill them at least half; then chunks of ``small`` lanes
        big = pending.size * 2 >= lanes * n_dev and lanes > small
        # a few stragglers are not worth the hand-over to several devices
        sharded = mesh is not None and big
        size = (lanes if big else small) * (n_dev if sharded else 1)
        # the last round runs to the end: one chunk, or one per thread when they run at once
        # (a quarter left by each chunk would otherwise go on in small chunks, whose kernel
        # then compiles too)
        last = pending.size <= size * (1 if sharded else threads)

        def run(idx, size=size, last=last, sharded=sharded):
            exit_active = np.int32(0 if last
                                   else (idx.size * exit_fraction) // (n_dev if sharded else 1))
            chunk = _gather(state, idx, size)
            if sharded:
                return segment_sharded(cons, solver, opts, mesh, put_sharded(chunk, mesh), t,
                                       params, atol, rtol, exit_active)
            if size in called:
                return _segment(cons, solver, opts, chunk, t, params, atol, rtol, exit_active)
            with _FIRST_CALL:
                out = _segment(cons, solver, opts, chunk, t, params, atol, rtol, exit_active)
                called.add(size)
            return out

        parts = [pending[lo:lo + size] for lo in range(0, pending.size, size)]
        if threads > 1 and len(parts) > 1:
            def run_and_scatter(idx):
                out = jax.block_until_ready(run(idx))
                _scatter(state, idx, out)

            pool = _pool(threads)
            futures = [pool.submit(run_and_scatter, idx) for idx in parts]
            try:
                for i, fut in enumerate(futures):
                    fut.result()
                    report(rounds, i + 1, len(parts), state.status)
            except BaseException:
                for fut in futures:  # nothing keeps writing once the error is raised
                    fut.cancel()
                wait(futures)
                raise
        else:
            outs = [(idx, run(idx)) for idx in parts]
            for i, (idx, out) in enumerate(outs):
                _scatter(state, idx, out)
                report(rounds, i + 1, len(outs), state.status)
        pending = pending[state.status[pending] == RUNNING]
    return state


def _progress_reporter(progress, total):
    if callable(progress):
        def report(rounds, i, n_chunks, status):
            progress(int(np.sum(status >= 0)), total)
        return report
    if not progress:
        return lambda *a: None
    start = time.perf_counter()
    last = [start]

    def report(rounds, i, n_chunks, status):
        now = time.perf_counter()
        if now - start < 2.0 or (now - last[0] < 1.0 and i < n_chunks):
            return
        last[0] = now
        done = int(np.sum(status >= 0))
        print(f"\rsolve_batch: {done:,}/{total:,} guesses finished (round {rounds}, "
              f"chunk {i}/{n_chunks}), {now - start:.1f} s", end="", file=sys.stderr,
              flush=True)
        if i == n_chunks and done == total:
            print(file=sys.stderr)

    return report
