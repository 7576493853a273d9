"""The implicit generalized-alpha method of simulate: on a stiff spring-damper against its closed
form and against the explicit method's step count, its order, under vmap, simulate_batch and
grad, and the ready model it is for (the stiff flyball governor)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmb
from jaxmb import DynamicsStatus, models
from jaxmb.mechanisms import Mechanism, param, planar, spatial

GA = "generalized-alpha"
# the stiff spring-damper of the flyball governor (IFToMM A05) on a 5 kg block, driven by a
# slow force: eigenvalues -20.05 and -7980 1/s, the second of which holds an explicit method
# to steps of about 4e-4 s while the motion follows the force's 1 Hz
STIFF = {"m": 5.0, "k": 8e5, "c": 4e4, "F": 1e4}
W = 2 * np.pi


def _stiff_block():
    mech = Mechanism("planar")
    block = mech.add_body("block", x=0.02, mass=param("m"))
    mech.add(planar.translational(mech.ground, block, axis_i=(1, 0)),
             planar.spring_damper(mech.ground, block, (-1.0, 0.0), (0.0, 0.0),
                                  stiffness=param("k"), damping=param("c"), length=1.0),
             planar.force(block, lambda t, p: jnp.stack([p["F"] * jnp.sin(W * t), 0.0 * t])))
    return mech.to_model(STIFF, q0=[0.02, 0.0, 0.0])


def _stiff_block_exact(t, x0=0.02):
    """m x'' + c x' + k x = F sin(w t), x(0) = x0, x'(0) = 0, in closed form."""
    m, k, c, F = STIFF["m"], STIFF["k"], STIFF["c"], STIFF["F"]
    X = F / (k - m * W * W + 1j * c * W)  # x_p = Im(X exp(i w t))
    A, B = X.real, X.imag  # x_p = A sin(w t) + B cos(w t)
    r1, r2 = np.roots([m, c, k])
    # c1 + c2 = x0 - B, r1 c1 + r2 c2 = -A w
    c1, c2 = np.linalg.solve([[1.0, 1.0], [r1, r2]], [x0 - B, -A * W])
    return A * np.sin(W * t) + B * np.cos(W * t) + c1 * np.exp(r1 * t) + c2 * np.exp(r2 * t)


def test_a_stiff_spring_damper_takes_ten_times_fewer_steps_than_dopri5():
    model = _stiff_block()
    times = np.linspace(0.0, 1.0, 21)
    tol = dict(rtol=1e-6, atol=1e-6)
    ga = jaxmb.simulate(model.dynamics, model.q0, np.zeros(3), times, model.params,
                        method=GA, **tol)
    rk = jaxmb.simulate(model.dynamics, model.q0, np.zeros(3), times, model.params, **tol)
    assert np.asarray(ga.ok).all() and np.asarray(rk.ok).all()
    assert 10 * int(ga.steps) <= int(rk.steps), (int(ga.steps), int(rk.steps))
    exact = _stiff_block_exact(times)
    np.testing.assert_allclose(np.asarray(rk.q[:, 0]), exact, atol=1e-8)
    # within 1e-5 m everywhere (the motion is 2e-2 m; a second-order method at rtol 1e-6)
    np.testing.assert_allclose(np.asarray(ga.q[:, 0]), exact, atol=1e-5)
    # the outputs are on the constraints, positions and velocities
    assert float(np.max(ga.drift)) < 1e-14 and float(np.max(ga.drift_velocity)) < 1e-12
    # the outputs' accelerations are the equations of motion's at the output state
    x, v = np.asarray(ga.q[:, 0]), np.asarray(ga.q_dot[:, 0])
    m, k, c, F = STIFF["m"], STIFF["k"], STIFF["c"], STIFF["F"]
    np.testing.assert_allclose(np.asarray(ga.q_ddot[:, 0]),
                               (F * np.sin(W * times) - k * x - c * v) / m, rtol=1e-9,
                               atol=1e-6)


def test_generalized_alpha_is_second_order_with_variable_steps():
    """A pendulum (1 m, released 1.2 rad from the bottom) against a tight dopri5 run: 100
    times tighter tolerances take about 100^(1/3) = 4.6 times more steps and give about
    100^(2/3) = 22 times smaller errors (first order would give 4.6)."""
    m = models.pendulum(angle=1.2)
    times = np.linspace(0.0, 2.0, 6)  # (six outputs, as the next test: one compile for both)
    ref = jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, times, m.params, rtol=1e-12, atol=1e-12)
    errors, steps = [], []
    for tol in (1e-5, 1e-7):
        sim = jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, times, m.params, method=GA,
                             rtol=tol, atol=tol)
        assert np.asarray(sim.ok).all()
        errors.append(float(np.max(np.abs(np.asarray(sim.q - ref.q)))))
        steps.append(int(sim.steps))
    assert 3.0 < steps[1] / steps[0] < 7.0, steps
    assert errors[0] / errors[1] > 12.0, errors
    assert errors[1] < 2e-4  # (1.05e-4: a second-order method at rtol 1e-7 over 2 s)


def test_generalized_alpha_in_simulate_batch_and_under_grad():
    m = models.pendulum(angle=1.0)
    times = np.linspace(0.0, 1.0, 6)
    method = jaxmb.GeneralizedAlpha()  # the method "generalized-alpha" names

    def run(L):
        return jaxmb.simulate(m.dynamics, m.q0 * jnp.array([L, L, 1.0]), m.q_dot0, times,
                              dict(m.params, L=L), method=method, rtol=1e-7, atol=1e-7)

    # simulate_batch is a vmap of simulate: each lane its own steps, a NaN lane fails alone
    lengths = np.array([0.8, np.nan, 1.5])
    rows = {k: np.full(3, v) for k, v in m.params.items()} | {"L": lengths}
    q0s = np.stack([m.q0 * np.array([L, L, 1.0]) for L in lengths])
    batch = jaxmb.simulate_batch(m.dynamics, q0s, np.zeros_like(q0s), times, rows,
                                 batch_params=True, method=method, rtol=1e-7, atol=1e-7)
    status = np.asarray(batch.status)
    assert status[1, 0] == DynamicsStatus.NONFINITE and (np.delete(status, 1, 0) == 0).all()
    # a lane and the same trajectory alone agree to the method's accuracy (about 1e-5 here),
    # not to rounding as dopri5's do: rounding differs between the two programs, and the
    # error estimate, a difference of the acceleration variable a, is noisy enough that some
    # accept-or-reject decisions flip, so the step sequences differ a little
    for k in (0, 2):
        one = run(lengths[k])
        np.testing.assert_allclose(np.asarray(batch.q[k]), np.asarray(one.q), atol=2e-5)
        assert abs(int(batch.steps[k]) - int(one.steps)) <= 0.1 * int(one.steps)

    def final_angle(L):
        return run(L).q[-1, 2]

    # the derivative of the discrete solution (its steps held fixed) is the motion's to the
    # method's accuracy (2e-4 here): against central differences of tight dopri5 runs (those of
    # the method's own runs are noisy, as their steps change with L: 0.2856 to 0.2864 for
    # h = 2e-2 to 5e-3, around a derivative of 0.28590)
    def tight(L):
        return jaxmb.simulate(m.dynamics, m.q0 * jnp.array([L, L, 1.0]), m.q_dot0, times,
                              dict(m.params, L=L), rtol=1e-12, atol=1e-12).q[-1, 2]

    g = float(jax.grad(final_angle)(1.0))
    h = 1e-4
    fd = (tight(1.0 + h) - tight(1.0 - h)) / (2 * h)
    np.testing.assert_allclose(g, float(fd), rtol=1e-3)


def test_methods_are_named_or_given_and_bad_ones_are_refused():
    m = models.pendulum()
    with pytest.raises(ValueError, match="'dopri5', 'generalized-alpha'"):
        jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, [0.0, 1.0], m.params, method="rk4")
    with pytest.raises(ValueError, match="unknown method"):
        jaxmb.simulate_batch(m.dynamics, m.q0[None], m.q_dot0[None], [0.0, 1.0], m.params,
                             method="implicit")
    with pytest.raises(ValueError, match="rho_inf"):
        jaxmb.GeneralizedAlpha(rho_inf=1.5)
    with pytest.raises(ValueError, match="max_iterations"):
        jaxmb.GeneralizedAlpha(max_iterations=0)
    with pytest.raises(ValueError, match="independent constraints"):
        jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, [0.0, 1.0], m.params, method=GA,
                       redundant=True)
    with pytest.raises(ValueError, match="independent constraints"):  # an empty batch too
        jaxmb.simulate_batch(m.dynamics, np.zeros((0, 3)), np.zeros((0, 3)), [0.0, 1.0],
                             m.params, method=GA, redundant=True)
    with pytest.raises(ValueError, match="rho_inf"):
        jaxmb.GeneralizedAlpha(rho_inf=True)
    am, af, gamma, beta = jaxmb.GeneralizedAlpha(rho_inf=1.0).coefficients
    assert (am, af, gamma, beta) == (0.5, 0.5, 0.5, 0.25)  # the trapezoidal rule
    assert jaxmb.Dopri5() == jaxmb.Dopri5() and hash(jaxmb.GeneralizedAlpha(0.8)) == hash(
        jaxmb.GeneralizedAlpha(0.8))


def test_flyball_governor_is_the_benchmark_geometry():
    """IFToMM A05: arms 30 degrees below the horizontal with the springs at their rest length,
    the whole turning at 2 pi rad/s, four degrees of freedom, 13.9 kg in all."""
    model = models.flyball_governor()
    mech, q0, v0, p = model.mechanism, model.q0, model.q_dot0, model.params
    cons = model.constraints
    assert np.max(np.abs(np.asarray(cons(q0, 0.0, p)))) < 1e-15
    assert np.max(np.abs(np.asarray(cons.C_dot(q0, v0, 0.0, p)))) < 1e-14
    dof = jaxmb.degrees_of_freedom(cons, q0, 0.0, p)
    assert (int(dof.dof), int(dof.redundant)) == (4, 0)
    names = model.coordinate_names
    assert q0[names.index("z_slider")] == 0.5
    M = np.asarray(model.dynamics.M(jnp.asarray(q0), p))
    mass = sum(M[names.index(f"x_{b}"), names.index(f"x_{b}")]
               for b in ("shaft", "slider", "arm1", "arm2"))
    np.testing.assert_allclose(mass, 0.3 + 3.0 + 2 * 5.3, rtol=1e-12)
    body = {b.name: b for b in mech.bodies}

    def at(name, s):
        b = body[name]
        return np.asarray(spatial.point(q0[b.offset:b.offset + 7], np.asarray(s)))

    d = 5.0 * 0.5 / 5.3  # the arm's centre of mass from its middle
    for k, side in ((1, 1.0), (2, -1.0)):
        hinge, tip = at(f"arm{k}", (0, 0, -0.5 - d)), at(f"arm{k}", (0, 0, 0.5 - d))
        np.testing.assert_allclose(hinge, [side * 0.05, 0.0, 1.0], atol=1e-15)
        u = tip - hinge
        np.testing.assert_allclose(u, [side * np.cos(np.pi / 6), 0, -0.5], atol=1e-15)
        spring = at(f"arm{k}", (0, 0, -d)) - at("slider", (side * 0.05, 0, 0))
        np.testing.assert_allclose(np.linalg.norm(spring), 0.5, rtol=1e-14)
        # a rigid turn at 2 pi rad/s about z: the tip's velocity is omega x r
        b = body[f"arm{k}"]
        qb, vb = q0[b.offset:b.offset + 7], v0[b.offset:b.offset + 7]
        tip_velocity = jax.jvp(lambda x: spatial.point(x, jnp.array([0.0, 0.0, 0.5 - d])),
                               (jnp.asarray(qb),), (jnp.asarray(vb),))[1]
        np.testing.assert_allclose(np.asarray(tip_velocity),
                                   np.cross([0, 0, 2 * np.pi], tip), atol=1e-14)
