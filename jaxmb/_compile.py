"""How jaxmb compiles its own kernels: ``jax.jit`` plus a few XLA options, chosen by measuring.

Only the programs jaxmb compiles itself (the Newton kernels of ``solve``/``solve_batch`` and the
kinematic sweeps) get these options. Functions a user wraps in ``jax.jit`` compile with whatever
the user asks for, and inside a user's ``jit`` jaxmb's kernels inline into the user's program,
whose options then apply.

The options:

- ``xla_cpu_experimental_ynn_fusion_type = ""``: XLA:CPU (jaxlib 0.10) hands reductions such as
  the row sums and maxima of a chunk of Jacobians to YNNPACK fusions. On the small matrices of
  a Newton step those cost more than XLA's own loops: 12 % of a slider-crank pass went to one
  of them. The empty list turns YNN fusions off; on the four problems of ``benchmarks/newton.py``
  that gave 1 to 34 % more solves per second (three in-process A/B runs), with identical
  statuses and iteration counts.

- ``xla_cpu_use_fusion_emitters = False`` (XLA:CPU's older loop emitters), not always but as
  one of two candidates that :func:`tuned_jit` times against each other. The default emitters
  turn a root concatenation (a user's ``jnp.stack`` of equations, batched by ``vmap``) into a
  loop that evaluates every shared subexpression, sin and cos included, once per output row;
  the older ones evaluate it once per state. gamma of the slider-crank runs about 3 times
  faster with them, the 30-coordinate chain's 0 to 8 % slower, so it is measured per function
  rather than set.

Both were measured on jaxlib 0.10 (:data:`MEASURED_ON`); XLA's CPU backend changes between
releases, so another jaxlib gets neither (its defaults, and nothing timed), until someone
measures again. An option that the compiler refuses (a release without it) is left out from
the first compile that names it in its error, which is then made again without it. Set the
environment variable ``JAXMB_XLA_DEFAULTS=1`` to compile with XLA's defaults anyway (read at
each call, so it can be switched in a running process).
"""

from __future__ import annotations

import collections
import functools
import math
import os
import threading
import time

import jax
import numpy as np

from ._validation import is_traced

__all__ = ["KERNEL_DIR", "MEASURED_ON", "Unkeyable", "abstract_key", "enable_compilation_cache",
           "jaxpr_key", "kernel_directory", "kernel_jit", "kernel_options", "stable_key",
           "stored_kernel", "tuned_jit", "tuning"]

MEASURED_ON = "0.10"  # the jaxlib release (major.minor) the options were measured on
_OPTIONS = (("xla_cpu_experimental_ynn_fusion_type", ""),)
LEGACY_EMITTERS = (("xla_cpu_use_fusion_emitters", False),)
_ENV = "JAXMB_XLA_DEFAULTS"


def tuning() -> bool:
    """Whether jaxmb applies its measured XLA options: on a jaxlib of the measured release
    and unless ``JAXMB_XLA_DEFAULTS`` is set."""
    if os.environ.get(_ENV, "").strip() not in ("", "0"):
        return False
    return _jaxlib_release() == MEASURED_ON


@functools.cache
def _jaxlib_release() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return ".".join(version("jaxlib").split(".")[:2])
    except PackageNotFoundError:
        return ""


_REFUSED: set = set()  # names of the options a compile in this process refused


def _refused(err, options) -> bool:
    """Whether ``err``, raised by a call compiled with ``options``, is the compiler refusing
    some of them ("No such compile option: 'name'", or a value of the wrong type): those are
    left out of every later compile. Checked at the kernels' own compiles rather than by
    compiling a probe, which cost every new process 20-40 ms."""
    text = str(err)
    names = {name for name in options if name in text}
    _REFUSED.update(names)
    return bool(names)


def kernel_options() -> dict:
    """The XLA compiler options jaxmb compiles its kernels with (empty unless
    :func:`tuning`; without those a compile has refused)."""
    if not tuning():
        return {}
    return {name: value for name, value in _OPTIONS if name not in _REFUSED}


