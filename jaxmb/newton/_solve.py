"""The public entry points :func:`solve` and :func:`solve_batch`: argument checks, the choice of
step solver, and the compiled programs they run."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import _speed, solvers
from .._compile import kernel
from .._validation import (
    batch_of_coordinates,
    coordinates,
    is_traced,
    max_iterations,
    nonnegative,
    positive_int,
    renamed,
    staging,
    time_scalar,
)
from ..constraints import as_constraints
from ._implicit import implicit
from ._kernel import (
    DEFAULT_MAX_ITER,
    METHODS,
    Options,
    resolve_tolerances,
    run_phases,
)
from ._scheduler import (
    DEFAULT_MEMORY,
    _progress_reporter,
    chunk_threads,
    lanes_per_chunk,
    run_batch,
)
from ._sharding import batch_params_axis, resolve_devices
from ._types import RUNNING, Solution, Status

__all__ = ["options", "solve", "solve_batch"]


def _on_device(x):
    """A parameter as a JAX array, as ``jnp.asarray`` gives it, but by a transfer: an eager
    ``jnp.asarray`` compiles a conversion per shape and dtype in a fresh process (20 ms each)."""
    if isinstance(x, jax.Array):
        return x
    if isinstance(x, (bool, int, float, complex)):
        return jax.device_put(x)  # a Python number stays weakly typed, as jnp.asarray keeps it
    return jax.device_put(np.asarray(x))


def _solution(cons, st, t, params) -> Solution:
    """The :class:`Solution` of a final state, q carrying its implicit-function tangent
    (zero where it did not converge)."""
    q = jax.vmap(lambda q_, ok, t_, p_: implicit(cons, q_, ok, t_, p_),
                 in_axes=(0, 0, None, None))(st.q, st.status == Status.CONVERGED, t, params)
    return Solution(q, st.status, st.k, st.residual_norm, st.step_norm)


@kernel(static_argnames=("cons", "solver", "opts"))
def _batch_jit(cons, solver, opts, q0s, t, params, atol, rtol):
    """All phases of ``opts.method`` for every row of ``q0s``, in one traceable program."""
    atol, rtol = resolve_tolerances(q0s.dtype, atol, rtol)
    q0_, t_, p_ = jax.lax.stop_gradient((q0s, t, params))
    st = run_phases(cons, solver, opts, q0_, t_, p_, atol, rtol)
    return _solution(cons, st, t, params)


def options(atol, rtol, max_steps, damped, method) -> Options:
    """The kernel's static options, checked (``max_steps=None``: the method's default)."""
    nonnegative(atol=atol, rtol=rtol)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    max_steps = DEFAULT_MAX_ITER[method] if max_steps is None else max_iterations(max_steps)
    return Options(max_steps, bool(damped), method, buffered=_speed.enabled("buffering"))


_OPTIONS_DOC = """
      atol, rtol: stop when ``max|C| <= atol + rtol * ||C_q||_inf * max(1, ||q||_inf)``.
        ``None`` uses :func:`default_tolerances` of the guesses' dtype.
      max_steps: maximum number of updates, Newton steps and Levenberg-Marquardt passes
        together; ``None``: 50 for "newton", 100 for "auto" and "lm".
      method: "auto" (the default): Newton steps, and for a guess whose Newton step is
        singular or leaves the domain of C, or whose max|C| has not improved for 16 steps,
        or that has not converged in 25, Levenberg-Marquardt passes from the guess itself
        (a guess converges when either method takes it to a root; where Newton converges
        without stalling in at most 25 steps, "auto" is Newton, step for step); "newton":
        Newton steps only (a guess in such trouble stops with SINGULAR_JACOBIAN, NONFINITE or
        MAX_STEPS); "lm": Levenberg-Marquardt from the start. The globalised methods
        stop a guess at a local minimum of |C| that is not a root with
        ``Status.LOCAL_MINIMUM``.
      damped: backtrack each Newton step on ||C||^2 (Armijo halving, at most 12 halvings).
        Costs extra evaluations of C per iteration. Off by default.
      linear_solver: how each Newton step solves C_q dq = -C (see :mod:`jaxmb.solvers`).
        "auto" (the default) reads the structural pattern of C_q from the program of C (no
        values needed, so also under a user's ``jit``, ``vmap`` or ``grad``) and takes banded
        steps where C_q is banded after reordering and the band pays (square, n >= 16: chains
        of bodies), else block substitution where C_q orders block triangular with blocks of
        at most 8 (n <= 32: small mechanisms), else unrolled elimination for square n <= 4,
        else dense LU; non-square systems take SVD least-squares (m > n) or minimum-norm
        (m < n) steps. Or one of "lu", "gauss", "band", "btf", "lstsq" to ask for one; a
        structured one where the structure does not allow it (no band, a block above 8,
        "gauss" for n > 4) gives "lu"."""


@renamed(max_iter="use max_steps=")
def solve(fn_or_cons, q0, t=0.0, params=None, *, atol=None, rtol=None,
          max_steps: int | None = None, method: str = "auto", damped: bool = False,
          linear_solver: str = "auto") -> Solution:
    q0 = coordinates(q0, "q0")
    cons = as_constraints(fn_or_cons)
    opts = options(atol, rtol, max_steps, damped, method)
    t = time_scalar(t, q0.dtype)
    if is_traced(q0, t, params) or staging():
        sol = _traced_solve(cons, opts, q0[None], t, params, atol, rtol, linear_solver)
        return jax.tree_util.tree_map(lambda a: a[0], sol)
    # one guess is a batch of one, through the host's chunk loop (a later phase compiles only
    # when the guess reaches it)
    fields = _host_solve(cons, opts, np.asarray(q0)[None], t, params, atol, rtol,
                         linear_solver, 1, None, False, None, None)
    return Solution(*(jax.device_put(f[0]) for f in fields))


solve.__doc__ = """Solve C(q, t[, params]) = 0 for q by Newton-Raphson from one initial guess.

    Args:
      fn_or_cons: ``fn(q, t)`` / ``fn(q, t, params)`` or a :class:`jaxmb.Constraints`.
      q0: initial guess, shape ``(n,)``; its dtype sets the precision.
      t: time (scalar).
      params: pytree passed to ``fn`` as the third argument (omit for ``fn(q, t)``).""" + \
    _OPTIONS_DOC + """

    Returns:
      :class:`Solution` with ``q`` of shape ``(n,)``, its :class:`Status` code ``status``
      (CONVERGED, MAX_STEPS, SINGULAR_JACOBIAN, NONFINITE or LOCAL_MINIMUM), ``ok``,
      ``steps``, ``residual_norm`` and ``step_norm``.

    Jit-compiled; also works inside a user's ``jit`` and ``vmap``. ``jax.grad`` and
    ``jax.jacfwd`` of ``sol.q`` with respect to ``t`` and ``params`` follow the implicit
    function theorem at the solution (one linear solve with C_q); they are zero where the
    solve did not converge or C_q is singular.

    Example::

        m = jaxmb.models.seed_task4()
        sol = jaxmb.solve(m.constraints, m.q0, 0.0, m.params)
        sol.q, bool(sol.ok), int(sol.steps)    # [5, 0.9273], True, 5
    """


@renamed(max_iter="use max_steps=")
def solve_batch(fn_or_cons, q0s, t=0.0, params=None, *, batch_params: bool = False,
                atol=None, rtol=None,
                max_steps: int | None = None, method: str = "auto", damped: bool = False,
                linear_solver: str = "auto", chunk_size: int | None = None,
                memory_budget: int | None = None, progress=False, devices=None,
                threads: int | None = None) -> Solution:
    cons = as_constraints(fn_or_cons)
    mesh, out_sharding = resolve_devices(devices, q0s)
    q0s = batch_of_coordinates(q0s)
    opts = options(atol, rtol, max_steps, damped, method)
    t = time_scalar(t, q0s.dtype)
    if batch_params_axis(params, q0s.shape[0], batch_params) == 0:
        if mesh is not None or threads not in (None, 1):
            raise ValueError("batch_params=True runs its chunks one after another on one "
                             "device: leave devices and threads at None, and give q0s on one "
                             "device")
        return _per_guess_params_solve(cons, opts, q0s, t, params, atol, rtol, linear_solver,
                                       chunk_size, memory_budget, progress)
    if is_traced(q0s, t, params) or staging():
        return _traced_solve(cons, opts, q0s, t, params, atol, rtol, linear_solver)
    fields = _host_solve(cons, opts, q0s, t, params, atol, rtol, linear_solver, chunk_size,
                         memory_budget, progress, mesh, threads)
    if out_sharding is not None:
        q_sharding, lane_sharding = out_sharding
        return Solution(jax.device_put(fields[0], q_sharding),
                        *(jax.device_put(f, lane_sharding) for f in fields[1:]))
    return Solution(*(jax.device_put(f) for f in fields))


def _traced_solve(cons, opts, q0s, t, params, atol, rtol, linear_solver):
    """Inside a user's jit or grad: one traced loop over all guesses (every guess then runs as
    long as the slowest), differentiable."""
    solver = solvers.select(cons, jax.ShapeDtypeStruct(q0s.shape[1:], q0s.dtype), t, params,
                            linear_solver)
    return _batch_jit(cons, solver, opts, jnp.asarray(q0s), t, params, atol, rtol)


@kernel(static_argnames=("cons", "solver", "opts"))
def _per_guess_jit(cons, solver, opts, q0s, t, params, atol, rtol):
    """Every row of ``q0s`` with its own row of ``params``: the kernel of one guess, mapped."""
    def one(q0, p):
        sol = _batch_jit(cons, solver, opts, q0[None], t, p, atol, rtol)
        return jax.tree_util.tree_map(lambda a: a[0], sol)

    return jax.vmap(one)(q0s, params)


def _per_guess_params_solve(cons, opts, q0s, t, params, atol, rtol, linear_solver, chunk_size,
                            memory_budget, progress):
    """solve_batch with one parameter set per guess: chunks of ``chunk_size`` guesses through
    one compiled program (the last chunk padded), or all at once inside a user's trace."""
    lane = jax.ShapeDtypeStruct(q0s.shape[1:], q0s.dtype)
    first = jax.tree_util.tree_map(lambda x: x[0], params)
    solver = solvers.select(cons, lane, t, first, linear_solver)
    if is_traced(q0s, t, params) or staging():
        return _per_guess_jit(cons, solver, opts, jnp.asarray(q0s), t, params, atol, rtol)
    B = q0s.shape[0]
    if chunk_size is None:
        lanes = lanes_per_chunk(solver, q0s.dtype.itemsize, memory_budget or DEFAULT_MEMORY)
    else:
        lanes = positive_int(chunk_size, "chunk_size")
    if B == 0:
        return _per_guess_jit(cons, solver, opts, jnp.asarray(q0s), t, params, atol, rtol)
    # a power of two, as the scheduler's chunks: a new B reuses the compiled program
    lanes = max(1, min(lanes, 1 << (B - 1).bit_length()))
    params = jax.tree_util.tree_map(np.asarray, params)
    report = _progress_reporter(progress, B)
    status = np.full(B, RUNNING, np.int32)
    chunks = range(0, B, lanes)
    parts = []  # every chunk is dispatched before any is read back, unless progress asks
    for i, start in enumerate(chunks):
        rows = np.arange(start, start + lanes).clip(max=B - 1)  # the last chunk padded
        parts.append(_per_guess_jit(cons, solver, opts, jnp.asarray(q0s[rows]), t,
                                    jax.tree_util.tree_map(lambda x, r=rows: x[r], params),
                                    atol, rtol))
        if progress:
            status[start:start + lanes] = np.asarray(parts[-1].status)[:B - start]
            report(1, i + 1, len(chunks), status)
    return Solution(*(jax.device_put(np.concatenate([np.asarray(a) for a in f])[:B])
                      for f in zip(*parts, strict=True)))


