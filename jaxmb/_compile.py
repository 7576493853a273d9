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

Each option is probed once (a tiny compile); a jaxlib that does not know it simply does not get
it. Set the environment variable ``JAXMB_XLA_DEFAULTS=1`` to compile with XLA's defaults
instead (read at each call, so it can be switched in a running process).
"""

from __future__ import annotations

import functools
import os

import jax
import numpy as np

__all__ = ["is_traced", "kernel_jit", "kernel_options"]

_OPTIONS = (("xla_cpu_experimental_ynn_fusion_type", ""),)
_ENV = "JAXMB_XLA_DEFAULTS"


@functools.cache
def _accepted(name, value):
    """Whether this jax/jaxlib compiles a function with compiler option name=value."""
    try:
        jax.jit(lambda x: x + 1, compiler_options={name: value}).lower(np.float32(0)).compile()
    except Exception:  # noqa: BLE001 - an unknown option fails as TypeError or XlaRuntimeError
        return False
    return True


def is_traced(*trees) -> bool:
    """Whether any leaf of the pytrees is a JAX tracer (we are under a transformation)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees))


def kernel_options() -> dict:
    """The XLA compiler options jaxmb compiles its kernels with (empty under JAXMB_XLA_DEFAULTS)."""
    if os.environ.get(_ENV, "").strip() not in ("", "0"):
        return {}
    return {name: value for name, value in _OPTIONS if _accepted(name, value)}


def kernel_jit(fun=None, *, static_argnames=()):
    """``jax.jit(fun, static_argnames=...)`` with :func:`kernel_options`.

    The options are decided at the first call, not at import: probing them initialises the XLA
    backend, which must wait until the user has set XLA_FLAGS (forced host devices, say). JAX
    takes compiler options only on a top-level jit, so a call under a transformation (a user's
    jit, grad or vmap: any traced argument) goes to the plain ``jax.jit``, which inlines.
    """
    if fun is None:
        return functools.partial(kernel_jit, static_argnames=static_argnames)
    plain = jax.jit(fun, static_argnames=static_argnames)
    compiled = {(): plain}

    @functools.wraps(fun)
    def call(*args, **kwargs):
        options = {} if is_traced(args, kwargs) else kernel_options()
        key = tuple(sorted(options.items()))
        jitted = compiled.get(key)
        if jitted is None:
            jitted = compiled[key] = jax.jit(fun, static_argnames=static_argnames,
                                             compiler_options=options)
        try:
            return jitted(*args, **kwargs)
        except ValueError as err:
            # Concrete arguments, but called while a user's jit is tracing: a nested jit.
            if jitted is plain or "compiler_options" not in str(err):
                raise
            return plain(*args, **kwargs)

    return call
