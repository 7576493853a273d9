"""Velocities, accelerations and kinematic analysis over time, against closed forms.

References are independent of the constraint machinery: the slider-crank's exact positions
written in jnp and differentiated in time with ``jax.jvp`` (no constraint equations involved),
the four-bar's closed form of ``jaxmb.models.four_bar_closed_form`` differentiated by central
differences, and closed-form lock angles.

Several tests share one time grid per model so that the compiled analysis is reused.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmb
from jaxmb import models

TOL = 1e-9  # float64 positions, velocities and accelerations against closed forms

CRANK, ROD, OMEGA = 0.2, 0.5, 2.0
TURN = 2 * np.pi / OMEGA
N_TURN = 181
TIMES_TURN = np.linspace(0.0, TURN, N_TURN)


def slider_crank_exact(t, crank=CRANK, rod=ROD, omega=OMEGA):
    """q(t) of models.slider_crank in jnp (slider on the +x side), for jax.jvp in t."""
    th = omega * t
    ax, ay = crank * jnp.cos(th), crank * jnp.sin(th)
    x3 = ax + jnp.sqrt(rod**2 - ay**2)
    th2 = jnp.arctan2(-ay, x3 - ax)
    zero = jnp.zeros_like(t)
    return jnp.stack([ax / 2, ay / 2, th, (ax + x3) / 2, ay / 2, th2, x3, zero, zero], -1)


def exact_rates(f, times):
    """Position, velocity and acceleration of a closed form f(t) by nested jvp in t."""
    def vel(t):
        return jax.jvp(f, (t,), (jnp.ones_like(t),))

    def acc(t):
        (q, v), (_, a) = jax.jvp(vel, (t,), (jnp.ones_like(t),))
        return q, v, a

    return [np.asarray(x) for x in jax.vmap(acc)(jnp.asarray(times))]


@pytest.fixture(scope="module")
def slider_crank_turn():
    m = models.slider_crank(CRANK, ROD, OMEGA)
    return m, jaxmb.kinematic_analysis(m.constraints, m.q0, TIMES_TURN, m.params)


def test_slider_crank_full_turn_matches_closed_form(slider_crank_turn):
    _, res = slider_crank_turn
    q, v, a = exact_rates(slider_crank_exact, TIMES_TURN)
    assert res.q.shape == res.q_dot.shape == res.q_ddot.shape == (N_TURN, 9)
    assert np.all(np.asarray(res.status) == jaxmb.Status.CONVERGED)
    assert int(res.lock_index) == -1 and np.isnan(float(res.lock_time))
    assert not np.any(np.asarray(res.locked))
    np.testing.assert_allclose(res.q, q, rtol=0, atol=TOL)
    np.testing.assert_allclose(res.q_dot, v, rtol=0, atol=TOL)
    np.testing.assert_allclose(res.q_ddot, a, rtol=0, atol=TOL)
    # warm starts with the quadratic predictor: a couple of Newton iterations per time
    assert int(np.max(res.steps[1:])) <= 3
    assert "181 of 181 position solves converged" in res.summary()


def test_options_are_those_of_solve_and_newton_gives_the_same_sweep(slider_crank_turn):
    """The default method is "auto", as solve's: each time starts from the last solution, so
    where Newton converges it takes Newton's steps; any linear_solver gives the same motion."""
    m, res = slider_crank_turn
    newton = jaxmb.kinematic_analysis(m.constraints, m.q0, TIMES_TURN, m.params, method="newton",
                                      linear_solver="lu")
    np.testing.assert_array_equal(np.asarray(newton.steps), np.asarray(res.steps))
    np.testing.assert_allclose(np.asarray(newton.q), np.asarray(res.q), rtol=0, atol=1e-13)
    np.testing.assert_array_equal(np.asarray(newton.t), TIMES_TURN)
    with pytest.raises(AttributeError, match="KinematicAnalysis.times was renamed: use t"):
        res.times  # noqa: B018
    with pytest.raises(TypeError, match="use max_steps="):
        jaxmb.kinematic_analysis(m.constraints, m.q0, TIMES_TURN, m.params, max_iter=3)
    with pytest.raises(ValueError, match="linear_solver must be one of"):
        jaxmb.kinematic_analysis(m.constraints, m.q0, TIMES_TURN, m.params, linear_solver="qr")


