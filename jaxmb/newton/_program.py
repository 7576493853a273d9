"""Values the kernel computes once: one lane's C replayed from its jaxpr with its
transcendental functions evaluated once, and :func:`buffered` results.

XLA:CPU fuses an elementwise producer into every consumer that reads it, and a loop fusion
computes each output element on its own. So a sine of an angle is recomputed in every Jacobian
entry, residual row and select that reads it, and a lane's status logic in every field update
that depends on it. ``lax.optimization_barrier`` does not prevent this on CPU (XLA removes it
before fusion), but a conditional is a boundary XLA does not fuse across, and its results are
buffers. So :func:`buffered` evaluates a function inside a ``lax.cond`` whose two branches are
the same, on a predicate XLA cannot fold at compile time (a float compared with itself); and
:func:`replay` evaluates the transcendental functions of C in one such conditional per stage.
Stage s holds the functions whose arguments depend on s earlier ones (the sines of angles are
stage 0, a square root of a sum of them stage 1). Everything else is evaluated as
:func:`jax.core.eval_jaxpr` would, and the values are the same.

Two more things keep a stage's conditional from doing more than it must. A function applied
twice to the same value (``jnp.cos(q[2])`` written in two places traces to two equations) is
evaluated once. And where a kept function has a rule in ``_TANGENTS``, its derivative is not
left to JAX's rule, whose jvp would put the tangent inside the conditional too: XLA then fuses
the function into the tangent's loop as well as into the value's, and evaluates it twice (a
tangent of tan(x) is g (1 + tan(x)^2)). Instead the conditional computes the values (and, for
sin and cos, the partner the derivative needs, often itself a kept value), and the tangent is
formed outside from those buffers by the operations of JAX's rule (the tangent of tan(x) reads
the very value the conditional returned, where JAX's rule evaluated in a fusion of its own may
read one a unit of rounding away).
"""

from __future__ import annotations

import jax
import jax.extend.core as jcore
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._jaxpr import bind

__all__ = ["TRANSCENDENTAL", "buffered", "buffers", "flatten", "replay"]

TRANSCENDENTAL = frozenset({
    "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh", "asinh",
    "acosh", "atanh", "exp", "exp2", "expm1", "log", "log1p", "sqrt", "rsqrt", "cbrt", "pow",
    "logistic", "erf", "erfc", "erf_inv", "lgamma", "digamma"})


def buffered(fn, args, witness):
    """``fn(args)`` with its results as buffers that XLA does not recompute in each consumer.

    ``witness``: a traced float array; the conditional's predicate compares its first element
    with itself. It is false only for a NaN, and then the other branch computes the same.
    """
    x = jnp.ravel(witness)[0]
    return jax.lax.cond(x == x, fn, fn, args)


def _read(env, v):
    return v.val if isinstance(v, jcore.Literal) else env[v]


def _bind(eqn, args):
    with eqn.ctx.manager:
        return bind(eqn, args)


def _inline(jaxpr, consts, *args):
    """Evaluate ``jaxpr`` with every nested jit (``pjit``) evaluated in place."""
    env = dict(zip(jaxpr.constvars, consts, strict=True))
    env.update(zip(jaxpr.invars, args, strict=True))
    for eqn in jaxpr.eqns:
        vals = [_read(env, v) for v in eqn.invars]
        if eqn.primitive.name in ("pjit", "jit"):
            inner = eqn.params["jaxpr"]
            outs = _inline(inner.jaxpr, inner.consts, *vals)
        else:
            outs = _bind(eqn, vals)
        env.update(zip(eqn.outvars, outs, strict=True))
    return [_read(env, v) for v in jaxpr.outvars]


def flatten(closed):
    """``closed`` (a ClosedJaxpr) with its nested jits inlined, so that every transcendental
    function is an equation of the top level."""
    if not any(e.primitive.name in ("pjit", "jit") for e in closed.jaxpr.eqns):
        return closed
    avals = [v.aval for v in closed.jaxpr.invars]
    return jax.make_jaxpr(lambda *a: _inline(closed.jaxpr, closed.consts, *a))(*avals)


def _kept(eqn):
    """Whether ``eqn`` is evaluated once, in a stage's conditional: a transcendental function
    of a scalar, whose value typically feeds many entries of C_q. A function of a vector feeds
    about one entry per element, and keeping its tangents would cost more than it saves."""
    return eqn.primitive.name in TRANSCENDENTAL and all(
        v.aval.size == 1 for v in eqn.outvars)


