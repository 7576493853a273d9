"""Which entries of C_q can be nonzero, read from the program of C itself (no evaluation at q).

``jacobian_pattern(f, q, t, params)`` traces ``f`` to a jaxpr on abstract arguments and pushes
through it, for every intermediate value, the set of coordinates q_j it depends on (a boolean
array of the value's shape plus one axis of length n). The result is a superset of the nonzeros
of C_q at every q, t and params, because each rule below only ever adds dependencies:

- elementwise operations: an output element depends on the same elements of its operands;
- data movement (slices, reshapes, concatenation, stacking, transposes, and gathers, dynamic
  slices and scatters (``x.at[i].set``/``.add``) whose indices are constants): the dependency
  sets move with the data; the primitive itself is applied to them, one coordinate at a time;
- reductions and cumulative reductions: the union over the reduced elements;
- ``dot_general``: an output depends on the entries of both operands it sums, with a constant
  operand's zeros respected;
- ``select_n``: the union of its cases (the predicate has no derivative);
- nested jaxprs (``jit``, ``closed_call``, ``remat``) are followed; ``cond`` takes the union of
  its branches;
- anything else (loops, custom derivative rules, unknown primitives): every output element
  depends on everything any operand depends on.

Values computed from constants alone are evaluated (so gather indices built from a constant
array are known). The pattern is structural: it does not depend on the values of q, so it holds
for every guess of a batch and under any transformation, and nothing needs checking at run time.
"""

from __future__ import annotations

import jax
import jax.extend.core as jcore
import numpy as np

from .._jaxpr import bind, subjaxprs

__all__ = ["jacobian_pattern"]

_ELEMENTWISE = frozenset("""
    abs acos acosh add asin asinh atan atan2 atanh cbrt ceil clamp conj convert_element_type copy
    copy_p cos cosh digamma div erf erf_inv erfc exp exp2 expm1 floor imag integer_pow is_finite
    lgamma log log1p logistic max min mul neg nextafter pow real reduce_precision rem round
    rsqrt sign sin sinh sqrt square sub tan tanh
""".split())
# primitives that move or copy data: applied to the dependency sets themselves; the operands
# listed are the ones whose values only select (indices), which must be known constants
_MOVES = {"slice": (), "squeeze": (), "reshape": (), "broadcast_in_dim": (), "concatenate": (),
          "stack": (), "transpose": (), "rev": (), "pad": (), "expand_dims": (),
          "gather": (1,), "dynamic_slice": "rest", "dynamic_update_slice": "from2",
          # x.at[i].set(v) and .add(v): the written entries get v's dependencies (set) or both
          # (add); scatter-mul, -min and -max are not linear in the sets, so not here
          "scatter": (1,), "scatter-add": (1,)}
_REDUCTIONS = frozenset(["reduce_sum", "reduce_max", "reduce_min", "reduce_prod"])
_CUMULATIVE = frozenset(["cumsum", "cumprod", "cummax", "cummin", "cumlogsumexp"])
_CALLS = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr", "remat": "jaxpr",
          "checkpoint": "jaxpr"}


def _inexact(aval) -> bool:
    # jnp.issubdtype knows bfloat16 and the float8 types (np.issubdtype does not: kind "V")
    return bool(jax.numpy.issubdtype(aval.dtype, jax.numpy.inexact))


def _float_dtype(aval):
    return aval.dtype if jax.numpy.issubdtype(aval.dtype, jax.numpy.floating) else np.float32


def _zeros(aval, n):
    return np.zeros(tuple(aval.shape) + (n,), bool)


def _everything(in_deps, out_avals, n):
    """The conservative rule: every output element depends on all that any input does."""
    union = np.zeros((n,), bool)
    for d in in_deps:
        union |= d.reshape(-1, n).any(axis=0)
    return [np.broadcast_to(union, tuple(a.shape) + (n,)).copy() if _inexact(a)
            else _zeros(a, n) for a in out_avals]


def _selector_operands(name, count):
    spec = _MOVES[name]
    if spec == "rest":
        return tuple(range(1, count))
    if spec == "from2":
        return tuple(range(2, count))
    return spec