def test_slider_velocity_closed_form_formula(slider_crank_turn):
    """x3_dot against the textbook formula, not only against autodiff of the closed form."""
    _, res = slider_crank_turn
    th = OMEGA * TIMES_TURN
    s = np.sqrt(ROD**2 - (CRANK * np.sin(th)) ** 2)
    x3_dot = -CRANK * OMEGA * np.sin(th) * (1 + CRANK * np.cos(th) / s)
    np.testing.assert_allclose(res.q_dot[:, 6], x3_dot, rtol=0, atol=TOL)


def test_velocities_and_accelerations_at_one_configuration(slider_crank_turn):
    m, res = slider_crank_turn
    k = 37
    t = TIMES_TURN[k]
    v = jaxmb.velocities(m.constraints, res.q[k], t, m.params)
    a = jaxmb.accelerations(m.constraints, res.q[k], v, t, m.params)
    np.testing.assert_allclose(v, res.q_dot[k], rtol=0, atol=1e-13)
    np.testing.assert_allclose(a, res.q_ddot[k], rtol=0, atol=1e-12)
    # they satisfy the velocity and acceleration equations
    cons = m.constraints
    np.testing.assert_allclose(cons.C_dot(res.q[k], v, t, m.params), 0, atol=1e-13)
    np.testing.assert_allclose(cons.C_ddot(res.q[k], v, a, t, m.params), 0, atol=1e-12)


def test_rates_match_finite_differences_of_analysed_positions():
    m = models.four_bar()
    h = 1e-3
    times = np.arange(0.0, 2.0 + h / 2, h)
    res = jaxmb.kinematic_analysis(m.constraints, m.q0, times, m.params)
    q = np.asarray(res.q)
    fd_v = (q[2:] - q[:-2]) / (2 * h)
    fd_a = (q[2:] - 2 * q[1:-1] + q[:-2]) / h**2
    # central differences are O(h^2) accurate: h^2 / 6 |q'''| and h^2 / 12 |q''''|
    np.testing.assert_allclose(res.q_dot[1:-1], fd_v, rtol=0, atol=2e-6)
    np.testing.assert_allclose(res.q_ddot[1:-1], fd_a, rtol=0, atol=2e-5)


FOUR_BAR = dict(crank=1.0, coupler=3.0, rocker=2.5, ground=3.0)


def test_four_bar_both_modes_by_vmap_over_initial_configurations():
    """vmap over q0: each trajectory stays on its assembly mode for a full crank turn."""
    m = models.four_bar(**FOUR_BAR)
    q0s = np.stack([models.four_bar_closed_form(np.pi / 3, mode=mode, **FOUR_BAR)
                    for mode in ("open", "crossed")])
    times = np.linspace(0.0, 2 * np.pi, 121)  # omega = 1: one turn
    run = jax.vmap(lambda q0: jaxmb.kinematic_analysis(m.constraints, q0, times, m.params))
    res = run(jnp.asarray(q0s))
    assert res.q.shape == (2, 121, 9) and res.lock_index.shape == (2,)
    assert np.all(np.asarray(res.lock_index) == -1)
    theta = np.pi / 3 + times
    h = 1e-6
    for lane, mode in enumerate(("open", "crossed")):
        ref = models.four_bar_closed_form(theta, mode=mode, **FOUR_BAR)
        q = np.asarray(res.q[lane])
        dq = q - ref
        dq[:, 2::3] = (dq[:, 2::3] + np.pi) % (2 * np.pi) - np.pi  # angles modulo 2 pi
        assert np.max(np.abs(dq)) < TOL, mode
        fd = (models.four_bar_closed_form(theta + h, mode=mode, **FOUR_BAR)
              - models.four_bar_closed_form(theta - h, mode=mode, **FOUR_BAR)) / (2 * h)
        fd[:, 2::3] = (fd[:, 2::3] * 2 * h + np.pi) % (2 * np.pi) / (2 * h) - np.pi / (2 * h)
        np.testing.assert_allclose(res.q_dot[lane], fd, rtol=0, atol=1e-8)
    assert "2 trajectories of 121 times" in res.summary()
    assert "No trajectory locks" in res.summary()