def kernel_jit(fun=None, *, static_argnames=(), donate_argnames=()):
    """``jax.jit(fun, static_argnames=..., donate_argnames=...)`` with :func:`kernel_options`.

    The options are decided at the first call, not at import: probing them initialises the XLA
    backend, which must wait until the user has set XLA_FLAGS (forced host devices, say). JAX
    takes compiler options only on a top-level jit, so a call under a transformation (a user's
    jit, grad or vmap: any traced argument) goes to the plain ``jax.jit``, which inlines.
    """
    if fun is None:
        return functools.partial(kernel_jit, static_argnames=static_argnames,
                                 donate_argnames=donate_argnames)
    plain = jax.jit(fun, static_argnames=static_argnames, donate_argnames=donate_argnames)
    compiled = {(): plain}

    @functools.wraps(fun)
    def call(*args, **kwargs):
        options = {} if is_traced(args, kwargs) else kernel_options()
        key = tuple(sorted(options.items()))
        jitted = compiled.get(key)
        if jitted is None:
            jitted = compiled[key] = jax.jit(fun, static_argnames=static_argnames,
                                             donate_argnames=donate_argnames,
                                             compiler_options=options)
        return _call_or_inline(jitted, plain, args, kwargs, options)[0]

    call.lower = plain.lower  # the program as jit lowers it (without the compiler options)
    return call


def _call_or_inline(jitted, plain, args, kwargs=None, options=None):
    """(jitted(*args, **kwargs), True), or (plain(...), False) when ``jitted`` has compiler
    options and is called while a user's jit is tracing (concrete arguments, so not caught by
    :func:`is_traced`): a nested jit takes no options, and the plain one inlines. Also
    (plain(...), False) when the compiler refuses some of ``options``, the options ``jitted``
    was made with (see :func:`_refused`): the refusal comes before anything ran or was donated,
    and later calls leave those options out."""
    kwargs = kwargs or {}
    try:
        return jitted(*args, **kwargs), True
    except Exception as err:
        nested = isinstance(err, ValueError) and "compiler_options" in str(err)
        if jitted is plain or not (nested or (options and _refused(err, options))):
            raise
        return plain(*args, **kwargs), False


_TUNE_ROUNDS = 10
_TUNE_SECONDS = 0.1


class _Tuned:
    """See :func:`tuned_jit`."""

    def __init__(self, fun, variants):
        self._fun = fun
        self._plain = jax.jit(fun)
        self._variants = variants
        self._compiled = {}  # sorted options -> jax.jit(fun, compiler_options=...)
        self.choices = {}  # argument signature -> variant name
        self.timings = {}  # argument signature -> {variant name: seconds of one call}
        functools.update_wrapper(self, fun)

    def variants(self):
        """{name: compiler options} of the variants this jaxlib compiles and times (only
        ``"default"`` with XLA's options when not :func:`tuning`)."""
        if not tuning():
            return {"default": {}}
        base = kernel_options()
        out = {}
        for name, extra in self._variants:
            if not any(k in _REFUSED for k, _ in extra):
                out[name] = {**base, **dict(extra)}
        return out

    def _call(self, options, args):
        """(fun(*args) compiled with ``options``, whether it ran as that compiled program: not
        when a user's jit is tracing around concrete arguments, where a nested jit inlines)."""
        options = {k: v for k, v in options.items() if k not in _REFUSED}
        key = tuple(sorted(options.items()))
        jitted = self._compiled.get(key)
        if jitted is None:
            jitted = self._compiled[key] = (
                jax.jit(self._fun, compiler_options=options) if options else self._plain)
        out, compiled = _call_or_inline(jitted, self._plain, args, options=options)
        return out, compiled and not is_traced(out)

    def __call__(self, *args):
        if is_traced(args):
            return self._plain(*args)
        leaves, tree = jax.tree_util.tree_flatten(args)
        candidates = self.variants()
        if not candidates:
            raise ValueError("tuned_jit: this jaxlib accepts none of the variants' compiler "
                             f"options: {[name for name, _ in self._variants]}")
        # the candidates are part of the key: a choice made under JAXMB_XLA_DEFAULTS=1 does
        # not stand for the tuned case, nor the reverse
        sig = (tree, tuple((np.shape(x), x.dtype if hasattr(x, "dtype") else type(x))
                           for x in leaves), tuple(candidates))
        name = self.choices.get(sig)
        if name in candidates:
            return self._call(candidates[name], args)[0]
        if len(candidates) == 1:
            (name, options), = candidates.items()
            out, compiled = self._call(options, args)
            if compiled:
                self.choices[sig] = name
            return out
        first, compiled = self._call(next(iter(candidates.values())), args)
        if not compiled:  # inlined into a user's jit: nothing to time
            return first
        # First call with this signature: compile every variant and run each once to warm it
        # up, then time them in interleaved rounds (at least one, more while they are quick:
        # up to _TUNE_ROUNDS or _TUNE_SECONDS in all), keep the fastest of each and serve the
        # signature with the fastest variant. The result is the same function either way.
        jax.block_until_ready(first)
        for options in list(candidates.values())[1:]:
            jax.block_until_ready(self._call(options, args)[0])
        times, out, spent = dict.fromkeys(candidates, math.inf), None, 0.0
        for _ in range(_TUNE_ROUNDS):
            for name, options in candidates.items():
                start = time.perf_counter()
                result = jax.block_until_ready(self._call(options, args)[0])
                dt = time.perf_counter() - start
                spent += dt
                if dt < min(times.values()):
                    out = result
                times[name] = min(times[name], dt)
            if spent >= _TUNE_SECONDS:
                break
        self.timings[sig] = times
        self.choices[sig] = min(times, key=times.get)
        return out