def _numpy_moved(name, params, deps, out_shape):
    """The common data movements applied to dependency sets (value axes, then the coordinate
    axis) in NumPy, or None for the others: running such small operations through JAX costs a
    compilation each the first time in a process, which made the pattern read slow there."""
    d = deps[0]
    if name == "slice":
        strides = params.get("strides") or (1,) * len(params["start_indices"])
        return d[tuple(slice(a, b, c) for a, b, c in zip(
            params["start_indices"], params["limit_indices"], strides, strict=True))]
    if name == "squeeze":
        return np.squeeze(d, axis=tuple(params["dimensions"]))
    if name == "reshape" and params.get("dimensions") is None:
        return d.reshape(tuple(out_shape) + d.shape[-1:])
    if name == "broadcast_in_dim":
        shape = tuple(params["shape"])
        keep = [1] * len(shape)
        for axis, size in zip(params["broadcast_dimensions"], d.shape[:-1], strict=True):
            keep[axis] = size
        return np.broadcast_to(d.reshape(tuple(keep) + d.shape[-1:]), shape + d.shape[-1:])
    if name == "concatenate":
        return np.concatenate(deps, axis=params["dimension"])
    if name == "stack":  # the new axis goes before the coordinates' axis, which stays last
        if len({x.shape for x in deps}) != 1:
            return None
        axis = params["axis"]
        return np.stack(deps, axis=axis + len(out_shape) if axis < 0 else axis)
    if name == "transpose":
        return np.transpose(d, tuple(params["permutation"]) + (d.ndim - 1,))
    if name == "rev":
        return np.flip(d, axis=tuple(params["dimensions"]))
    return None


def _moved(eqn, vals, deps, n):
    """Deps of a data-movement primitive: the primitive applied to the dependency sets (as
    float32, one coordinate at a time); None when a selector operand is not a known constant."""
    name = eqn.primitive.name
    if name in ("slice", "squeeze", "reshape", "broadcast_in_dim", "concatenate", "stack",
                "transpose", "rev"):
        out = _numpy_moved(name, eqn.params, deps, eqn.outvars[0].aval.shape)
        if out is not None:
            return [np.array(out, bool)]
    selectors = _selector_operands(eqn.primitive.name, len(deps))
    if any(vals[i] is None for i in selectors):
        return None
    data = [i for i in range(len(deps)) if i not in selectors]
    def apply(*ds):
        args = list(vals)
        for i, d in zip(data, ds, strict=True):
            args[i] = d
        return bind(eqn, args)[0]

    # each set as 0/1 in its operand's own dtype (a scatter's update computation is typed)
    ds = [np.asarray(deps[i], _float_dtype(eqn.invars[i].aval)) for i in data]
    out = jax.vmap(apply, in_axes=-1, out_axes=-1)(*ds)
    return [np.asarray(out) > 0]


def _dot(eqn, vals, deps, n):
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    lhs_aval, rhs_aval = (v.aval for v in eqn.invars)
    # a constant operand's structure: its nonzeros; an unknown one: all ones
    ones = [np.ones(a.shape, np.float32) if v is None else (np.asarray(v) != 0).astype(np.float32)
            for a, v in zip((lhs_aval, rhs_aval), vals, strict=True)]
    # as an einsum: contracted and batch axes share a letter, the coordinates' axis is "Z";
    # the output holds the batch axes, then the free axes of lhs, then those of rhs
    letters = iter("abcdefghijklmnopqrstuvwxyABCDEFGHIJKLMNOPQRSTUVWXY")
    left = [next(letters) for _ in range(len(lhs_aval.shape))]
    right = [next(letters) for _ in range(len(rhs_aval.shape))]
    for a, b in zip(tuple(lc) + tuple(lb), tuple(rc) + tuple(rb), strict=True):
        right[b] = left[a]
    free_l = [left[a] for a in range(len(left)) if a not in lc and a not in lb]
    free_r = [right[b] for b in range(len(right)) if b not in rc and b not in rb]
    out = "".join([left[a] for a in lb] + free_l + free_r)
    lhs, rhs = "".join(left), "".join(right)
    dl = np.einsum(f"{lhs}Z,{rhs}->{out}Z", np.asarray(deps[0], np.float32), ones[1])
    dr = np.einsum(f"{lhs},{rhs}Z->{out}Z", ones[0], np.asarray(deps[1], np.float32))
    return [(dl > 0) | (dr > 0)]


