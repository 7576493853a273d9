"""Bad input to Constraints: trace-time errors, the eager check(), degrees_of_freedom.

Every error is matched on the message a user reads, under plain calls and under jit/vmap.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmb
from jaxmb.constraints import DegreesOfFreedom, as_constraints

SEED3 = jaxmb.models.seed_task3()
Q3 = np.array([1.0, 0.5, 2.0, 0.3, 0.2, 0.1])  # inside the domain x >= 0, z > 0


def circle(q, t):
    x, y = q
    return jnp.stack([x**2 + y**2 - 1.0, y - jnp.sin(t)])


def circle_p(q, t, params):
    x, y = q
    return jnp.stack([x**2 + y**2 - params["r"] ** 2, y - jnp.sin(params["w"] * t)])


P = {"r": 1.0, "w": 2.0}
Q2 = np.array([0.6, 0.8])


# ---------------------------------------------------------------------------------------------
# what fn returns


def _scalar(q, t):
    return q[0] ** 2 + q[1] ** 2 - 1.0


def _column(q, t):
    return jnp.stack([q[0] ** 2 - 1.0, q[1] - t])[:, None]


def _integers(q, t):
    return jnp.array([1, 2])


def _not_an_array(q, t):
    return {"c": q}


@pytest.mark.parametrize("wrap", ["eager", "jit", "vmap"])
def test_scalar_output_is_a_trace_time_error(wrap):
    cons = jaxmb.Constraints(_scalar)
    f = {"eager": cons.C_q, "jit": jax.jit(cons.C_q),
         "vmap": jax.vmap(cons.C_q, in_axes=(0, None))}[wrap]
    q = Q2 if wrap != "vmap" else np.stack([Q2, Q2])
    with pytest.raises(ValueError, match=r"must return a 1-D array of shape \(m,\), got a "
                                         r"scalar \(shape \(\)\).*jnp.stack"):
        f(q, 0.0)


@pytest.mark.parametrize("term", ["__call__", "C_t", "acceleration_rhs"])
def test_2d_output_is_a_trace_time_error(term):
    cons = jaxmb.Constraints(_column)
    args = (Q2, Q2, 0.0) if term == "acceleration_rhs" else (Q2, 0.0)
    with pytest.raises(ValueError, match=r"got an array of shape \(2, 1\) for q of shape \(2,\)"):
        jax.jit(getattr(cons, term))(*args)


def test_integer_output_is_an_error():
    with pytest.raises(TypeError, match=r"real floating-point array, got dtype int"):
        jaxmb.Constraints(_integers)(Q2, 0.0)


def test_non_array_output_is_an_error():
    with pytest.raises(TypeError, match=r"must return an array of shape \(m,\), got dict"):
        jaxmb.Constraints(_not_an_array)(Q2, 0.0)


def test_solve_reports_the_same_error():
    """newton calls cons._call inside jit: the structural error surfaces there too."""
    with pytest.raises(ValueError, match=r"got a scalar"):
        jaxmb.solve(_scalar, Q2)


# ---------------------------------------------------------------------------------------------
# the shapes of q, q_dot, q_ddot and t


@pytest.mark.parametrize("q, shape", [(np.ones((3, 2)), r"\(3, 2\)"), (1.0, r"\(\)")])
def test_q_must_be_1d(q, shape):
    cons = jaxmb.Constraints(circle)
    for f in (cons, cons.C_q, jax.jit(cons.C_tt)):
        with pytest.raises(ValueError, match=rf"q must be a 1-D array of shape \(n,\), got shape "
                                             rf"{shape}"):
            f(q, 0.0)


def test_batch_without_vmap_points_to_vmap():
    with pytest.raises(ValueError, match=r"use jax.vmap"):
        jaxmb.Constraints(circle).acceleration_rhs(np.ones((4, 2)), np.ones((4, 2)), 0.0)


def test_vmap_over_the_wrong_axis_is_caught():
    """vmap over a (B,) q leaves each lane a scalar q: an error, not a silent broadcast."""
    cons = jaxmb.Constraints(circle)
    with pytest.raises(ValueError, match=r"q must be a 1-D array.*got shape \(\)"):
        jax.vmap(cons, in_axes=(0, None))(Q2, 0.0)


@pytest.mark.parametrize("term, args", [
    ("C_dot", (Q2, np.ones(3), 0.0)),
    ("quadratic_velocity_term", (Q2, np.ones((2, 1)), 0.0)),
    ("acceleration_rhs", (Q2, np.ones(1), 0.0)),
    ("C_ddot", (Q2, np.ones(2), np.ones(5), 0.0)),
])
def test_velocity_shape_must_match_q(term, args):
    name = "q_ddot" if term == "C_ddot" else "q_dot"
    with pytest.raises(ValueError, match=rf"{name} must have the shape of q, \(2,\), got shape"):
        getattr(jaxmb.Constraints(circle), term)(*args)


def test_t_must_be_a_scalar():
    with pytest.raises(ValueError, match=r"t must be a scalar \(shape \(\)\), got an array of "
                                         r"shape \(1,\)"):
        jax.jit(jaxmb.Constraints(circle).C_t)(Q2, np.array([0.1]))


def test_complex_q_is_rejected():
    with pytest.raises(TypeError, match=r"q must be a real floating-point array, got dtype "
                                        r"complex"):
        jaxmb.Constraints(circle)(Q2 + 0j, 0.0)


def test_integer_q_is_promoted():
    c = jaxmb.Constraints(circle)(np.array([1, 0]), 0.0)
    assert jnp.issubdtype(c.dtype, jnp.floating)
    np.testing.assert_allclose(c, [0.0, 0.0])


# ---------------------------------------------------------------------------------------------
# the number of arguments of fn


def test_params_given_to_a_two_argument_fn():
    cons = jaxmb.Constraints(circle)
    for f, args in ((cons, (Q2, 0.0, P)), (cons.C_q, (Q2, 0.0, P)),
                    (jax.jit(cons.acceleration_rhs), (Q2, Q2, 0.0, P))):
        with pytest.raises(TypeError, match=r"params were given, but constraint function "
                                            r"circle\(q, t\) takes only \(q, t\)"):
            f(*args)


def test_params_missing_for_a_three_argument_fn():
    cons = jaxmb.Constraints(circle_p)
    with pytest.raises(TypeError, match=r"circle_p\(q, t, params\) needs params.*but params "
                                        r"is None: pass params="):
        jax.jit(cons.C_q)(Q2, 0.0)
    with pytest.raises(TypeError, match=r"needs params"):
        jaxmb.solve(circle_p, Q2)


@pytest.mark.parametrize("fn, match", [
    (lambda q: q, r"must take \(q, t\) or \(q, t, params\); it takes 1 positional"),
    (lambda q, t, p, extra: q, r"it takes 4 positional"),
    (lambda: 0.0, r"it takes 0 positional"),
])
def test_wrong_arity_fails_at_construction(fn, match):
    with pytest.raises(TypeError, match=match):
        jaxmb.Constraints(fn)


def test_required_keyword_only_argument_fails_at_construction():
    def fn(q, t, *, scale):
        return q * scale

    with pytest.raises(TypeError, match=r"required keyword-only arguments \['scale'\]"):
        jaxmb.Constraints(fn)


class _Callable:
    def __call__(self, q, t, params):
        return circle_p(q, t, params)


class _Holder:
    def method(self, q, t):
        return circle(q, t)


@pytest.mark.parametrize("fn, params", [
    (lambda q, t, params=None: circle(q, t), None),           # optional params, not given
    (lambda q, t, params=None: circle_p(q, t, params), P),    # optional params, given
    (lambda q, *args: circle(q, *args[:1]), None),            # *args takes anything
    (functools.partial(circle_p, params=P), None),            # partial binds params
    (jax.jit(circle_p), P),                                   # a jitted function
    (_Callable(), P),                                         # a callable object
    (_Holder().method, None),                                 # a bound method
])
def test_accepted_signatures(fn, params):
    cons = jaxmb.Constraints(fn)
    r = 1.0 if params is None else params["r"]
    q = np.array([0.6, 0.8]) * r
    np.testing.assert_allclose(jax.jit(cons.C_q)(q, 0.0, params)[0], 2 * q)


def test_builtin_without_signature_is_called_unchecked():
    """Python cannot read a signature from some callables: nothing is checked up front."""

    class NoSignature:
        __signature__ = "not a signature"  # makes inspect.signature raise

        def __call__(self, q, t):
            return circle(q, t)

    cons = jaxmb.Constraints(NoSignature())
    np.testing.assert_allclose(cons(Q2, 0.0), [0.0, 0.8])


# ---------------------------------------------------------------------------------------------
# the Constraints object itself


def test_equality_and_hash_follow_the_function():
    a, b = jaxmb.Constraints(circle), jaxmb.Constraints(circle)
    assert a == b and hash(a) == hash(b)
    assert a != jaxmb.Constraints(circle_p)
    assert a != jaxmb.Constraints(circle, jacobian="rev")
    assert jaxmb.Constraints(a) == a  # a Constraints unwraps
    assert as_constraints(a) is a
    assert as_constraints(circle) == a
    assert "circle" in repr(a)


def test_bad_options():
    with pytest.raises(TypeError, match=r"expects a callable"):
        jaxmb.Constraints(3.0)
    with pytest.raises(ValueError, match=r"jacobian must be one of \('auto', 'fwd', 'rev'\), "
                                         r"got 'reverse'"):
        jaxmb.Constraints(circle, jacobian="reverse")


def test_auto_jacobian_falls_back_to_forward_mode():
    """m = 1, n = 6 picks reverse mode, which cannot go through a while_loop; forward can."""

    def fn(q, t):
        def body(c):
            return c[0] + 1, c[1] * 1.5

        _, s = jax.lax.while_loop(lambda c: c[0] < 2, body, (0, jnp.sum(q**2)))
        return jnp.atleast_1d(s + t)

    q = np.arange(6.0)
    want = 2.25 * 2 * q
    np.testing.assert_allclose(jaxmb.Constraints(fn).C_q(q, 0.0)[0], want, rtol=1e-15)
    np.testing.assert_allclose(jax.jit(jaxmb.Constraints(fn).C_qt)(q, 0.0)[0], 0.0)
    with pytest.raises(ValueError, match=r"Reverse-mode differentiation does not work"):
        jaxmb.Constraints(fn, jacobian="rev").C_q(q, 0.0)


# ---------------------------------------------------------------------------------------------
# check(): eager, names the bad rows


def test_check_passes_and_returns_self():
    cons = SEED3.constraints
    assert cons.check(Q3) is cons
    circle = jaxmb.Constraints(circle_p)
    assert circle.check(Q2, 0.3, P, m=2) is circle


def test_check_sqrt_of_negative_z_names_row_0():
    q = Q3.copy()
    q[2] = -1.0
    with pytest.raises(ValueError, match=r"seed_task3 is not finite at q = .*rows \[0\] "
                                         r"\(C\[0\] = nan\).*domain"):
        SEED3.constraints.check(q)


def test_check_fractional_power_of_negative_x_names_row_2():
    q = Q3.copy()
    q[0] = -0.5
    with pytest.raises(ValueError, match=r"rows \[2\] \(C\[2\] = nan\)"):
        SEED3.constraints.check(q)


def test_check_infinite_jacobian_names_row_and_column():
    """At z = 0, C is finite but dC/dz = 1 / (2 sqrt z) is not: row 0, column 2 (z)."""
    q = Q3.copy()
    q[2] = 0.0
    with pytest.raises(ValueError, match=r"Jacobian C_q of seed_task3 is not finite.*"
                                         r"row 0: columns \[2\]"):
        SEED3.constraints.check(q)


def test_check_infinite_time_derivative():
    def fn(q, t):
        return jnp.stack([q[0] - jnp.sqrt(t), q[1]])

    with pytest.raises(ValueError, match=r"time derivative C_t of fn is not finite at t = 0.0: "
                                         r"rows \[0\]"):
        jaxmb.Constraints(fn).check(Q2, 0.0)


def test_check_wrong_dtype():
    def fn(q, t):
        return circle(q, t).astype(jnp.float32)

    with pytest.raises(ValueError, match=r"returned dtype float32 for q of dtype float64"):
        jaxmb.Constraints(fn).check(Q2)


def test_check_wrong_number_of_equations():
    with pytest.raises(ValueError, match=r"returned shape \(2,\), expected \(3,\)"):
        jaxmb.Constraints(circle).check(Q2, m=3)


def test_check_structural_errors_and_bad_inputs():
    with pytest.raises(ValueError, match=r"got a scalar"):
        jaxmb.Constraints(_scalar).check(Q2)
    with pytest.raises(ValueError, match=r"q has non-finite entries at coordinates \[1\]"):
        jaxmb.Constraints(circle).check(np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match=r"params\['w'\] is not finite"):
        jaxmb.Constraints(circle_p).check(Q2, 0.0, {"r": 1.0, "w": np.inf})
    with pytest.raises(ValueError, match=r"t is not finite"):
        jaxmb.Constraints(circle).check(Q2, np.nan)


def test_check_refuses_to_run_under_jit():
    cons = jaxmb.Constraints(circle)
    with pytest.raises(TypeError, match=r"check reads values, so it runs eagerly"):
        jax.jit(lambda q: cons.check(q) and q)(Q2)


# ---------------------------------------------------------------------------------------------
# degrees_of_freedom


def test_dof_of_the_seed_system():
    dof = jaxmb.degrees_of_freedom(SEED3.constraints, Q3)
    assert isinstance(dof, DegreesOfFreedom)
    assert dof == (3, 3, 0) and (dof.dof, dof.rank, dof.redundant) == (3, 3, 0)
    d, r, red = dof  # unpacks as a 3-tuple of int32 scalars, as under jit
    assert all(jnp.shape(v) == () and jnp.result_type(v) == jnp.int32 for v in (d, r, red))


def test_dof_with_a_redundant_equation():
    """A unit circle written twice over: one free coordinate, one redundant equation."""

    def fn(q, t, params):
        x, y = q
        c = x**2 + y**2 - params**2
        return jnp.stack([c, 2 * c, -c / 3])

    assert jaxmb.degrees_of_freedom(fn, Q2, 0.0, 1.0) == (1, 1, 2)
    assert jaxmb.degrees_of_freedom(fn, Q2, params=1.0, t=0.0).redundant == 2


def test_dof_threshold_follows_the_dtype():
    """A singular value 1e-10 of the largest counts in float64 and not in float32."""

    def fn(q, t):
        return jnp.stack([q[0], 1e-10 * q[1]]).astype(q.dtype)

    assert jaxmb.degrees_of_freedom(fn, np.ones(2)) == (0, 2, 0)
    assert jaxmb.degrees_of_freedom(fn, np.ones(2, np.float32)) == (1, 1, 1)
    assert jaxmb.degrees_of_freedom(fn, np.ones(2), rtol=1e-8) == (1, 1, 1)


def test_dof_under_jit_and_vmap():
    cons = jaxmb.Constraints(circle)
    out = jax.jit(jaxmb.degrees_of_freedom, static_argnums=0)(cons, Q2, 0.0)
    eager = jaxmb.degrees_of_freedom(cons, Q2, 0.0)
    assert tuple(int(v) for v in out) == (0, 2, 0)
    assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(eager)
    assert all(a.dtype == b.dtype and a.shape == b.shape for a, b in zip(out, eager, strict=True))
    qs = np.array([[0.6, 0.8], [1.0, 0.0], [0.0, 0.0]])  # at the origin C_q = [[0, 0], [0, 1]]
    out = jax.vmap(lambda q: jaxmb.degrees_of_freedom(cons, q, 0.0))(qs)
    np.testing.assert_array_equal(out.rank, [2, 2, 1])
    np.testing.assert_array_equal(out.dof, [0, 0, 1])


def test_dof_of_a_non_finite_jacobian_is_minus_one_eagerly_and_under_jit():
    q = Q3.copy()
    q[2] = 0.0
    eager = jaxmb.degrees_of_freedom(SEED3.constraints, q)
    jitted = jax.jit(lambda q_: jaxmb.degrees_of_freedom(SEED3.constraints, q_))(q)
    assert eager == jitted == (-1, -1, -1)