def test_redundant_constraints_solved_by_least_squares():
    m = models.four_bar(redundant=True)
    times = np.linspace(0.0, 1.0, 101)
    res = jaxmb.kinematic_analysis(m.constraints, m.q0, times, m.params)
    ref = models.four_bar(redundant=False)
    res_ref = jaxmb.kinematic_analysis(ref.constraints, ref.q0, times, ref.params)
    assert np.all(np.asarray(res.status) == jaxmb.Status.CONVERGED)
    for a, b in ((res.q, res_ref.q), (res.q_dot, res_ref.q_dot), (res.q_ddot, res_ref.q_ddot)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-11)
    assert np.all(np.asarray(res.rcond) > 1e-3)


# --------------------------------------------------------------------------------------------
# locks


def test_slider_crank_with_short_rod_locks_at_the_closed_form_angle():
    crank, rod = 0.5, 0.3
    m = models.slider_crank()
    params = dict(m.params, crank=crank, rod=rod)
    q0 = models.slider_crank_closed_form(0.0, crank, rod)
    t_lock = np.arcsin(rod / crank) / OMEGA  # the rod stands vertical: crank sin = rod
    times = np.linspace(0.0, 1.0, 201)
    res = jaxmb.kinematic_analysis(m.constraints, q0, times, params)
    first = int(np.searchsorted(times, t_lock))  # first sample at or after the lock
    assert int(res.lock_index) == first
    assert float(res.lock_time) == times[first]
    assert times[first - 1] < t_lock <= times[first]
    status = np.asarray(res.status)
    assert np.all(status[:first] == jaxmb.Status.CONVERGED)
    assert status[first] != jaxmb.Status.CONVERGED
    assert np.all(np.isnan(res.q[first])) and np.all(np.isnan(res.q_dot[first]))
    # before the lock, the positions are right
    ref = models.slider_crank_closed_form(OMEGA * times[:first], crank, rod)
    np.testing.assert_allclose(res.q[:first], ref, atol=1e-9)
    text = res.summary()
    assert "LOCK at t = " in text and f"time index {first}" in text


def test_non_grashof_four_bar_locks_at_the_closed_form_angle():
    a, b, c, d = 2.0, 2.0, 2.0, 3.5  # s + l = 5.5 > p + q = 4: the crank cannot turn fully
    theta0 = np.pi / 3
    # the crank stops where coupler and rocker stretch into a line: |A - O4| = b + c
    theta_lock = np.arccos((a**2 + d**2 - (b + c) ** 2) / (2 * a * d))
    m = models.four_bar(crank=a, coupler=b, rocker=c, ground=d, theta0=theta0)
    times = np.linspace(0.0, 1.0, 101)  # omega = 1
    t_lock = theta_lock - theta0
    res = jaxmb.kinematic_analysis(m.constraints, m.q0, times, m.params)
    first = int(np.searchsorted(times, t_lock))
    assert int(res.lock_index) == first, (t_lock, float(res.lock_time))
    assert np.all((np.asarray(res.status) == jaxmb.Status.CONVERGED)[:first])


def test_lock_at_a_sample_exactly_on_the_toggle():
    """A time exactly at the lock: the solve may converge there, but C_q is singular."""
    crank, rod = 0.5, 0.3
    m = models.slider_crank()
    params = dict(m.params, crank=crank, rod=rod)
    t_lock = np.arcsin(rod / crank) / OMEGA
    times = np.linspace(0.0, t_lock, 201)  # 201 samples, as above: the compiled sweep is reused
    q0 = models.slider_crank_closed_form(0.0, crank, rod)
    res = jaxmb.kinematic_analysis(m.constraints, q0, times, params)
    assert int(res.lock_index) == 200
    assert np.all(np.asarray(res.locked[:200]) == 0)


