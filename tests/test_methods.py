"""The solve methods: "newton", "lm" (Levenberg-Marquardt) and "auto" (Newton, then
Levenberg-Marquardt for the guesses Newton gives up on): convergence from poor guesses, every
assembly mode, the LOCAL_MINIMUM status, and the properties every method keeps (statuses per
guess, chunking, float32, transformations, gradients)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmb
from jaxmb import Status
from jaxmb.models import four_bar_closed_form


def _residual(model, q, t=0.0):
    return np.max(np.abs(np.asarray(jax.vmap(lambda x: model.constraints(x, t, model.params))(
        jnp.asarray(q)))), axis=1)


def _poor_guesses(model, B, width, seed=0):
    return np.random.default_rng(seed).uniform(-width, width, (B, len(model.q0)))


# --------------------------------------------------------------------- poor guesses converge


def test_globalised_methods_converge_where_newton_does_not():
    m = jaxmb.models.four_bar()
    q0s = _poor_guesses(m, 600, 4.0)
    got = {meth: jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params, method=meth)
           for meth in ("newton", "auto", "lm")}
    frac = {k: float(np.mean(np.asarray(s.ok))) for k, s in got.items()}
    assert frac["newton"] < 0.9 and frac["auto"] > 0.99 and frac["lm"] > 0.99
    for s in got.values():  # a CONVERGED guess is a root, whichever method found it
        ok = np.asarray(s.ok)
        assert (_residual(m, np.asarray(s.q)[ok]) < 1e-10).all()
    # "auto" is "newton", step for step, on the guesses Newton solves before "auto" would hand
    # them over (16 steps without progress, or 25 in all)
    newton, auto = got["newton"], got["auto"]
    same = np.asarray(newton.ok) & (np.asarray(newton.steps) <= 16)
    assert same.mean() > 0.7
    np.testing.assert_array_equal(np.asarray(auto.steps)[same],
                                  np.asarray(newton.steps)[same])
    # (two programs: XLA may round their arithmetic differently, by an ulp or two)
    q_auto, q_newton = np.asarray(auto.q)[same], np.asarray(newton.q)[same]
    np.testing.assert_allclose(q_auto, q_newton, rtol=0,
                               atol=4 * np.finfo(float).eps * np.max(np.abs(q_newton)))


def _dyad_on_four_bar(theta=0.7):
    """A dyad B-D-O6 hung on the coupler point B of a four-bar O2-A-B-O4, in point
    coordinates q = (Bx, By, Dx, Dy): B on two circles, then D on two. Four assembly modes,
    each a pair of circle intersections."""
    A = np.array([np.cos(theta), np.sin(theta)])
    O4, O6 = np.array([3.0, 0.0]), np.array([2.0, 0.5])
    b, c, e, f = 3.0, 2.5, 2.0, 2.0

    def fn(q, t):
        B, D = q[:2], q[2:]
        return jnp.stack([jnp.sum((B - A) ** 2) - b**2, jnp.sum((B - O4) ** 2) - c**2,
                          jnp.sum((D - B) ** 2) - e**2, jnp.sum((D - O6) ** 2) - f**2])

    def meet(P, r, Q, s):
        d = np.linalg.norm(Q - P)
        a = (r**2 - s**2 + d**2) / (2 * d)
        h = np.sqrt(r**2 - a**2)
        mid = P + a * (Q - P) / d
        perp = np.array([P[1] - Q[1], Q[0] - P[0]]) / d
        return mid + h * perp, mid - h * perp

    modes = [np.concatenate([B, D]) for B in meet(A, b, O4, c) for D in meet(B, e, O6, f)]
    return fn, np.array(modes)


def test_unique_solutions_finds_every_assembly_mode():
    """Four modes of a dyad on a four-bar and the two of the four-bar itself, from random
    guesses with the default method, each equal to its closed form."""
    fn, modes = _dyad_on_four_bar()
    q0s = np.random.default_rng(3).uniform(-5, 5, (4000, 4))
    sols = jaxmb.solve_batch(fn, q0s)
    configs, counts = jaxmb.unique_solutions(sols, atol=1e-6)
    assert len(counts) == 4
    for mode in modes:
        assert np.min(np.max(np.abs(configs - mode), axis=1)) < 1e-10
    assert np.all(counts > 0.1 * counts.sum())
    m = jaxmb.models.four_bar()
    t = 0.4
    theta = m.params["theta0"] + m.params["omega"] * t
    lengths = [m.params[k] for k in ("crank", "coupler", "rocker", "ground")]
    sols = jaxmb.solve_batch(m.constraints, _poor_guesses(m, 2000, 4.0, seed=7), t, m.params)
    assert np.asarray(sols.ok).mean() > 0.99
    configs, counts = jaxmb.unique_solutions(sols, atol=1e-6, angles=[2, 5, 8])
    assert len(counts) == 2
    wrap = lambda d: np.where(np.arange(9) % 3 == 2, (d + np.pi) % (2 * np.pi) - np.pi, d)  # noqa: E731
    for mode in ("open", "crossed"):
        exact = four_bar_closed_form(theta, *lengths, mode=mode)
        assert min(np.max(np.abs(wrap(c - exact))) for c in configs) < 1e-10, mode


# ------------------------------------------------------------------------ LOCAL_MINIMUM


def test_a_mechanism_that_cannot_close_stops_at_a_local_minimum_early():
    m = jaxmb.models.four_bar()
    params = dict(m.params, ground=10.0)  # 1 + 3 + 2.5 < 10: the links cannot reach
    q0s = _poor_guesses(m, 300, 4.0)
    for method in ("auto", "lm"):
        sols = jaxmb.solve_batch(m.constraints, q0s, 0.0, params, method=method)
        status = np.asarray(sols.status)
        assert (status == Status.LOCAL_MINIMUM).mean() > 0.95, np.bincount(status)
        assert not (status == Status.CONVERGED).any()
        if method == "lm":  # far fewer than the 100 it may take
            assert np.percentile(np.asarray(sols.steps), 90) <= 30
    one = jaxmb.solve(m.constraints, m.q0, 0.0, params, method="lm")
    assert int(one.status) == Status.LOCAL_MINIMUM and int(one.steps) <= 30
    assert "LOCAL_MINIMUM" in sols.summary() and "may not assemble" in sols.summary()
    # plain Newton has no such test: it runs to max_steps
    newton = jaxmb.solve(m.constraints, m.q0, 0.0, params, method="newton")
    assert int(newton.status) == Status.MAX_STEPS and int(newton.steps) == 50


def test_a_stationary_point_is_a_local_minimum_only_where_c_curves_upward():
    # |C|^2 has a vanishing gradient off the roots at each of these points; only the first
    # is a minimum of it. C_q is singular at all three.
    minimum = lambda q, t: jnp.stack([q[0] ** 2 + 1.0, q[1]])  # noqa: E731 (x = 0: no root)
    maximum = lambda q, t: jnp.stack([1.0 - q[0] ** 2, q[1]])  # noqa: E731 (roots x = +-1)
    saddle = lambda q, t: jnp.stack([q[0] ** 2 - q[1] ** 2 + 1.0])  # noqa: E731 (x, y = 0)
    guesses = np.array([[0.0, 0.3], [0.4, -0.2], [0.0, 0.0]])
    for method in ("auto", "lm"):
        at_min = jaxmb.solve_batch(minimum, guesses, method=method)
        assert (np.asarray(at_min.status) == Status.LOCAL_MINIMUM).all()
        np.testing.assert_allclose(np.asarray(at_min.q), 0.0, atol=1e-3)
        at_max = jaxmb.solve_batch(maximum, guesses, method=method)
        # x = 0 stays on the crest (the gradient has no x part there); x = 0.4 rolls to a root
        assert list(np.asarray(at_max.status)) == [Status.SINGULAR_JACOBIAN, Status.CONVERGED,
                                                   Status.SINGULAR_JACOBIAN]
        np.testing.assert_allclose(np.asarray(at_max.q[1]), [1.0, 0.0], atol=1e-12)
        at_saddle = jaxmb.solve_batch(saddle, guesses, method=method)
        status = np.asarray(at_saddle.status)
        assert status[2] == Status.SINGULAR_JACOBIAN and (status[:2] == Status.CONVERGED).all()
    # more equations than coordinates: a maximum where C_q has full column rank is neither a
    # minimum nor singular, and the method goes on to its step limit
    over = lambda q, t: jnp.stack([q[0], 1.0 - q[0] ** 2])  # noqa: E731
    stuck = jaxmb.solve(over, jnp.zeros(1), method="lm", max_steps=20)
    assert int(stuck.status) == Status.MAX_STEPS and int(stuck.steps) == 20
    # ten coordinates: the Hessian's test by LAPACK's Cholesky factorisation
    def tall(top):
        return lambda q, t: jnp.concatenate([top(q[0])[None], q[1:]])
    ten = np.zeros((2, 10))
    ten[1, 0] = 0.4
    assert list(np.asarray(jaxmb.solve_batch(tall(lambda x: 1.0 - x**2), ten).status)) == [
        Status.SINGULAR_JACOBIAN, Status.CONVERGED]
    assert (np.asarray(jaxmb.solve_batch(tall(lambda x: x**2 + 1.0), ten).status)
            == Status.LOCAL_MINIMUM).all()
    # the same answer from one guess, eagerly and under jit and vmap
    one = jaxmb.solve(maximum, jnp.array([0.0, 0.3]))
    jitted = jax.jit(lambda q: jaxmb.solve(maximum, q).status)(jnp.array([0.0, 0.3]))
    mapped = jax.vmap(lambda q: jaxmb.solve(maximum, q).status)(jnp.asarray(guesses))
    assert int(one.status) == int(jitted) == Status.SINGULAR_JACOBIAN
    assert list(np.asarray(mapped)) == list(np.asarray(at_max.status))


# -------------------------------------------------------- what every method keeps doing


@pytest.mark.parametrize("method", ["auto", "lm"])
def test_bad_guesses_fail_alone_and_chunks_do_not_change_results(method):
    m = jaxmb.models.four_bar()
    q0s = _poor_guesses(m, 700, 4.0, seed=1)
    q0s[5] = np.nan
    q0s[6] = [1e30] + [0.0] * 8  # far away: whatever becomes of it, alone
    ref = jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params, method=method)
    assert int(ref.status[5]) == Status.NONFINITE
    other = jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params, method=method, chunk_size=64)
    np.testing.assert_array_equal(np.asarray(other.status), np.asarray(ref.status))
    np.testing.assert_array_equal(np.asarray(other.steps), np.asarray(ref.steps))
    ok = np.asarray(ref.ok)
    np.testing.assert_allclose(np.asarray(other.q)[ok], np.asarray(ref.q)[ok], atol=1e-10)
    # each good guess as its own single solve ends the same way
    for i in (0, 1, 2, 3):
        one = jaxmb.solve(m.constraints, q0s[i], 0.0, m.params, method=method)
        assert int(one.status) == int(ref.status[i])
        assert int(one.steps) == int(ref.steps[i])
        if int(one.status) == Status.CONVERGED:
            np.testing.assert_allclose(np.asarray(one.q), np.asarray(ref.q[i]), atol=1e-10)


def test_max_iter_defaults_and_limits():
    m = jaxmb.models.andrews_squeezer()
    q0s = _poor_guesses(m, 200, np.pi)
    newton = jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params, method="newton")
    assert int(np.max(newton.steps)) == 50
    auto = jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params)
    assert int(np.max(auto.steps)) <= 100
    short = jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params, method="lm", max_steps=5)
    assert int(np.max(short.steps)) <= 5
    assert (np.asarray(short.status) == Status.MAX_STEPS).any()
    with pytest.raises(ValueError, match="method must be one of"):
        jaxmb.solve(m.constraints, m.q0, 0.0, m.params, method="dogleg")


def test_float32_levenberg_marquardt_converges_to_float32_accuracy():
    m = jaxmb.models.four_bar()
    q0s = _poor_guesses(m, 300, 4.0).astype(np.float32)
    sols = jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params, method="lm")
    assert sols.q.dtype == jnp.float32
    ok = np.asarray(sols.ok)
    assert ok.mean() > 0.95
    assert (_residual(m, np.asarray(sols.q, np.float64)[ok]) < 1e-4).all()


@pytest.mark.parametrize("method", ["auto", "lm"])
def test_methods_under_jit_vmap_and_grad(method):
    m = jaxmb.models.seed_task4()
    guess = jnp.array([-0.3, 1.5])  # C_q is nearly singular at r = 0: Newton is thrown far

    def rocker(c):
        return jaxmb.solve(m.constraints, guess, 0.0, {"c": c, "h": 4.0}, method=method).q

    q = jax.jit(rocker)(3.0)
    np.testing.assert_allclose(np.abs(np.asarray(q[0])), 5.0, atol=1e-12)
    np.testing.assert_allclose(jax.vmap(rocker)(jnp.array([3.0, 3.0]))[:, 0], q[0], atol=1e-12)
    g = jax.grad(lambda c: rocker(c)[0])(3.0)  # r = +-sqrt(c^2 + h^2): dr/dc = c / r
    np.testing.assert_allclose(float(g), 3.0 / float(q[0]), rtol=1e-10)
    h = 1e-6
    fd = (float(rocker(3.0 + h)[0]) - float(rocker(3.0 - h)[0])) / (2 * h)
    np.testing.assert_allclose(float(g), fd, rtol=1e-7)
    # a traced batch runs every phase in one program, with the same results as the host's
    q0s = _poor_guesses(jaxmb.models.four_bar(), 64, 4.0, seed=2)
    fb = jaxmb.models.four_bar()
    host = jaxmb.solve_batch(fb.constraints, q0s, 0.0, fb.params, method=method)
    traced = jax.jit(lambda q: jaxmb.solve_batch(fb.constraints, q, 0.0, fb.params,
                                                 method=method))(q0s)
    np.testing.assert_array_equal(np.asarray(traced.status), np.asarray(host.status))
    ok = np.asarray(host.ok)
    np.testing.assert_allclose(np.asarray(traced.q)[ok], np.asarray(host.q)[ok], atol=1e-10)
