"""Argument checks shared by every public entry point.

All checks are on shapes, dtypes, types and signatures, never on traced values, so they run at
trace time under ``jit`` too. A structural mistake raises ``ValueError`` or ``TypeError`` with a
message that names the argument, what was expected and what came; value problems (a NaN guess)
are left to the solvers, which report them as a status.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["batch_of_coordinates", "coordinates", "float_array", "is_traced", "like",
           "max_iterations", "nonnegative", "positive_int", "removed_field", "renamed", "staging",
           "time_scalar"]


def is_traced(*trees) -> bool:
    """Whether any leaf of the pytrees is a JAX tracer (we are under a transformation)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees))


def staging() -> bool:
    """Whether a ``jax.jit`` is tracing the caller, whatever its arguments: a value made here
    is then a tracer of that trace. About 50 us a call; for entry points that run host code."""
    return isinstance(jax.lax.full((), 0, np.int32), jax.core.Tracer)


def float_array(x, name="q"):
    """``x`` as a real floating JAX array; integers and booleans become the default float."""
    if isinstance(x, list | tuple) and not is_traced(x):
        x = np.asarray(x)
    if isinstance(x, np.ndarray | np.generic):
        if x.dtype.kind in "USOcMm":  # strings, objects, complex
            raise TypeError(f"{name} must be a real floating-point array, got dtype {x.dtype}")
        # device_put: jnp.asarray of a NumPy array compiles a small program per shape (jax 0.10)
        x = jax.device_put(x)
    x = jnp.asarray(x)
    if not (jnp.issubdtype(x.dtype, jnp.floating) or jnp.issubdtype(x.dtype, jnp.integer)
            or x.dtype == jnp.bool_):
        raise TypeError(f"{name} must be a real floating-point array, got dtype {x.dtype}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def coordinates(q, name="q"):
    """One configuration: a 1-D floating array of shape (n,)."""
    q = float_array(q, name)
    if q.ndim != 1:
        hint = (" (use jax.vmap, or the batch functions, for several configurations)"
                if q.ndim > 1 else " (wrap a single coordinate as jnp.array([x]))")
        raise ValueError(f"{name} must be a 1-D array of shape (n,), got shape {q.shape}{hint}")
    return q


def batch_of_coordinates(q0s, name="q0s"):
    """Several configurations as rows: a 2-D floating array of shape (B, n).

    A traced ``q0s`` stays a JAX array; a concrete one becomes a NumPy array in the dtype JAX
    would give it (float32 unless float64 is enabled), so the host can index it freely.
    """
    if is_traced(q0s):
        q0s = float_array(q0s, name)
    else:
        q0s = np.asarray(q0s)
        if q0s.dtype.kind in "USOcMm":
            raise TypeError(f"{name} must be a real floating-point array, got dtype "
                            f"{q0s.dtype}")
        if not np.issubdtype(q0s.dtype, np.floating):
            q0s = q0s.astype(jax.dtypes.canonicalize_dtype(np.float64))
        q0s = q0s.astype(jax.dtypes.canonicalize_dtype(q0s.dtype), copy=False)
    if q0s.ndim != 2:
        raise ValueError(f"{name} must have shape (B, n), one configuration per row, got "
                         f"shape {q0s.shape}")
    return q0s


def like(v, q, name):
    """A velocity or acceleration vector: the shape of q, in q's dtype."""
    v = float_array(v, name)
    if v.shape != q.shape:
        raise ValueError(f"{name} must have the shape of q, {q.shape}, got shape {v.shape}")
    return v.astype(q.dtype)


def time_scalar(t, dtype, name="t"):
    """A time: a scalar array in ``dtype`` (so tangents along t match q's precision); a NumPy
    scalar for a concrete number (no eager JAX operation, which costs a compile per dtype in
    a fresh process)."""
    if isinstance(t, (int, float, np.integer, np.floating)) and not isinstance(t, bool):
        return np.asarray(t, jax.dtypes.canonicalize_dtype(dtype))
    t = float_array(t, name)
    if t.ndim != 0:
        raise ValueError(f"{name} must be a scalar (shape ()), got an array of shape {t.shape}")
    return t.astype(dtype)


def max_iterations(max_steps, name="max_steps"):
    if not isinstance(max_steps, (int, np.integer)) or isinstance(max_steps, bool) or \
            max_steps < 0:
        raise ValueError(f"{name} must be a non-negative int, got {max_steps!r}")
    return int(max_steps)


def renamed(**old_to_new):
    """A decorator: a call that passes one of the old keyword names gets a TypeError that says
    what replaced it (``old="what to write now"``)."""
    def wrap(fn):
        @functools.wraps(fn)
        def call(*args, **kwargs):
            for old, new in old_to_new.items():
                if old in kwargs:
                    raise TypeError(f"{fn.__name__}() no longer takes {old}=: {new} "
                                    f"(see docs/changelog.md)")
            return fn(*args, **kwargs)
        return call
    return wrap


def removed_field(cls_name, old, new):
    """A property for a result field that was renamed: reading it raises an AttributeError
    that names the new one."""
    def read(self):
        raise AttributeError(f"{cls_name}.{old} was renamed: use {new} (see docs/changelog.md)")
    return property(read, doc=f"Renamed: use {new}.")


def positive_int(value, name):
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def nonnegative(**values):
    """Each named value must be None or a number >= 0 (traced values pass unchecked)."""
    for name, v in values.items():
        if v is not None and isinstance(v, (int, float, np.floating, np.integer)) and not v >= 0:
            raise ValueError(f"{name} must be a number >= 0 or None, got {v!r}")