def _host_solve(cons, opts, q0s, t, params, atol, rtol, linear_solver, chunk_size,
                memory_budget, progress, mesh, threads):
    """The host's chunk loop over the rows of the NumPy array ``q0s``: the fields of the
    :class:`Solution`, as NumPy arrays."""
    dtype = q0s.dtype
    atol, rtol = resolve_tolerances(dtype, atol, rtol)
    params = jax.tree_util.tree_map(_on_device, params)
    solver = solvers.select(cons, jax.ShapeDtypeStruct(q0s.shape[1:], dtype), t, params,
                            linear_solver)
    memory_budget = memory_budget or DEFAULT_MEMORY
    if chunk_size is None:
        lanes = lanes_per_chunk(solver, dtype.itemsize, memory_budget)
    else:
        lanes = positive_int(chunk_size, "chunk_size")
    threads = chunk_threads(solver, dtype.itemsize, lanes, memory_budget,
                            None if threads is None else positive_int(threads, "threads"))
    state = run_batch(cons, solver, opts, q0s, t, params, atol, rtol, lanes, mesh, progress,
                      threads)
    return [state.q, state.status, state.k, state.residual_norm, state.step_norm]


solve_batch.__doc__ = """Solve C(q, t) = 0 from many initial guesses ``q0s`` of shape ``(B, n)``.

    ``t`` and ``params`` are shared by all guesses, or one parameter set per guess with
    ``batch_params=True``. Returns a :class:`Solution` whose fields have the batch as their
    leading axis; every guess has its own status, and a failed guess never changes the result
    of another.

    The guesses run through one compiled kernel in chunks of bounded memory, several chunks
    at once on a multi-core CPU, and finished guesses leave their chunk early, so a few slow
    guesses do not hold up the batch (the scheduler is described in docs/design.md). Inside a
    user's ``jit`` or ``grad`` (traced arguments) all guesses run in one traced loop instead:
    differentiable like :func:`solve`, but every guess then runs as long as the slowest.

    Args:
      fn_or_cons, q0s, t, params: as for :func:`solve`, with ``q0s`` of shape ``(B, n)``.
      batch_params: ``True``: every leaf of ``params`` has a leading axis of length B, one
        parameter set per guess (a design sweep); the guesses then run in chunks of
        ``chunk_size`` through one compiled program, the guesses of a chunk together until
        the slowest of them stops, one chunk after another on one device (``threads`` and
        ``devices`` do not apply).""" + \
    _OPTIONS_DOC + """
      chunk_size: guesses per kernel call; default from ``memory_budget``, at most 4096.
      memory_budget: bytes the working set of one chunk may take (default 256 MiB); sets the
        default chunk size from the sizes of C and C_q, and caps ``threads`` so that the
        chunks running at once stay within it too.
      threads: how many chunks run at once on one device, each from its own host thread.
        ``None`` (the default): one per CPU core this process may use when JAX's default
        backend is the CPU, where one kernel call keeps about one core busy; 1 on GPUs and
        TPUs. Results do not depend on it: every guess takes the same steps whichever chunk
        it runs in. Phases that call LAPACK (dense LU steps, Levenberg-Marquardt above 8
        coordinates, or a C that uses ``jax.numpy.linalg``) run one chunk at a time, since
        jaxlib's batched CPU LAPACK kernels can deadlock when called concurrently.
      progress: ``True`` prints progress to stderr when a batch runs longer than 2 s; or a
        callable ``progress(done, total)`` called after each chunk.
      devices: ``None`` (one device, or the devices ``q0s`` is already sharded over), ``"all"``
        (``jax.devices()``), or a list of devices to spread the guesses over (a batch that
        does not divide evenly is padded and the padding removed; a sharded ``q0s`` gives
        results with the same sharding). Guesses where Newton is well conditioned end with
        the same status and step count as on one device and floats equal to a few ulps (the
        sharded program is compiled apart); a guess that wanders chaotically for many
        steps may take another path.

    Returns:
      :class:`Solution` with ``q`` of shape ``(B, n)`` and a ``status``, ``ok``, ``steps``,
      ``residual_norm`` and ``step_norm`` per guess.

    Example::

        m = jaxmb.models.four_bar()
        q0s = m.q0 + np.random.default_rng(0).normal(size=(1000, m.q0.size))
        sols = jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params)
        print(sols.summary())
        modes = jaxmb.unique_solutions(sols)
    """
