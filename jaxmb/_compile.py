"""How jaxmb compiles its own programs, and the caches it keeps per function.

Every program jaxmb compiles itself (the Newton kernels, the kinematic sweeps, the simulations,
the batched constraint terms, the small dynamics and kinematics calls) goes through one wrapper,
:func:`kernel`: ``jax.jit`` with the static arguments named and, called from outside any
transformation, the XLA options of :func:`compile_options`. Inside a user's ``jit``, ``vmap`` or
``grad`` a kernel is the plain ``jax.jit``, which inlines into the user's program (a nested jit
takes no compiler options).

What jaxmb derives from a user's function (its traced program at given shapes, the sparsity
pattern of C_q, the chosen step solver) is cached by :func:`per_function`, held only while that
function lives. :func:`clear_caches` empties those caches and the compiled programs of every
kernel. Programs are kept between processes by JAX's own persistent compilation cache
(:func:`enable_compilation_cache`) and nothing else.
"""

from __future__ import annotations

import collections
import functools
import inspect
import logging
import os
import threading
import weakref

import jax
import numpy as np

from . import _speed
from ._validation import is_traced, staging

__all__ = ["abstract_key", "abstract_values", "clear_caches", "compile_options",
           "default_cache_directory", "enable_compilation_cache", "kernel", "per_function"]

logger = logging.getLogger("jaxmb")

# the XLA options jaxmb's kernels compile with where the compiler accepts them (see
# docs/performance.md): XLA:CPU's YNNPACK fusions of reductions, which cost more than XLA's own
# loops on the small matrices of a Newton step, turned off
MEASURED_OPTIONS = (("xla_cpu_experimental_ynn_fusion_type", ""),)
# and for a single trajectory, whose first call is mostly XLA's compile: XLA:CPU's older loop
# emitters instead of its MLIR fusion emitters (1.4-2.0x less compile; warm times within noise),
# with the YNNPACK fusions left on (jaxlib 0.10.2 hung executing Bricard's simulation compiled
# with both off); a batch, whose time is mostly running, keeps MEASURED_OPTIONS
TRAJECTORY_OPTIONS = (("xla_cpu_use_fusion_emitters", False),)


@functools.cache
def _accepted_options(options: tuple) -> tuple:
    """The ``options`` that this jaxlib's compiler for the default backend accepts, found by
    compiling a trivial program with each (once per process)."""
    accepted = []
    for name, value in options:
        probe = jax.jit(lambda x: x + 1, compiler_options={name: value})
        try:
            probe.lower(np.float32(0)).compile()
        except Exception as err:  # noqa: BLE001 - any refusal means the option is absent
            logger.info("jaxmb: the %s compiler does not take the option %s (%s: %s); "
                        "kernels compile without it", jax.default_backend(), name,
                        type(err).__name__, str(err).splitlines()[0] if str(err) else "")
            continue
        accepted.append((name, value))
    return tuple(accepted)


def compile_options(options: tuple = MEASURED_OPTIONS) -> dict:
    """The XLA compiler options a kernel is compiled with: those of ``options``
    (MEASURED_OPTIONS, or TRAJECTORY_OPTIONS for one simulation) that the compiler accepts,
    none where ``JAXMB_DISABLE`` names ``xla_options``."""
    if not _speed.enabled("xla_options"):
        return {}
    return dict(_accepted_options(tuple(options)))


_KERNELS: list = []  # every kernel made, for clear_caches


class _Kernel:
    """See :func:`kernel`."""

    def __init__(self, fun, static_argnames, options, export=None):
        self._fun = fun
        self._static = tuple(static_argnames)
        self._options = tuple(options)
        self._export = export
        self._signature = inspect.signature(fun) if export is not None else None
        self._plain = jax.jit(fun, static_argnames=self._static)
        self._with_options = {}  # sorted options -> jax.jit(fun, compiler_options=...)
        functools.update_wrapper(self, fun)
        _KERNELS.append(self)

    def __call__(self, *args, **kwargs):
        traced = is_traced(args, kwargs)
        options = {} if traced else compile_options(self._options)
        exported = (self._exported(args, kwargs, options)
                    if self._export is not None and not traced else None)
        if exported is None and not options:
            return self._plain(*args, **kwargs)
        if exported is None:
            key = tuple(sorted(options.items()))
            jitted = self._with_options.get(key)
            if jitted is None:
                jitted = self._with_options[key] = jax.jit(
                    self._fun, static_argnames=self._static, compiler_options=options)
        try:
            return exported() if exported is not None else jitted(*args, **kwargs)
        except ValueError:
            # JAX refuses compiler options on a jit nested in a user's trace (concrete
            # arguments under a user's jit), where the plain jit inlines; checked only here,
            # since telling a trace apart costs every call otherwise
            if not staging():
                raise
            logger.debug("jaxmb: %s called inside a transformation, compiled without options",
                         self.__name__)
            return self._plain(*args, **kwargs)

    def _exported(self, args, kwargs, options):
        """The call through :mod:`jaxmb._export` (a callable of no arguments), or None where
        that does not apply."""
        from ._export import exported_call

        named = self._signature.bind(*args, **kwargs).arguments
        static = {k: named.pop(k) for k in self._static if k in named}
        names = tuple(named)

        def bound(*values):
            return self._fun(**static, **dict(zip(names, values, strict=True)))

        return exported_call(self.__name__, bound, static, dict(named), options, self._export)

    def lower(self, *args, **kwargs):
        """The program as ``jax.jit`` lowers it (without compiler options)."""
        return self._plain.lower(*args, **kwargs)

    def clear_cache(self):
        """Forget every program this kernel compiled."""
        self._plain.clear_cache()
        for jitted in self._with_options.values():
            jitted.clear_cache()