def _cumulative(eqn, dep, n):
    axis, reverse = eqn.params["axis"], eqn.params.get("reverse", False)
    d = np.flip(dep, axis) if reverse else dep
    d = np.logical_or.accumulate(d, axis=axis)
    return np.flip(d, axis) if reverse else d


def _eqn_deps(eqn, vals, deps, n):
    """Dependency sets of the outputs of one equation (a list, one per output)."""
    name = eqn.primitive.name
    outs = [v.aval for v in eqn.outvars]
    if not any(_inexact(a) for a in outs):
        return [_zeros(a, n) for a in outs]
    if name in _ELEMENTWISE or name == "select_n":
        ops = deps[1:] if name == "select_n" else deps
        shape = tuple(outs[0].shape) + (n,)
        acc = np.zeros(shape, bool)
        for d in ops:
            acc |= np.broadcast_to(d, shape)  # size-1 axes and scalars broadcast
        return [acc]
    if name in _MOVES:
        moved = _moved(eqn, vals, deps, n)
        if moved is not None:
            return moved
    elif name in _REDUCTIONS:
        return [deps[0].any(axis=tuple(eqn.params["axes"]))]
    elif name in _CUMULATIVE:
        return [_cumulative(eqn, deps[0], n)]
    elif name == "dot_general":
        return _dot(eqn, vals, deps, n)
    elif name in _CALLS and _CALLS[name] in eqn.params:
        sub = eqn.params[_CALLS[name]]
        jaxpr, consts = (sub.jaxpr, sub.consts) if hasattr(sub, "consts") else (sub, ())
        return _jaxpr_deps(jaxpr, consts, vals, deps, n)[1]
    elif name == "cond":
        acc = None
        for branch in eqn.params["branches"]:
            got = _jaxpr_deps(branch.jaxpr, branch.consts, vals[1:], deps[1:], n)[1]
            acc = got if acc is None else [a | b for a, b in zip(acc, got, strict=True)]
        return acc
    return _everything(deps, outs, n)


_EXACT_BINARY = {"add": np.add, "sub": np.subtract, "mul": np.multiply, "max": np.maximum,
                 "min": np.minimum, "eq": np.equal, "ne": np.not_equal, "lt": np.less,
                 "le": np.less_equal, "gt": np.greater, "ge": np.greater_equal,
                 "and": np.logical_and, "or": np.logical_or}
# sin and cos too: NumPy and XLA may round them differently, but both give an exact zero at
# the same inputs alone (sin at +-0; cos never), which is all a pattern reads from a value
_EXACT_UNARY = {"neg": np.negative, "abs": np.abs, "sqrt": np.sqrt, "not": np.logical_not,
                "sin": np.sin, "cos": np.cos}


def _numpy_fold(eqn, vals):
    """The outputs of an equation on constants, computed in NumPy for the common primitives
    whose results NumPy gives as XLA does (arithmetic, comparisons, data movement), or None
    for the others (those are bound in JAX): a JAX operation on concrete values compiles a
    program the first time in a process."""
    name, params = eqn.primitive.name, eqn.params
    if len(eqn.outvars) != 1:
        return None
    out = eqn.outvars[0].aval
    dtype = np.dtype(out.dtype)
    x = [np.asarray(v) for v in vals]
    if name in _EXACT_BINARY and len(x) == 2:
        if name in ("and", "or") and dtype.kind != "b":
            return None
        r = _EXACT_BINARY[name](x[0], x[1])
    elif name == "div" and dtype.kind == "f":
        r = np.divide(x[0], x[1])
    elif name in _EXACT_UNARY and len(x) == 1:
        if name == "not" and dtype.kind != "b":
            return None
        r = _EXACT_UNARY[name](x[0])
    elif name == "integer_pow":
        r = np.power(x[0], params["y"]) if params["y"] >= 0 else None
    elif name == "convert_element_type":
        r = x[0]
    elif name == "select_n" and len(x) == 3:
        r = np.where(x[0], x[2], x[1])
    elif name == "iota":
        shape, axis = tuple(params["shape"]), params["dimension"]
        keep = [1] * len(shape)
        keep[axis] = shape[axis]
        r = np.broadcast_to(np.arange(shape[axis]).reshape(keep), shape)
    elif name in ("slice", "squeeze", "broadcast_in_dim", "transpose", "rev", "concatenate",
                  "stack") or (name == "reshape" and params.get("dimensions") is None):
        # the data movements of the dependency sets, on values with a unit trailing axis
        r = _numpy_moved(name, params, [v[..., None] for v in x], out.shape)
        r = None if r is None else r[..., 0]
    else:
        return None
    if r is None or np.shape(r) != tuple(out.shape):
        return None
    return [np.asarray(r).astype(dtype)]