def test_converged_but_singular_configuration_is_reported():
    def fn(q, t):  # q^3 = t: at t = 0 the root q = 0 has C_q = 0
        return q**3 - t

    times = np.array([0.0, 0.5, 1.0])
    res = jaxmb.kinematic_analysis(fn, np.array([0.0]), times)
    assert int(res.status[0]) == jaxmb.Status.CONVERGED
    assert float(res.rcond[0]) == 0.0 and bool(res.locked[0])
    assert int(res.lock_index) == 0 and float(res.lock_time) == 0.0
    assert np.isnan(float(res.q_dot[0, 0])) and float(res.q[0, 0]) == 0.0
    assert "numerically singular" in res.summary()


# --------------------------------------------------------------------------------------------
# transformations


def _x3(rod, times=TIMES_TURN, predictor="quadratic"):
    m = models.slider_crank()
    return jaxmb.kinematic_analysis(m.constraints, m.q0, times, dict(m.params, rod=rod),
                                    predictor=predictor)


def test_inside_jit_matches_eager(slider_crank_turn):
    m, res = slider_crank_turn
    jitted = jax.jit(lambda p: jaxmb.kinematic_analysis(m.constraints, m.q0, TIMES_TURN, p))
    res_jit = jitted(m.params)
    np.testing.assert_allclose(res_jit.q, res.q, rtol=0, atol=1e-14)
    np.testing.assert_allclose(res_jit.q_ddot, res.q_ddot, rtol=0, atol=1e-13)


def test_vmap_over_parameter_sets():
    rods = jnp.array([0.4, 0.5, 0.7])
    res = jax.vmap(_x3)(rods)
    assert res.q.shape == (3, N_TURN, 9) and res.status.shape == (3, N_TURN)
    for i, rod in enumerate(np.asarray(rods)):
        q, v, a = exact_rates(lambda t, r=rod: slider_crank_exact(t, rod=r), TIMES_TURN)
        np.testing.assert_allclose(res.q[i], q, atol=TOL)
        np.testing.assert_allclose(res.q_ddot[i], a, atol=TOL)


def test_gradient_with_respect_to_a_link_length():
    rod = 0.5
    th = OMEGA * TIMES_TURN
    exact = rod / np.sqrt(rod**2 - (CRANK * np.sin(th)) ** 2)  # d x3 / d rod
    jac = jax.jacfwd(lambda r: _x3(r).q[:, 6])(rod)
    np.testing.assert_allclose(jac, exact, rtol=1e-10)
    eps = 1e-6
    fd = (np.asarray(_x3(rod + eps).q[:, 6]) - np.asarray(_x3(rod - eps).q[:, 6])) / (2 * eps)
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-8)
    # reverse mode, through the velocities too
    def loss(r):
        res = _x3(r)
        return jnp.sum(res.q[:, 6] ** 2) + jnp.sum(res.q_dot[:, 6] ** 2)

    g = jax.grad(loss)(rod)
    fd_g = (loss(rod + eps) - loss(rod - eps)) / (2 * eps)
    np.testing.assert_allclose(g, fd_g, rtol=1e-6)


def test_gradient_stays_finite_when_the_trajectory_locks():
    m = models.slider_crank()
    q0 = models.slider_crank_closed_form(0.0, 0.5, 0.3)

    def loss(rod):  # the grid and params layout of _x3: the compiled derivatives are reused
        res = jaxmb.kinematic_analysis(m.constraints, q0, TIMES_TURN,
                                       dict(m.params, crank=0.5, rod=rod))
        return jnp.sum(jnp.where(res.ok[:, None], res.q_dot, 0.0) ** 2)

    g = jax.grad(loss)(0.3)
    assert np.isfinite(float(g))
    eps = 1e-7
    np.testing.assert_allclose(g, (loss(0.3 + eps) - loss(0.3 - eps)) / (2 * eps), rtol=1e-5)


def test_plain_warm_start_gives_the_same_trajectory(slider_crank_turn):
    _, res = slider_crank_turn
    plain = _x3(ROD, TIMES_TURN, "none")
    np.testing.assert_allclose(plain.q, res.q, rtol=0, atol=1e-13)
    np.testing.assert_allclose(plain.q_ddot, res.q_ddot, rtol=0, atol=1e-12)
    # the extrapolated guesses save Newton iterations
    assert int(np.sum(res.steps)) < int(np.sum(plain.steps))


