"""The replay of one lane's C (jaxmb.newton._program): the same values and derivatives as the
function itself, the transcendental functions of scalars grouped in one conditional per stage,
nested jits inlined, and whole solves through the kernel that uses it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmb
from jaxmb import Status
from jaxmb.newton._program import _PARTNERS, _TANGENTS, TRANSCENDENTAL, _stages, flatten, replay


@jax.jit
def _inner(x):
    return jnp.sin(x[0]) * x[1]


def _f(q, t):
    """Stage 0: cos, sin (in a nested jit), exp, atan2; stage 1: sqrt of a sum with cos^2;
    a vector tanh that stays where it is."""
    a = jnp.sqrt(1.0 + jnp.cos(q[0]) ** 2)
    return jnp.stack([_inner(q), a * jnp.exp(q[1] * t), jnp.tanh(q) @ q,
                      jnp.atan2(q[0], q[1]), 2.0 * q[0] - q[1]])


def _replayed(fn, q, t):
    flat = flatten(jax.make_jaxpr(fn)(q, t))
    return lambda q_, t_: replay(flat, [q_, t_], t_)[0]


Q = jnp.array([0.3, -0.7])
T = jnp.asarray(0.5)


def _conds(jaxpr):
    """The conditionals of ``jaxpr``, those inside its custom_jvp calls included."""
    found = []
    for e in jaxpr.eqns:
        if e.primitive.name == "cond":
            found.append(e)
        else:
            if "call_jaxpr" in e.params:
                found += _conds(e.params["call_jaxpr"].jaxpr)
    return found


def test_nested_jits_are_inlined():
    closed = jax.make_jaxpr(_f)(Q, T)
    assert any(e.primitive.name in ("jit", "pjit") for e in closed.jaxpr.eqns)
    flat = flatten(closed)
    names = [e.primitive.name for e in flat.jaxpr.eqns]
    assert "sin" in names and "jit" not in names and "pjit" not in names
    stages = dict(zip(names, _stages(flat.jaxpr), strict=False))
    assert stages["cos"] == 0 and stages["sin"] == 0 and stages["sqrt"] == 1
    np.testing.assert_array_equal(jax.core.eval_jaxpr(flat.jaxpr, flat.consts, Q, T)[0],
                                  _f(Q, T))


def test_one_conditional_per_stage_and_vectors_left_alone():
    g = _replayed(_f, Q, T)
    jaxpr = jax.make_jaxpr(g)(Q, T).jaxpr
    conds = _conds(jaxpr)
    assert len(conds) == 2  # stage 0 (cos, sin, exp, atan2) and stage 1 (sqrt)
    inside = [{e.primitive.name for e in c.params["branches"][0].jaxpr.eqns} for c in conds]
    assert inside == [{"cos", "sin", "exp", "atan2"}, {"sqrt"}]
    assert "tanh" in {e.primitive.name for e in jaxpr.eqns}  # a vector: not kept


def test_no_transcendental_no_conditional():
    g = _replayed(lambda q, t: jnp.stack([q[0] * q[1] - t, q[0] + q[1]]), Q, T)
    assert not _conds(jax.make_jaxpr(g)(Q, T).jaxpr)


def test_same_values_and_derivatives_as_the_function():
    g = _replayed(_f, Q, T)
    np.testing.assert_array_equal(jax.jit(g)(Q, T), jax.jit(_f)(Q, T))
    for jac in (jax.jacfwd, jax.jacrev):
        np.testing.assert_allclose(jax.jit(jac(g))(Q, T), jax.jit(jac(_f))(Q, T),
                                   rtol=1e-15, atol=1e-15)
    # the time derivative too (t is both an argument and the predicate's source)
    np.testing.assert_allclose(jax.jit(jax.jacfwd(g, 1))(Q, T), jax.jacfwd(_f, 1)(Q, T),
                               rtol=1e-15, atol=1e-15)


def test_vmap_over_lanes_and_over_times():
    g = _replayed(_f, Q, T)
    qs = jnp.stack([Q, 2 * Q, -Q])
    np.testing.assert_array_equal(jax.jit(jax.vmap(g, (0, None)))(qs, T),
                                  jax.jit(jax.vmap(_f, (0, None)))(qs, T))
    ts = jnp.array([0.1, 0.5, 2.0])  # a batched predicate: both branches, the same values
    np.testing.assert_allclose(jax.jit(jax.vmap(g))(qs, ts), jax.vmap(_f)(qs, ts),
                               rtol=1e-15, atol=1e-15)


def test_nan_time_takes_the_other_branch_with_the_same_values():
    g = jax.jit(_replayed(_f, Q, T))
    np.testing.assert_array_equal(g(Q, jnp.nan), _f(Q, jnp.nan))


def test_custom_derivative_rules_pass_through():
    def fn(q, t):
        return jnp.stack([jax.nn.softplus(q[0]) - jnp.cos(q[1]) * t, q[0] * q[1]])

    g = _replayed(fn, Q, T)
    np.testing.assert_allclose(jax.jit(jax.jacfwd(g))(Q, T), jax.jacfwd(fn)(Q, T),
                               rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_solves_with_kept_functions_match_the_closed_form(rng, dtype):
    """Seed task 4 (tan of a scalar angle) through solve_batch and solve: the closed-form
    root (r, phi) = (5, atan(4/3)) from guesses near it, in both precisions."""
    model = jaxmb.models.seed_task4()
    q0s = np.array([5.0, 0.9]) + rng.uniform(-0.5, 0.5, (300, 2))
    sols = jaxmb.solve_batch(model.constraints, q0s.astype(dtype), 0.0, model.params)
    assert np.all(np.asarray(sols.status) == Status.CONVERGED)
    tol = 1e-12 if dtype == np.float64 else 2e-5
    np.testing.assert_allclose(np.asarray(sols.q), np.broadcast_to([5.0, np.arctan(4 / 3)],
                                                                  (300, 2)), rtol=tol)
    one = jax.jit(lambda q: jaxmb.solve(model.constraints, q, 0.0, model.params).q)(
        jnp.asarray(q0s[0], dtype))
    np.testing.assert_allclose(one, [5.0, np.arctan(4 / 3)], rtol=tol)


def _inside(jaxpr):
    """The primitives evaluated in the conditionals of ``jaxpr``, with repeats."""
    return sorted(e.primitive.name for c in _conds(jaxpr)
                  for e in c.params["branches"][0].jaxpr.eqns
                  if e.primitive.name in TRANSCENDENTAL)


def test_one_value_written_twice_is_evaluated_once():
    """cos(q0) traced in two places (two slices of q) is one evaluation, and sin's tangent
    reads that cos: the jvp's conditional holds one sin and one cos, its tangents none."""
    def fn(q, t):
        return jnp.stack([jnp.cos(q[0]) * q[1], jnp.sin(q[0]) + jnp.cos(q[0]) * t])

    g = _replayed(fn, Q, T)
    assert _inside(jax.make_jaxpr(g)(Q, T).jaxpr) == ["cos", "sin"]
    jvp = jax.make_jaxpr(lambda q, t: jax.jvp(lambda x: g(x, t), (q,), (q,)))(Q, T).jaxpr
    assert _inside(jvp) == ["cos", "sin"]
    assert not {e.primitive.name for e in jvp.eqns} & TRANSCENDENTAL
    np.testing.assert_array_equal(jax.jit(g)(Q, T), jax.jit(fn)(Q, T))
    for jac in (jax.jacfwd, jax.jacrev):
        np.testing.assert_array_equal(jax.jit(jac(g))(Q, T), jax.jit(jac(fn))(Q, T))