def _has_subjaxprs(params):
    return bool(subjaxprs(params))


def _jaxpr_deps(jaxpr, consts, in_vals, in_deps, n):
    """(values, dependency sets) of a jaxpr's outputs; a value is None unless it follows from
    constants alone."""
    env = {}

    def read(v):
        if isinstance(v, jcore.Literal):
            return v.val, _zeros(v.aval, n)
        return env[v]

    for v, c in zip(jaxpr.constvars, consts, strict=True):
        # a const may be a tracer (fn closes over a traced value under a user's jit): its value
        # is unknown here, and it does not depend on q
        env[v] = (None if isinstance(c, jax.core.Tracer) else c, _zeros(v.aval, n))
    for v, val, d in zip(jaxpr.invars, in_vals, in_deps, strict=True):
        env[v] = (val, d)
    for eqn in jaxpr.eqns:
        vals, deps = zip(*map(read, eqn.invars), strict=True) if eqn.invars else ((), ())
        vals, deps = list(vals), list(deps)
        out_vals = [None] * len(eqn.outvars)
        if (all(v is not None for v in vals) and not _has_subjaxprs(eqn.params)
                and not eqn.effects):
            # constant folding: only constants go in, so nothing depends on q
            with np.errstate(all="ignore"):  # XLA gives inf and NaN without a word
                folded = _numpy_fold(eqn, vals)
            out_vals = folded or bind(eqn, vals)
            out_deps = [_zeros(v.aval, n) for v in eqn.outvars]
        else:
            out_deps = _eqn_deps(eqn, vals, deps, n)
        for v, val, d in zip(eqn.outvars, out_vals, out_deps, strict=True):
            # an unused output (a dropped variable) is stored too: nothing reads it
            env[v] = (val, np.asarray(d, bool).reshape(tuple(v.aval.shape) + (n,)))
    outs = [read(v) for v in jaxpr.outvars]
    return [o[0] for o in outs], [o[1] for o in outs]


def jacobian_pattern(f, q, *args):
    """(m, n) bool: the entries of df/dq that can be nonzero, for f(q, *args) -> (m,) with q of
    shape (n,). Only shapes and dtypes of q and args are used (they may be tracers or
    ShapeDtypeStructs)."""

    def struct(x):
        return jax.ShapeDtypeStruct(np.shape(x), jax.numpy.result_type(x))

    return pattern_of_program(jax.make_jaxpr(f)(struct(q), *jax.tree_util.tree_map(struct, args)))


def pattern_of_program(closed):
    """:func:`jacobian_pattern` of the ClosedJaxpr of f(q, *args), q its first input."""
    n = closed.jaxpr.invars[0].aval.shape[0]
    in_vals = [None] * len(closed.jaxpr.invars)
    in_deps = [np.eye(n, dtype=bool)] + [np.zeros(tuple(v.aval.shape) + (n,), bool)
                                          for v in closed.jaxpr.invars[1:]]
    # the rules run small jax operations on concrete arrays: eagerly, also when called while a
    # user's jit is tracing (they must not be staged into it)
    with jax.ensure_compile_time_eval():
        _, out = _jaxpr_deps(closed.jaxpr, closed.consts, in_vals, in_deps, n)
    (pattern,) = out
    return pattern.reshape(-1, n)