def buffers(closed) -> bool:
    """Whether :func:`replay` of ``closed`` (flattened) evaluates any function buffered."""
    return any(_kept(eqn) for eqn in closed.jaxpr.eqns)


def _stages(jaxpr):
    """Per equation, its stage: how many kept functions (:func:`_kept`) lie on its longest
    path of arguments (for a kept equation, not counting itself)."""
    level = {}
    stages = []
    for eqn in jaxpr.eqns:
        s = max((level.get(v, 0) for v in eqn.invars if not isinstance(v, jcore.Literal)),
                default=0)
        stages.append(s)
        out = s + 1 if _kept(eqn) else s
        level.update((v, out) for v in eqn.outvars)
    return stages


def _const(x, value):
    return np.array(value, np.result_type(x))


def _sq_sum(a, b):
    return lax.add(lax.square(a), lax.square(b))


# tangent(tangents of the inputs, inputs, value, partner) of a kept function, written as JAX's
# own jvp rule (jax/_src/lax/lax.py) but reading the value and the partner from the stage's
# buffers; the partner is the function of the same inputs named by _PARTNERS (None if none)
_TANGENTS = {
    "sin": lambda g, x, y, c: lax.mul(g[0], c),
    "cos": lambda g, x, y, c: lax.neg(lax.mul(g[0], c)),
    "sinh": lambda g, x, y, c: lax.mul(g[0], c),
    "cosh": lambda g, x, y, c: lax.mul(g[0], c),
    "tan": lambda g, x, y, c: lax.mul(g[0], lax.add(_const(x[0], 1), lax.square(y))),
    "tanh": lambda g, x, y, c: lax.mul(lax.add(g[0], lax.mul(g[0], y)),
                                       lax.sub(_const(x[0], 1), y)),
    "logistic": lambda g, x, y, c: lax.mul(g[0], lax.mul(y, lax.sub(_const(y, 1), y))),
    "exp": lambda g, x, y, c: lax.mul(g[0], y),
    "expm1": lambda g, x, y, c: lax.mul(g[0], lax.add(y, _const(y, 1))),
    "log": lambda g, x, y, c: lax.div(g[0], x[0]),
    "log1p": lambda g, x, y, c: lax.div(g[0], lax.add(x[0], _const(x[0], 1))),
    "sqrt": lambda g, x, y, c: lax.mul(g[0], lax.div(_const(x[0], 0.5), y)),
    "rsqrt": lambda g, x, y, c: lax.mul(g[0], lax.mul(_const(x[0], -0.5), lax.div(y, x[0]))),
    "atan": lambda g, x, y, c: lax.div(g[0], lax.add(_const(x[0], 1), lax.square(x[0]))),
    "atan2": lambda g, x, y, c: lax.add(
        lax.mul(g[0], lax.div(x[1], _sq_sum(*x))),
        lax.mul(g[1], lax.div(lax.neg(x[0]), _sq_sum(*x)))),
}
_PARTNERS = {"sin": "cos", "cos": "sin", "sinh": "cosh", "cosh": "sinh"}
# what a value's source may be looked through: it names the same value wherever it is traced
_STRUCTURAL = frozenset({"slice", "squeeze", "reshape", "broadcast_in_dim",
                         "convert_element_type", "copy"})


def _params_key(eqn):
    try:
        key = tuple(sorted((k, repr(v)) for k, v in eqn.params.items()))
        hash(key)
        return key
    except TypeError:
        return None


def _sources(jaxpr):
    """Per variable, a hashable name of its value: equal names, equal values. Inputs are named
    by position, a variable made by a structural equation (a slice, a reshape, ...) by that
    equation and its operands' names, any other by itself."""
    names = {v: ("in", i) for i, v in enumerate(jaxpr.invars)}
    names.update((v, ("const", i)) for i, v in enumerate(jaxpr.constvars))
    for eqn in jaxpr.eqns:
        params = _params_key(eqn) if eqn.primitive.name in _STRUCTURAL else None
        for i, v in enumerate(eqn.outvars):
            if params is None or any(isinstance(x, jcore.Literal) for x in eqn.invars):
                names[v] = ("var", v)
            else:
                names[v] = (eqn.primitive.name, params, i,
                            tuple(names[x] for x in eqn.invars))
    return names


def _key(eqn, names, name=None):
    """A kept equation's value as a hashable name (None: it has none, it is evaluated alone)."""
    params = _params_key(eqn)
    if params is None or any(isinstance(x, jcore.Literal) for x in eqn.invars):
        return None
    return (name or eqn.primitive.name, params, tuple(names[x] for x in eqn.invars))


