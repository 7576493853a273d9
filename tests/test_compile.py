"""jaxmb's kernel compilation (jaxmb/_compile.py): options probed, switchable, and never a
change of results or an error under a user's transformations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmb
from jaxmb import _compile


def _slider_crank_batch(B, seed=0):
    """The library's slider-crank model and B guesses scattered about its assembled q0."""
    m = jaxmb.models.slider_crank()
    rng = np.random.default_rng(seed)
    return m, np.asarray(m.q0) + 0.05 * rng.normal(size=(B, len(m.q0)))


def test_unknown_option_is_not_accepted():
    assert not _compile._accepted("xla_this_option_does_not_exist", True)


def test_kernel_options_and_switch(monkeypatch):
    monkeypatch.delenv("JAXMB_XLA_DEFAULTS", raising=False)
    opts = _compile.kernel_options()
    assert isinstance(opts, dict)
    for name, value in opts.items():
        assert (name, value) in _compile._OPTIONS
    monkeypatch.setenv("JAXMB_XLA_DEFAULTS", "1")
    assert _compile.kernel_options() == {}
    monkeypatch.setenv("JAXMB_XLA_DEFAULTS", "0")
    assert _compile.kernel_options() == opts


def test_solve_batch_same_results_with_and_without_options(monkeypatch):
    m, q0s = _slider_crank_batch(300)
    q0s[7] = np.nan  # one bad guess, flagged alone either way
    monkeypatch.setenv("JAXMB_XLA_DEFAULTS", "1")
    ref = jaxmb.solve_batch(m.constraints, q0s, 0.3, m.params)
    monkeypatch.setenv("JAXMB_XLA_DEFAULTS", "0")
    got = jaxmb.solve_batch(m.constraints, q0s, 0.3, m.params)
    np.testing.assert_array_equal(np.asarray(got.status), np.asarray(ref.status))
    np.testing.assert_array_equal(np.asarray(got.iterations), np.asarray(ref.iterations))
    ok = np.asarray(ref.converged)
    assert ok.sum() >= 290 and not ok[7]
    # a reduction may be summed in another order: agreement to rounding, not bit for bit
    np.testing.assert_allclose(np.asarray(got.q)[ok], np.asarray(ref.q)[ok], rtol=0,
                               atol=1e-13)


def test_kernel_jit_under_user_transformations():
    @_compile.kernel_jit(static_argnames=("scale",))
    def f(x, scale):
        return scale * jnp.max(jnp.abs(x), axis=-1)

    x = jnp.asarray(np.arange(12.0).reshape(3, 4) - 5.0)
    expected = 2.0 * np.max(np.abs(np.asarray(x)), axis=-1)
    np.testing.assert_allclose(f(x, scale=2.0), expected)
    np.testing.assert_allclose(f(x, 2.0), expected)
    # a user's jit with traced and with concrete arguments (a nested jit either way)
    np.testing.assert_allclose(jax.jit(lambda y: f(y, 2.0))(x), expected)
    np.testing.assert_allclose(jax.jit(lambda: f(x, 2.0))(), expected)
    np.testing.assert_allclose(jax.vmap(lambda y: f(y, 2.0))(x), expected)
    g = jax.grad(lambda y: f(y, 2.0).sum())(x)
    fd = np.zeros((3, 4))
    fd[np.arange(3), np.argmax(np.abs(np.asarray(x)), axis=-1)] = 2.0 * np.sign(
        np.asarray(x)[np.arange(3), np.argmax(np.abs(np.asarray(x)), axis=-1)])
    np.testing.assert_allclose(g, fd)
    with pytest.raises(TypeError):
        f(x)  # a genuine error in the call is raised, not swallowed by the fallback


def test_tuned_jit_times_the_variants_it_can_compile(monkeypatch):
    monkeypatch.delenv("JAXMB_XLA_DEFAULTS", raising=False)
    bogus = (("xla_this_option_does_not_exist", True),)
    f = _compile.tuned_jit(lambda x, s: s * jnp.sin(x) ** 2,
                           variants=(("default", ()), ("legacy", _compile.LEGACY_EMITTERS),
                                     ("bogus", bogus)))
    x = jnp.linspace(0.0, 3.0, 1000)
    np.testing.assert_allclose(f(x, 2.0), 2.0 * np.sin(np.asarray(x)) ** 2, rtol=1e-12)
    (sig, choice), = f.choices.items()
    legacy_ok = all(_compile._accepted(k, v) for k, v in _compile.LEGACY_EMITTERS)
    if legacy_ok:
        times = f.timings[sig]
        assert set(times) == {"default", "legacy"}  # the unknown option is never compiled
        assert choice == min(times, key=times.get)
    # served from the choice afterwards, and plain jit (inlined) under a user's jit
    np.testing.assert_allclose(f(x, 3.0), 3.0 * np.sin(np.asarray(x)) ** 2, rtol=1e-12)
    np.testing.assert_allclose(jax.jit(f)(x, 3.0), 3.0 * np.sin(np.asarray(x)) ** 2,
                               rtol=1e-12)
    assert len(f.choices) == 1
    # concrete arguments while a user's jit traces: inlined, nothing timed or recorded
    fresh = _compile.tuned_jit(lambda x, s: s * jnp.sin(x) ** 2)
    np.testing.assert_allclose(jax.jit(lambda: fresh(x, 3.0))(), 3.0 * np.sin(np.asarray(x)) ** 2,
                               rtol=1e-12)
    assert not fresh.choices and not fresh.timings
    with pytest.raises(ValueError, match="accepts none of the variants"):
        _compile.tuned_jit(lambda x: x, variants=(("bogus", bogus),))(x)
    g = jax.grad(lambda s: jnp.sum(f(x, s)))(2.0)
    np.testing.assert_allclose(g, np.sum(np.sin(np.asarray(x)) ** 2), rtol=1e-12)