def test_float32_follows_the_input_dtype():
    m = models.slider_crank()
    times = np.linspace(0.0, 1.0, 11)
    res = jaxmb.kinematic_analysis(m.constraints, m.q0.astype(np.float32), times, m.params)
    assert res.q.dtype == res.q_dot.dtype == res.t.dtype == jnp.float32
    assert np.all(np.asarray(res.status) == jaxmb.Status.CONVERGED) and int(res.lock_index) == -1
    ref = models.slider_crank_closed_form(OMEGA * times, CRANK, ROD)
    np.testing.assert_allclose(res.q, ref, atol=1e-5)


def test_time_independent_system_and_single_time():
    m = models.seed_task4()
    res = jaxmb.kinematic_analysis(m.constraints, m.q0, np.array([0.0]), m.params)
    np.testing.assert_allclose(res.q[0], [5.0, np.arctan(4 / 3)], atol=1e-12)
    np.testing.assert_allclose(res.q_dot[0], 0.0, atol=1e-15)


# --------------------------------------------------------------------------------------------
# errors


@pytest.mark.parametrize("kwargs, match", [
    (dict(times=np.zeros((2, 3))), "times must be a 1-D array"),
    (dict(times=np.zeros(0)), "times must be a 1-D array"),
    (dict(q0=np.zeros((2, 9))), r"q0 must be a 1-D array of shape \(n,\)"),
    (dict(predictor="cubic"), "predictor must be one of"),
    (dict(max_steps=-1), "max_steps"),
    (dict(singular_tol=-1.0), "singular_tol"),
])
def test_bad_arguments_raise(kwargs, match):
    m = models.slider_crank()
    args = dict(q0=m.q0, times=np.linspace(0, 1, 3))
    args.update(kwargs)
    q0, times = args.pop("q0"), args.pop("times")
    with pytest.raises(ValueError, match=match):
        jaxmb.kinematic_analysis(m.constraints, q0, times, m.params, **args)


def test_rates_are_nan_where_c_q_is_singular_eagerly_and_under_jit():
    """Task 4 at r = 0: C_q's first row is zero, so the rates are unbounded there."""
    m = models.seed_task4()
    at_lock, regular = jnp.array([0.0, 0.5]), jnp.array([5.0, np.arctan2(4.0, 3.0)])
    for fn in (lambda q: jaxmb.velocities(m.constraints, q, 0.0, m.params),
               jax.jit(lambda q: jaxmb.velocities(m.constraints, q, 0.0, m.params)),
               lambda q: jaxmb.accelerations(m.constraints, q, jnp.ones(2), 0.0, m.params)):
        assert np.isnan(np.asarray(fn(at_lock))).all()
        assert np.isfinite(np.asarray(fn(regular))).all()
    rates = jax.vmap(lambda q: jaxmb.velocities(m.constraints, q, 0.0, m.params))(
        jnp.stack([at_lock, regular]))
    assert np.isnan(np.asarray(rates[0])).all() and np.isfinite(np.asarray(rates[1])).all()
    # the threshold is the caller's: above any reciprocal condition number (at most 1),
    # every configuration counts as singular
    assert np.isnan(np.asarray(jaxmb.velocities(m.constraints, regular, 0.0, m.params,
                                                singular_tol=2.0))).all()
    with pytest.raises(ValueError, match="singular_tol"):
        jaxmb.velocities(m.constraints, regular, 0.0, m.params, singular_tol=-1.0)


def test_velocities_argument_errors():
    m = models.slider_crank()
    with pytest.raises(ValueError, match=r"q must be a 1-D array of shape \(n,\)"):
        jaxmb.velocities(m.constraints, np.zeros((1, 9)), 0.0, m.params)
    with pytest.raises(ValueError, match="q_dot must have the shape of q"):
        jaxmb.accelerations(m.constraints, m.q0, np.zeros(8), 0.0, m.params)
    with pytest.raises(ValueError, match="t must be a scalar"):
        jaxmb.velocities(m.constraints, m.q0, np.zeros(2), m.params)