def _ruled(eqn):
    """Whether a kept equation's tangent is formed from buffers (``_TANGENTS``): a rule, the
    default accuracy, and floating inputs."""
    return (eqn.primitive.name in _TANGENTS and eqn.params.get("accuracy") is None
            and all(jnp.issubdtype(v.aval.dtype, jnp.floating) for v in eqn.invars))


def _partner_bind(eqn, vals):
    """The partner function of a kept equation (``_PARTNERS``) at its inputs."""
    fn = getattr(lax, _PARTNERS[eqn.primitive.name])
    return fn(*vals, **({"accuracy": None} if "accuracy" in eqn.params else {}))


def _stage(deferred, names, env, witness):
    """The outputs of the kept equations ``deferred`` of one stage: each distinct value
    evaluated once, in one conditional with ruled tangents (:func:`_ruled`) and, for the
    others, one where JAX's rules apply."""
    first = {}  # value name -> the equation that computes it
    alias = []  # per deferred equation, the one whose outputs it takes
    for eqn in deferred:
        k = _key(eqn, names)
        alias.append(first.setdefault(k, eqn) if k is not None else eqn)
    unique = list(dict.fromkeys(alias))
    ruled = [e for e in unique if _ruled(e)]
    others = [e for e in unique if not _ruled(e)]
    outs = {}
    if others:
        def evaluate(vals, eqns=others):
            return [_bind(eqn, v) for eqn, v in zip(eqns, vals, strict=True)]

        vals = buffered(evaluate, [[_read(env, v) for v in e.invars] for e in others],
                        witness)
        outs.update(zip(others, vals, strict=True))
    if ruled:
        outs.update(zip(ruled, _ruled_values(ruled, names, env, witness), strict=True))
    return [outs[a] for a in alias]


def _ruled_values(eqns, names, env, witness):
    """:func:`_stage` for equations with rules: values buffered, tangents outside."""
    # a partner already among the values is read from there; others are evaluated with them
    index = {k: i for i, e in enumerate(eqns) if (k := _key(e, names)) is not None}
    partner = []
    for e in eqns:
        if e.primitive.name in _PARTNERS:
            k = _key(e, names, _PARTNERS[e.primitive.name])
            partner.append(("value", index[k]) if k is not None and k in index
                           else ("own", None))
        else:
            partner.append((None, None))
    args = [[jnp.asarray(_read(env, v), v.aval.dtype) for v in e.invars] for e in eqns]

    def values(a):
        return [_bind(e, v)[0] for e, v in zip(eqns, a, strict=True)]

    def values_and_partners(a):
        ys = values(a)
        own = [_partner_bind(e, v) if kind == "own" else None
               for e, v, (kind, _) in zip(eqns, a, partner, strict=True)]
        return ys, own

    @jax.custom_jvp
    def stage(a, w):
        return buffered(values, a, w)

    @stage.defjvp
    def stage_jvp(primals, tangents):
        a, w = primals
        da, _ = tangents
        ys, own = buffered(values_and_partners, a, w)
        dys = []
        for e, x, g, y, (kind, i), c in zip(eqns, a, da, ys, partner, own, strict=True):
            c = ys[i] if kind == "value" else c
            dys.append(_TANGENTS[e.primitive.name](g, x, y, c))
        return ys, dys

    return [[y] for y in stage(args, witness)]


def replay(closed, args, witness):
    """The outputs of ``closed`` at ``args``, with its transcendental functions of scalars
    evaluated :func:`buffered` (``witness`` a traced float, say the time), one conditional per
    stage; with ``witness=None`` this is :func:`jax.core.eval_jaxpr`."""
    jaxpr = closed.jaxpr
    if witness is None:
        return jax.core.eval_jaxpr(jaxpr, closed.consts, *args)
    env = dict(zip(jaxpr.constvars, closed.consts, strict=True))
    env.update(zip(jaxpr.invars, args, strict=True))
    stages = _stages(jaxpr)
    names = _sources(jaxpr)
    for s in range(max(stages, default=-1) + 1):
        deferred = []
        for eqn, stage in zip(jaxpr.eqns, stages, strict=True):
            if stage != s:
                continue
            if _kept(eqn):
                deferred.append(eqn)
            else:
                outs = _bind(eqn, [_read(env, v) for v in eqn.invars])
                env.update(zip(eqn.outvars, outs, strict=True))
        if not deferred:
            continue
        for eqn, o in zip(deferred, _stage(deferred, names, env, witness), strict=True):
            env.update(zip(eqn.outvars, o, strict=True))
    return [_read(env, v) for v in jaxpr.outvars]
