"""How jaxmb compiles its programs and what it caches, seen from the public API: kernels inline
into a user's transformations, programs are kept on disk by JAX's persistent cache alone,
jaxmb's caches let go of a function, and the speed switch is checked."""

import gc
import os
import subprocess
import sys
import weakref

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmb


def test_kernels_inline_into_a_users_transformations():
    """solve's kernel under a user's jit with traced and with concrete arguments (a nested jit
    takes no compiler options, so it must inline), vmap and grad."""
    m = jaxmb.models.seed_task4()
    want = np.array([5.0, np.arctan(4 / 3)])
    q0 = jnp.asarray(m.q0)
    np.testing.assert_allclose(jax.jit(lambda q: jaxmb.solve(m.constraints, q,
                                                             params=m.params).q)(q0), want)
    np.testing.assert_allclose(jax.jit(lambda: jaxmb.solve(m.constraints, q0,
                                                           params=m.params).q)(), want)
    np.testing.assert_allclose(jax.jit(lambda: jaxmb.solve_batch(
        m.constraints, np.asarray(q0)[None], params=m.params).q)(), want[None])
    np.testing.assert_allclose(jax.vmap(lambda q: jaxmb.solve(m.constraints, q,
                                                              params=m.params).q)(q0[None]),
                               want[None])
    g = jax.grad(lambda h: jaxmb.solve(m.constraints, q0, params={"c": 3.0, "h": h}).q[0])(4.0)
    np.testing.assert_allclose(g, 4.0 / 5.0, rtol=1e-12)


def test_a_batched_term_is_the_plain_vmap_and_inlines_into_a_users_jit():
    m = jaxmb.models.slider_crank()
    q = np.asarray(m.q0) + 0.05 * np.random.default_rng(0).normal(size=(50, len(m.q0)))
    f = m.constraints.batched("C")
    want = np.asarray(jax.vmap(lambda x: m.constraints(x, 0.3, m.params))(q))
    np.testing.assert_allclose(jax.jit(lambda: f(q, 0.3, m.params))(), want, atol=1e-14)
    np.testing.assert_allclose(f(q, 0.3, m.params), want, atol=1e-14)
    # equal constraints share one batched term's program: a new wrapper of the same function
    again = jaxmb.Constraints(m.constraints.fn).batched("C")
    np.testing.assert_array_equal(np.asarray(again(q, 0.3, m.params)),
                                  np.asarray(f(q, 0.3, m.params)))


def test_the_command_keeps_compiled_programs_on_disk(tmp_path):
    """A second run of the command in a fresh process finds every program it compiles in
    the cache: the directory gains nothing; --no-cache leaves it alone."""
    env = dict(os.environ, JAXMB_CACHE_DIR=str(tmp_path / "cache"))
    env.pop("JAXMB_NO_CACHE", None)
    command = [sys.executable, "-m", "jaxmb", "analyze", "seed-task4", "--steps", "3"]

    def run(*extra):
        subprocess.run(command + list(extra), env=env, check=True, capture_output=True,
                       cwd=tmp_path)
        return sorted(p.name for p in (tmp_path / "cache").rglob("*") if p.is_file())

    first = run()
    assert len(first) > 0
    assert run() == first
    (tmp_path / "other").mkdir()
    env["JAXMB_CACHE_DIR"] = str(tmp_path / "other")
    run("--no-cache")
    assert not any((tmp_path / "other").iterdir())


@pytest.mark.xfail(jax.__version_info__ < (0, 10), strict=False,
                   reason="jax 0.8's C++ jit cache keeps a jit's static arguments (here the "
                          "Constraints that wraps the function) after clear_cache()")
def test_clear_caches_lets_go_of_a_constraint_function():
    """What jaxmb derived from a function (its program, pattern, step solver, compiled
    kernels) is released by clear_caches, and the function with it; solving again after it
    gives the same result."""
    def make():
        def circle(q, t, p):
            return jnp.stack([q[0] ** 2 + q[1] ** 2 - p ** 2, q[1] - 0.5 * q[0]])
        return circle

    fn = make()
    q0s = 1.0 + 0.1 * np.random.default_rng(0).normal(size=(20, 2))
    first = jaxmb.solve_batch(fn, q0s, 0.0, 1.5)
    jaxmb.solve(fn, q0s[0], 0.0, 1.5)
    jaxmb.kinematic_analysis(fn, q0s[0], np.linspace(0, 1, 3), 1.5, method="auto")
    ref = weakref.ref(fn)
    del fn
    jaxmb.clear_caches()
    gc.collect()
    assert ref() is None
    again = jaxmb.solve_batch(make(), q0s, 0.0, 1.5)
    np.testing.assert_array_equal(np.asarray(again.q), np.asarray(first.q))


def test_the_speed_switch_names_its_devices(monkeypatch):
    m = jaxmb.models.seed_task4()
    monkeypatch.setenv("JAXMB_DISABLE", "buffering,no_such_device")
    with pytest.raises(ValueError, match="no_such_device.*buffering"):
        jaxmb.solve_batch(m.constraints, m.q0[None], params=m.params)
    monkeypatch.setenv("JAXMB_DISABLE", "all")
    sol = jaxmb.solve_batch(m.constraints, m.q0[None], params=m.params)
    assert int(sol.status[0]) == jaxmb.Status.CONVERGED