def tuned_jit(fun, variants=(("default", ()), ("legacy emitters", LEGACY_EMITTERS))):
    """``jax.jit(fun)`` that picks its XLA options by timing them, once per argument signature.

    At the first call with a given tree of shapes and dtypes, ``fun`` is compiled with
    :func:`kernel_options` plus each variant's options (those this jaxlib accepts), each
    version is run on the call's own arguments (once to warm up, then timed in interleaved
    rounds, blocking until ready: more rounds for quick calls, up to 10 or 0.1 s in all), and
    the fastest serves that signature from then on. ``.choices`` and
    ``.timings`` record the decisions. Under a transformation (any traced argument) it is the
    plain ``jax.jit``, which inlines into the caller; when not :func:`tuning`
    (``JAXMB_XLA_DEFAULTS=1``, or a jaxlib release other than the measured one) it is ``jax.jit``
    with XLA's defaults and nothing is timed.
    """
    return _Tuned(fun, tuple(variants))


def default_cache_directory() -> str:
    """Where :func:`enable_compilation_cache` keeps compiled programs by default:
    ``$JAXMB_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxmb``, else ``~/.cache/jaxmb``."""
    if os.environ.get("JAXMB_CACHE_DIR"):
        return os.environ["JAXMB_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxmb")


def enable_compilation_cache(directory: str | None = None) -> str:
    """Keep compiled programs on disk, so a new process loads them instead of compiling again.

    This turns on JAX's persistent compilation cache (``jax_compilation_cache_dir``) for the
    whole process, for every program, jaxmb's kernels and yours alike, with no minimum
    compile time or size, so small kernels are kept too. A program is found again when its
    code, shapes, dtypes, options, jax version and device are the same; the first call in a
    new process still traces and lowers the function (a fraction of a second), but skips
    XLA's compilation. The kernels of ``solve_batch``, ``kinematic_analysis``, ``simulate``
    and ``simulate_batch`` skip the tracing and lowering too: they are kept lowered in
    ``jaxmb-kernels`` in the same directory (see :func:`stored_kernel`).
    ``directory`` defaults to :func:`default_cache_directory`. Returns the
    directory. The ``jaxmb`` command calls this unless ``JAXMB_NO_CACHE=1`` is set or
    ``--no-cache`` given; importing jaxmb never does.
    """
    directory = os.path.abspath(os.path.expanduser(directory or default_cache_directory()))
    os.makedirs(directory, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return directory


# --------------------------------------------------------------------------------------------
# kernels kept traced and lowered on disk (jax.export), next to the compilation cache


KERNEL_DIR = "jaxmb-kernels"  # under jax_compilation_cache_dir
RUNNERS_KEPT = 256  # loaded kernels a stored kernel keeps in-process, the least recently used go


class Unkeyable(Exception):
    """A static argument has no key that is stable across processes."""


def stable_key(x) -> str:
    """A text that names ``x`` the same in every process: for numbers, strings, tuples,
    NamedTuples, dataclasses, dicts and NumPy arrays (their bytes hashed). Raises
    :class:`Unkeyable` for anything else (a function, say, whose identity is its address)."""
    import dataclasses
    import hashlib

    if x is None or isinstance(x, bool | int | float | str | np.generic):
        return f"{type(x).__name__}:{x!r}"
    if isinstance(x, np.ndarray):
        digest = hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()
        return f"array:{x.shape}:{x.dtype}:{digest}"
    if isinstance(x, tuple | list):
        prefix = type(x).__qualname__ + (f":{x._fields}" if hasattr(x, "_fields") else "")
        return f"{prefix}({','.join(stable_key(v) for v in x)})"
    if isinstance(x, dict):
        items = sorted((stable_key(k), stable_key(v)) for k, v in x.items())
        return f"dict({','.join(f'{k}={v}' for k, v in items)})"
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        fields = ",".join(f"{f.name}={stable_key(getattr(x, f.name))}"
                          for f in dataclasses.fields(x))
        return f"{type(x).__module__}.{type(x).__qualname__}({fields})"
    raise Unkeyable(type(x).__name__)


def _check_printable(jaxpr):
    """Raise Unkeyable when the printed jaxpr would not say everything it computes: a custom
    derivative rule or a callback (Python code that prints by its name only), or any other
    Python callable among an equation's parameters."""
    import jax.extend.core as jcore
    from jax.sharding import AbstractMesh, Mesh

    def walk(value):
        if isinstance(value, jcore.ClosedJaxpr):
            walk(value.jaxpr)
        elif isinstance(value, jcore.Jaxpr):
            for eqn in value.eqns:
                name = eqn.primitive.name
                if "custom" in name or "callback" in name:
                    raise Unkeyable(f"{name} in a jaxpr")
                for v in eqn.params.values():
                    walk(v)
        elif isinstance(value, tuple | list):
            for v in value:
                walk(v)
        elif callable(value) and not isinstance(value, Mesh | AbstractMesh):
            raise Unkeyable(f"a callable in a jaxpr: {type(value).__name__}")

    walk(jaxpr)


def jaxpr_key(closed) -> str:
    """A text naming what a ClosedJaxpr computes, the same in every process: its printed form
    with its constants' values. Raises :class:`Unkeyable` when the print would leave out code
    (custom derivative rules, callbacks)."""
    _check_printable(closed.jaxpr)
    consts = ",".join(stable_key(np.asarray(c)) for c in closed.consts)
    return f"{closed.jaxpr}\n{consts}"


def _leaf_aval(x):
    """(shape, dtype, weak type) of a leaf: an array, a tracer, a Python number or a
    ShapeDtypeStruct; arrays are read directly, without building an abstract value."""
    if isinstance(x, np.ndarray | np.generic):
        return x.shape, x.dtype.str, False
    if isinstance(x, jax.ShapeDtypeStruct) or (isinstance(x, jax.Array)
                                               and not isinstance(x, jax.core.Tracer)):
        return tuple(x.shape), np.dtype(x.dtype).str, bool(x.weak_type)
    aval = jax.typeof(x)
    return aval.shape, np.dtype(aval.dtype).str, bool(getattr(aval, "weak_type", False))


def abstract_key(tree):
    """A hashable description of a pytree's structure and of its leaves' shapes and dtypes."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple(_leaf_aval(x) for x in leaves)


@functools.cache
def _source_digest() -> str:
    """A hash of jaxmb's own source: a kernel written by other code is never loaded."""
    import hashlib

    root = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in sorted(filenames):
            if name.endswith(".py"):
                path = os.path.join(dirpath, name)
                h.update(os.path.relpath(path, root).encode())
                with open(path, "rb") as fh:
                    h.update(fh.read())
    return h.hexdigest()


def kernel_directory() -> str | None:
    """Where :func:`stored_kernel` keeps its kernels: ``jaxmb-kernels`` in JAX's compilation
    cache directory, or None when that cache is off or ``JAXMB_NO_CACHE`` is set."""
    directory = jax.config.jax_compilation_cache_dir
    if not directory or os.environ.get("JAXMB_NO_CACHE", "").strip() not in ("", "0"):
        return None
    return os.path.join(directory, KERNEL_DIR)


def stored_kernel(fun=None, *, static_argnames=(), key=None, donate_argnames=()):
    """:func:`kernel_jit`, whose traced and lowered program is also kept on disk when JAX's
    persistent compilation cache is on, so that a new process skips tracing and lowering too.

    The persistent cache keeps XLA's compiled programs, but finding one needs the program, so
    every process still traced and lowered the kernel first: for the slider-crank's Newton
    kernel most of the first call's extra time. Here the lowered program is stored with
    ``jax.export`` under a name made of everything it depends on: ``key(static, dynamic)``
    (the two dicts of arguments; a text stable across processes, see :func:`stable_key`; for
    the constraints, the jaxpr of C), the shapes, dtypes and tree structure of the other
    arguments, the compiler options, the jax and jaxlib versions, the backend, the x64 flag and
    a hash of jaxmb's source. A later process loads it and compiles it (from the persistent
    cache). Anything that cannot be keyed or exported, a call under a transformation, or a
    cache that is off takes the plain :func:`kernel_jit` path.
    """
    if fun is None:
        return functools.partial(stored_kernel, static_argnames=static_argnames, key=key,
                                 donate_argnames=donate_argnames)
    import inspect

    plain = kernel_jit(fun, static_argnames=static_argnames, donate_argnames=donate_argnames)
    signature = inspect.signature(fun)
    # in-process: (static arguments, tree, avals, options, ...) -> the loaded runner, or None
    # for what takes the plain path; a second call pays neither the key nor the file. The
    # least recently used entries go beyond RUNNERS_KEPT, so that a process that keeps making
    # new constraint functions does not keep every kernel it ever loaded.
    runners = collections.OrderedDict()
    lock = threading.Lock()

    @functools.wraps(fun)
    def call(*args, **kwargs):
        directory = kernel_directory()
        if directory is None or is_traced(args, kwargs):
            return plain(*args, **kwargs)
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        static = {k: v for k, v in bound.arguments.items() if k in static_argnames}
        dynamic = {k: v for k, v in bound.arguments.items() if k not in static_argnames}
        leaves = jax.tree_util.tree_leaves(dynamic)
        tree, avals = abstract_key(dynamic)
        options = kernel_options()
        memo = (tuple(sorted(static.items())), tree, avals, tuple(sorted(options.items())),
                jax.config.jax_enable_x64, directory)
        try:
            with lock:
                runner = runners[memo]
                runners.move_to_end(memo)
        except KeyError:
            donate = [i for i, d in enumerate(jax.tree_util.tree_leaves(
                {k: jax.tree_util.tree_map(lambda _, k=k: k in donate_argnames, v)
                 for k, v in dynamic.items()})) if d]
            runner = _runner(directory, fun, key, static, dynamic, tree, avals, leaves,
                             options, tuple(donate))
            with lock:
                runners[memo] = runner
                while len(runners) > RUNNERS_KEPT:
                    runners.popitem(last=False)
        except TypeError:  # an unhashable static argument: jit refuses it too
            return plain(*args, **kwargs)
        if runner is None:
            return plain(*args, **kwargs)
        # the stored program keeps the result's tree structure; under a user's jit (concrete
        # arguments) a runner with compiler options cannot nest, and the plain kernel inlines
        return _call_or_inline(lambda *_, **__: runner(*leaves), plain, args, kwargs,
                               options)[0]

    call.cached_runners = lambda: len(runners)
    call.lower = plain.lower
    return call


def _runner(directory, fun, key, static, dynamic, tree, avals, leaves, options, donate=()):
    """The jit of a stored kernel's call for these arguments (loaded, or exported and
    written), or None when they take the plain path (not keyable, or not exportable)."""
    import hashlib

    try:
        static_key = key(static, dynamic) if key is not None else stable_key(
            tuple(static[k] for k in sorted(static)))
    except Unkeyable:
        return None
    name = "\n".join([
        f"{fun.__module__}.{fun.__qualname__}", static_key, str(tree), repr(avals),
        repr(sorted(options.items())),
        jax.__version__, _jaxlib_release(), jax.default_backend(),
        str(jax.config.jax_enable_x64), _source_digest()])
    digest = hashlib.sha256(name.encode()).hexdigest()
    try:
        return _load_or_export(os.path.join(directory, digest), fun, static, tree, leaves,
                               options, donate)
    except Exception:  # noqa: BLE001 - what cannot be exported runs as before; an error of
        return None  # the user's C is raised again by that path


def _load_or_export(path, fun, static, tree, leaves, options, donate=()):
    """A jit of the stored kernel's call: loaded from ``path``, else exported and written;
    ``donate``: the positions of the leaves whose buffers it may reuse."""
    import dataclasses
    import pickle

    from jax import export

    exported = None
    if os.path.exists(path):
        try:
            with open(path, "rb") as fh:
                exported = pickle.load(fh)  # noqa: S301 - the user's own cache, as JAX's is
            if not isinstance(exported, export.Exported):
                exported = None
        except Exception:  # noqa: BLE001 - a damaged or foreign file is exported again
            exported = None
    if exported is None:
        def flat(*xs):
            return fun(**static, **jax.tree_util.tree_unflatten(tree, list(xs)))

        exported = export.export(jax.jit(flat))(*leaves)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = f"{path}.{os.getpid()}.tmp"
        # pickled (jax's own serialization needs the flatbuffers package); the derivative
        # rule is left out: the kernels are not differentiated through
        with open(tmp, "wb") as fh:
            pickle.dump(dataclasses.replace(exported, _get_vjp=None), fh)
        os.replace(tmp, path)  # atomic: a concurrent reader sees the old file or the new one
    return jax.jit(exported.call, compiler_options=options or None, donate_argnums=donate)
