"""Checks shared by the tests of the structured linear solvers (banded, block substitution)."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxmb import Status


def assert_agrees_with_lu(cons, t, params, got, lu, nonfinite):
    """``got`` and ``lu`` (solve_batch results from the same guesses, the second with dense LU
    steps) agree: the same statuses (guess ``nonfinite`` NONFINITE), converged guesses solve
    C = 0, and the same iterates to rounding, hence the same iteration counts on all but
    chaotic guesses."""
    np.testing.assert_array_equal(np.asarray(got.status), np.asarray(lu.status))
    assert int(got.status[nonfinite]) == Status.NONFINITE
    ok = np.asarray(got.ok)
    assert ok.mean() > 0.95
    same_iterations = np.asarray(got.steps) == np.asarray(lu.steps)
    assert np.mean(same_iterations) > 0.98
    res = jax.vmap(lambda q: cons(q, t, params))(got.q[ok])
    assert float(jnp.max(jnp.abs(res))) < 1e-12
    same = ok & same_iterations
    np.testing.assert_allclose(np.asarray(got.q)[same], np.asarray(lu.q)[same], atol=1e-10)


def assert_single_solve_and_gradient(model, q0, t, name, solver):
    """One ``solve`` with ``linear_solver=solver`` matches dense LU (status, iterations, q), and
    d q / d params[name] (the implicit function theorem) matches central differences."""
    import jaxmb

    def solved(p, how):
        return jaxmb.solve(model.constraints, q0, t, dict(model.params, **{name: p}),
                           linear_solver=how)

    p0 = float(model.params[name])
    a, b = solved(p0, solver), solved(p0, "lu")
    assert int(a.status) == Status.CONVERGED and int(a.steps) == int(b.steps)
    np.testing.assert_allclose(np.asarray(a.q), np.asarray(b.q), atol=1e-12)
    grad = jax.jacfwd(lambda p: solved(p, solver).q)(p0)
    h = 1e-6
    fd = (solved(p0 + h, solver).q - solved(p0 - h, solver).q) / (2 * h)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(fd), rtol=1e-6, atol=1e-8)