def kernel(fun=None, *, static_argnames=(), options=MEASURED_OPTIONS, export=None):
    """``jax.jit(fun, static_argnames=...)`` with :func:`compile_options` of ``options`` where
    called from outside a transformation: the one way jaxmb compiles its programs. ``export``:
    a key function for the ``export`` device (:mod:`jaxmb._export`), for kernels whose tracing
    a new process should skip."""
    if fun is None:
        return functools.partial(kernel, static_argnames=static_argnames, options=options,
                                 export=export)
    return _Kernel(fun, static_argnames, options, export)


# --------------------------------------------------------------------------------------------
# caches per user function


_CACHES: list = []  # every per_function cache, for clear_caches


class _FunctionCache:
    """See :func:`per_function`."""

    def __init__(self, compute, identity, maxsize):
        self._compute = compute
        self._identity = identity
        self._maxsize = maxsize
        self._weak = weakref.WeakKeyDictionary()  # user function -> OrderedDict
        self._strong = collections.OrderedDict()  # for functions without weak references
        self._lock = threading.Lock()
        functools.update_wrapper(self, compute)
        _CACHES.append(self)

    def __call__(self, owner, *key):
        fn, extra = self._identity(owner)
        full = (extra, *key)
        with self._lock:
            try:
                table = self._weak.setdefault(fn, collections.OrderedDict())
            except TypeError:  # a callable that cannot be weakly referenced: kept strongly
                table, full = self._strong, (fn, *full)
            if full in table:
                table.move_to_end(full)
                return table[full]
        value = self._compute(owner, *key)
        with self._lock:
            table[full] = value
            while len(table) > self._maxsize:
                table.popitem(last=False)
        return value

    def cache_clear(self):
        with self._lock:
            self._weak.clear()
            self._strong.clear()


def per_function(identity, maxsize: int = 64):
    """A cache for ``compute(owner, *key)`` (hashable ``key``), kept per user function.

    ``identity(owner)`` gives ``(fn, extra)``: the user's function the owner wraps (for a
    :class:`jaxmb.Constraints`, its ``fn``) and whatever else tells equal owners apart (its
    Jacobian mode); the entries are held only while ``fn`` lives, at most ``maxsize`` of them
    per function (the least recently used go). Values must not refer to ``fn``, or it would
    never be collected.
    """
    def wrap(compute):
        return _FunctionCache(compute, identity, maxsize)

    return wrap


def clear_caches() -> None:
    """Empty jaxmb's caches and JAX's: what jaxmb derived from your functions (their traced
    programs, sparsity patterns and step solvers) and every compiled program.

    jaxmb's own caches hold what they derived from a function only while the function lives,
    but JAX's caches of compiled programs keep the functions they were compiled for (jaxmb's
    kernels take your constraints as a static argument). Call this to let go of them at once,
    for instance in a long process that makes many constraint functions, or after changing a
    function's code in place (a notebook cell run again with the same function object). It
    calls ``jax.clear_caches()``, so your own jitted functions compile again at their next
    call. With jax 0.8 the functions themselves stay referenced until the process ends: its
    C++ jit cache keeps the static arguments of every call.
    """
    for k in _KERNELS:
        k.clear_cache()
    for c in _CACHES:
        c.cache_clear()
    for c in _LRU_CACHES:
        c.cache_clear()
    from ._export import forget_loaded

    forget_loaded()
    jax.clear_caches()


_LRU_CACHES: list = []


def structural_cache(maxsize: int):
    """``functools.lru_cache(maxsize)`` for functions of structure alone (patterns, shapes;
    no user function), registered with :func:`clear_caches`."""
    def wrap(fun):
        cached = functools.lru_cache(maxsize=maxsize)(fun)
        _LRU_CACHES.append(cached)
        return cached

    return wrap


def _leaf_aval(x):
    """(shape, dtype, weak type) of a leaf: an array, a tracer, a Python number or a
    ShapeDtypeStruct; arrays are read directly, without building an abstract value."""
    if isinstance(x, np.ndarray | np.generic):
        return x.shape, x.dtype.str, False
    if isinstance(x, jax.ShapeDtypeStruct) or (isinstance(x, jax.Array)
                                               and not isinstance(x, jax.core.Tracer)):
        return tuple(x.shape), np.dtype(x.dtype).str, bool(getattr(x, "weak_type", False))
    aval = jax.typeof(x) if hasattr(jax, "typeof") else jax.core.get_aval(x)
    return tuple(aval.shape), np.dtype(aval.dtype).str, bool(getattr(aval, "weak_type", False))


def abstract_values(tree, avals):
    """The pytree of ShapeDtypeStructs that :func:`abstract_key` describes."""
    return jax.tree_util.tree_unflatten(
        tree, [jax.ShapeDtypeStruct(shape, dtype, weak_type=weak) for shape, dtype, weak in avals])


def abstract_key(tree):
    """A hashable description of a pytree's structure and of its leaves' shapes and dtypes."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple(_leaf_aval(x) for x in leaves)


# --------------------------------------------------------------------------------------------
# JAX's persistent compilation cache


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
    new process still traces and lowers the function (a fraction of a second) but skips XLA's
    compilation. ``directory`` defaults to :func:`default_cache_directory`. Returns the
    directory. The ``jaxmb`` command calls this unless ``JAXMB_NO_CACHE=1`` is set or
    ``--no-cache`` given; importing jaxmb never does.
    """
    directory = os.path.abspath(os.path.expanduser(directory or default_cache_directory()))
    os.makedirs(directory, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return directory
