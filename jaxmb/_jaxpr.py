"""Reading jaxprs through JAX's public ``jax.extend.core``: the few operations jaxmb needs, written
so that they work on every supported jax release."""

from __future__ import annotations

import jax.extend.core as jcore

__all__ = ["bind", "subjaxprs"]


def bind(eqn, args):
    """The outputs of equation ``eqn`` applied to ``args``, as a list."""
    params = eqn.primitive.get_bind_params(eqn.params)
    # older releases return (subfunctions, params), newer ones the params alone
    subfuns, params = params if isinstance(params, tuple) else ((), params)
    out = eqn.primitive.bind(*subfuns, *args, **params)
    return list(out) if eqn.primitive.multiple_results else [out]


def subjaxprs(params) -> list:
    """The jaxprs among an equation's parameters (a cond's branches, a loop's body, a nested
    jit's program), as :class:`jax.extend.core.Jaxpr`."""
    out = []
    for value in params.values():
        for v in value if isinstance(value, tuple | list) else (value,):
            if isinstance(v, jcore.ClosedJaxpr):
                out.append(v.jaxpr)
            elif isinstance(v, jcore.Jaxpr):
                out.append(v)
    return out
