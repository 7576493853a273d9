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
    ok = np.asarray(got.converged)
    assert ok.mean() > 0.95
    same_iterations = np.asarray(got.iterations) == np.asarray(lu.iterations)
    assert np.mean(same_iterations) > 0.98
    res = jax.vmap(lambda q: cons(q, t, params))(got.q[ok])
    assert float(jnp.max(jnp.abs(res))) < 1e-12
    same = ok & same_iterations
    np.testing.assert_allclose(np.asarray(got.q)[same], np.asarray(lu.q)[same], atol=1e-10)