_UNARY = {"sin": jnp.sin, "cos": jnp.cos, "sinh": jnp.sinh, "cosh": jnp.cosh, "tan": jnp.tan,
          "tanh": jnp.tanh, "logistic": jax.nn.sigmoid, "exp": jnp.exp, "expm1": jnp.expm1,
          "log": jnp.log, "log1p": jnp.log1p, "sqrt": jnp.sqrt, "rsqrt": jax.lax.rsqrt,
          "atan": jnp.arctan}


@pytest.mark.parametrize("name", sorted(_TANGENTS))
def test_tangents_from_buffers(name):
    """Every rule of _TANGENTS: the jvp's conditional evaluates the function once (and its
    partner) and no transcendental function is left in the tangents; the derivatives (forward
    and reverse mode, second ones too, float64 and float32) are those of the function to a
    few units of rounding (JAX's rule, evaluated where XLA fuses the function into the tangent,
    can read a value of it one unit away from the value it returns)."""
    def fn(q, t):
        if name == "atan2":
            v = jnp.arctan2(q[0], q[1])
        else:
            v = _UNARY[name](q[0])
        return jnp.stack([v * t + q[1], v * v - q[0]])

    for dtype in (np.float64, np.float32):
        q, t = jnp.asarray([0.7, 1.3], dtype), jnp.asarray(0.5, dtype)
        g = _replayed(fn, q, t)
        jvp = jax.make_jaxpr(lambda q_, t_, g=g: jax.jvp(lambda x: g(x, t_), (q_,), (q_,)))
        assert _inside(jvp(q, t).jaxpr) == sorted({name, _PARTNERS.get(name, name)})
        assert not {e.primitive.name for e in jvp(q, t).jaxpr.eqns} & TRANSCENDENTAL
        eps = float(jnp.finfo(dtype).eps)
        np.testing.assert_allclose(jax.jit(g)(q, t), fn(q, t), rtol=4 * eps, atol=4 * eps)
        for jac in (jax.jacfwd, jax.jacrev):
            np.testing.assert_allclose(jax.jit(jac(g))(q, t), jac(fn)(q, t), rtol=8 * eps,
                                       atol=8 * eps)
        h = jax.jit(jax.hessian(lambda x, g=g, t=t: g(x, t)[1]))(q)
        np.testing.assert_allclose(h, jax.hessian(lambda x, t=t: fn(x, t)[1])(q),
                                   rtol=100 * eps, atol=100 * eps)


def test_functions_without_a_rule_keep_jaxs_derivatives():
    """A kept function with no rule (cbrt here) is evaluated in a conditional of its own, with
    JAX's rule; one with a rule beside it is not affected."""
    def fn(q, t):
        return jnp.stack([jnp.cbrt(q[0]) * t, jnp.tan(q[1])])

    g = _replayed(fn, Q, T)
    assert _inside(jax.make_jaxpr(g)(Q, T).jaxpr) == ["cbrt", "tan"]
    assert len(_conds(jax.make_jaxpr(g)(Q, T).jaxpr)) == 2
    for jac in (jax.jacfwd, jax.jacrev):
        np.testing.assert_allclose(jax.jit(jac(g))(Q, T), jax.jit(jac(fn))(Q, T), rtol=1e-15)


def test_literal_arguments_are_never_taken_for_each_other():
    """Functions of literals have no name of their own value: sin(2) and cos(3) are not
    partners, and each is evaluated (the derivative of a constant is zero)."""
    def fn(q, t):
        return jnp.stack([jnp.sin(2.0) * q[0] + jnp.cos(3.0) * t, jnp.cos(q[1]) * jnp.sin(2.0)])

    g = _replayed(fn, Q, T)
    np.testing.assert_allclose(jax.jit(g)(Q, T), fn(Q, T), rtol=1e-15)
    for jac in (jax.jacfwd, jax.jacrev):
        np.testing.assert_allclose(jax.jit(jac(g))(Q, T), jac(fn)(Q, T), rtol=1e-15,
                                   atol=1e-16)
