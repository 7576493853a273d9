"""Dynamics: the saddle-point accelerations, inverse dynamics, consistent states, simulation,
and mechanisms with mass, each against an independent reference (closed forms, conservation
laws, Newton-Euler balances of each body, a published benchmark, Lagrange's equations by
autodiff, finite differences)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import ellipk

import jaxmb
from jaxmb import DynamicsStatus, models, rotations
from jaxmb.mechanisms import Mechanism, param, planar, spatial

TIGHT = dict(rtol=1e-10, atol=1e-12)


# ------------------------------------------------------------------ the saddle-point system


def test_forward_accelerations_of_a_pendulum_and_its_reaction():
    m = models.pendulum(length=1.3, mass=2.0, angle=0.7)
    L, M, g = 1.3, 2.0, m.params["g"]
    q, q_dot = m.q0, np.array([0.9 * L * np.cos(0.7), 0.9 * L * np.sin(0.7), 0.9])  # 0.9 rad/s
    acc = jaxmb.forward_accelerations(m.dynamics, q, q_dot, 0.0, m.params)
    assert isinstance(acc, jaxmb.Accelerations) and bool(acc.ok)
    q_ddot, lam, status = acc
    assert int(status) == DynamicsStatus.OK and "1 of 1 states ok" in acc.summary()
    with pytest.raises(TypeError, match="no longer takes return_status=.*status"):
        jaxmb.forward_accelerations(m.dynamics, q, q_dot, 0.0, m.params, return_status=True)
    # theta'' = -g / L sin(angle); the rod's pull on the bob, m (g cos(angle) + L w^2), is the
    # constraint force -C_q^T lam on the bob's x, y
    np.testing.assert_allclose(float(q_ddot[2]), -g / L * np.sin(0.7), rtol=1e-12)
    pull = -(np.asarray(jaxmb.Constraints(m.constraints).C_q(q, 0.0, m.params)).T
             @ np.asarray(lam))[:2]
    towards_pivot = -np.array([np.sin(0.7), -np.cos(0.7)])
    np.testing.assert_allclose(pull, M * (g * np.cos(0.7) + L * 0.81) * towards_pivot,
                               rtol=1e-12)


def test_saddle_statuses_redundant_singular_nonfinite():
    m = models.pendulum()
    base = m.dynamics

    def doubled(q, t, p):  # the same pin written twice: C_q has dependent rows
        c = m.constraints(q, t, p)
        return jnp.concatenate([c, c])

    twice = jaxmb.Dynamics(doubled, base.mass_matrix, base.forces)
    a, lam, status = jaxmb.forward_accelerations(twice, m.q0, m.q_dot0, 0.0, m.params)
    want = jaxmb.forward_accelerations(base, m.q0, m.q_dot0, 0.0, m.params)
    assert int(status) == DynamicsStatus.REDUNDANT
    np.testing.assert_allclose(np.asarray(a), np.asarray(want[0]), atol=1e-12)
    # the minimum-norm split between the two copies (augmented Lagrangian multipliers carry
    # the penalty times rounding: 1e-10 of the weight m g)
    np.testing.assert_allclose(np.asarray(lam), np.concatenate([want[1], want[1]]) / 2,
                               atol=1e-10 * m.params["g"])
    massless = jaxmb.Dynamics(m.constraints, lambda q, p: jnp.zeros((3, 3)), base.forces)
    singular = jaxmb.forward_accelerations(massless, m.q0, m.q_dot0, 0.0, m.params)
    assert int(singular.status) == DynamicsStatus.SINGULAR and not bool(singular.ok)
    assert "SINGULAR" in singular.summary()
    bad = dict(m.params, g=np.nan)
    out = jaxmb.forward_accelerations(base, m.q0, m.q_dot0, 0.0, bad)
    assert int(out.status) == DynamicsStatus.NONFINITE and np.isfinite(np.asarray(out.q_ddot)).all()


def test_redundant_by_default_from_the_structure_and_told_where_only_values_show_it():
    m = models.pendulum()
    base = m.dynamics
    times = np.linspace(0.0, 0.3, 4)

    def doubled(q, t, p):  # the pin written twice: its rows repeat, which the structure shows
        c = m.constraints(q, t, p)
        return jnp.concatenate([c, c])

    def scaled(q, t, p):  # the pin and twice the pin in one row each: full structural rank
        c = m.constraints(q, t, p)
        return jnp.stack([c[0], c[1], c[0] + 2.0 * c[1]])

    twice = jaxmb.Dynamics(doubled, base.mass_matrix, base.forces)
    eager = jaxmb.simulate(twice, m.q0, m.q_dot0, times, m.params)
    jitted = jax.jit(lambda q0: jaxmb.simulate(twice, q0, m.q_dot0, times, m.params))(m.q0)
    for sim in (eager, jitted):
        assert (np.asarray(sim.status) == DynamicsStatus.REDUNDANT).all() and sim.ok.all()
    # the same path; two programs, which XLA may round differently (the augmented Lagrangian
    # iterations and the steps carry a last-bit difference along)
    np.testing.assert_allclose(np.asarray(eager.q), np.asarray(jitted.q), rtol=0, atol=1e-12)
    hidden = jaxmb.Dynamics(scaled, base.mass_matrix, base.forces)
    with pytest.raises(ValueError, match="1 dependent row.*pass redundant=True"):
        jaxmb.simulate(hidden, m.q0, m.q_dot0, times, m.params)
    traced = jax.jit(lambda q0: jaxmb.simulate(hidden, q0, m.q_dot0, times, m.params))(m.q0)
    assert int(traced.status[0]) == DynamicsStatus.SINGULAR and not traced.ok.any()
    told = jaxmb.simulate(hidden, m.q0, m.q_dot0, times, m.params, redundant=True)
    np.testing.assert_allclose(np.asarray(told.q), np.asarray(eager.q), atol=1e-12)


def _three_crank_parallelogram():
    """Three unit cranks pinned to the ground at x = 0, 1, 2 and to one coupler of length 2:
    one degree of freedom (the coupler translates), one dependent row of C_q at every
    configuration that its structure does not show."""
    mech = Mechanism("planar", name="three_cranks", gravity=(0.0, -9.81))
    theta0 = 0.3
    cranks = []
    for k in range(3):
        crank = mech.add_body(f"crank{k}", x=k + 0.5 * np.cos(theta0), y=0.5 * np.sin(theta0),
                              theta=theta0, mass=1.0, inertia=1.0 / 12)
        cranks.append(crank)
    coupler = mech.add_body("coupler", x=1 + np.cos(theta0), y=np.sin(theta0), mass=2.0,
                            inertia=2.0 * 4 / 12)
    for k, crank in enumerate(cranks):
        mech.add(planar.revolute(mech.ground, crank, (float(k), 0.0), (-0.5, 0.0)),
                 planar.revolute(crank, coupler, (0.5, 0.0), (k - 1.0, 0.0)))
    return mech, theta0


def test_redundant_constraints_run_smoothly_against_the_one_dof_equation():
    """The three-crank parallelogram released at rest: its crank angle obeys
    I theta'' = -g (3 m L / 2 + m_c L) cos(theta), I = 3 m L^2 / 3 + m_c L^2 (Lagrange's
    equation of the one degree of freedom), integrated by scipy; the redundant solve must
    follow it with smooth accelerations (few rejected steps), conserve energy and keep the
    constraints."""
    from scipy.integrate import solve_ivp

    mech, theta0 = _three_crank_parallelogram()
    dyn = mech.dynamics()
    q0 = mech.initial_guess()
    dof = jaxmb.degrees_of_freedom(mech.constraints, q0, 0.0)
    assert (int(dof.dof), int(dof.rank), int(dof.redundant)) == (1, 11, 1)
    times = np.linspace(0.0, 10.0, 21)  # about seven swings
    with pytest.raises(ValueError, match="1 dependent row.*pass redundant=True"):
        jaxmb.simulate(dyn, q0, np.zeros(12), times)
    sim = jaxmb.simulate(dyn, q0, np.zeros(12), times, redundant=True)
    assert (np.asarray(sim.status) == DynamicsStatus.REDUNDANT).all()
    assert int(sim.rejected) <= 0.25 * int(sim.steps)
    inertia, weight = 3.0 / 3 + 2.0, 9.81 * (3 * 0.5 + 2.0)
    ref = solve_ivp(lambda t, y: [y[1], -weight / inertia * np.cos(y[0])], (0.0, 10.0),
                    [theta0, 0.0], t_eval=times, rtol=1e-12, atol=1e-12)
    for k in range(3):  # every crank at the angle of the one-dof solution
        np.testing.assert_allclose(np.asarray(sim.q[:, 3 * k + 2]), ref.y[0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(sim.q_dot[:, 2]), ref.y[1], atol=1e-5)
    T, V = jax.vmap(lambda q, v: mech.energy(q, v))(sim.q, sim.q_dot)
    E = np.asarray(T + V)
    assert np.max(np.abs(E - E[0])) <= 1e-7 * np.max(np.asarray(T))
    assert float(np.max(np.asarray(sim.drift))) <= 1e-13
    # the multipliers balance the motion: M q_ddot + C_q^T lam = Q at every output
    k = 10
    J = np.asarray(mech.constraints.C_q(sim.q[k], times[k]))
    residual = (np.asarray(dyn.M(sim.q[k])) @ np.asarray(sim.q_ddot[k]) + J.T @ np.asarray(
        sim.lam[k]) - np.asarray(dyn.Q(sim.q[k], sim.q_dot[k], times[k])))
    assert np.max(np.abs(residual)) <= 1e-8 * weight


def test_bricard_model_is_the_benchmark_geometry():
    """IFToMM A04: the joints at the specified points, one degree of freedom that Grübler's
    count misses, one dependent row, rods of the given mass and inertia."""
    m = models.bricard(length=2.0)
    L = 2.0
    assert np.max(np.abs(np.asarray(m.constraints(m.q0, 0.0, m.params)))) <= 1e-15
    dof = jaxmb.degrees_of_freedom(m.constraints, m.q0, 0.0, m.params)
    assert (int(dof.dof), int(dof.rank), int(dof.redundant)) == (1, 34, 1)
    rod3 = m.q0[14:21]
    np.testing.assert_allclose(np.asarray(spatial.point(rod3, (0.0, 0.0, L / 2))), [L, -L, L])
    M = np.asarray(m.dynamics.M(m.q0, m.params))
    np.testing.assert_allclose(np.diag(M)[:3], 1.0)
    # rod1 lies along x: its inertia about y is m (L^2 + a^2) / 12, 4 G^T J' G at p = [1, 0, 0, 0]
    np.testing.assert_allclose(M[5, 5], 4 * (L * L + 0.01) / 12, rtol=1e-14)


def test_n_four_bar_runs_through_its_singular_configurations():
    """IFToMM A02 with one window: the cranks pass the horizontal, where C_q loses a row of
    rank, twice in 1.6 s. With redundant=True the run goes through, and B0 follows the exact
    one-degree-of-freedom motion (to what the penalty leaves at a crossing); the summary
    names the times passed with SINGULAR, if an output falls on one."""
    m = models.n_four_bar(windows=1)
    assert np.max(np.abs(np.asarray(m.constraints.C_dot(m.q0, m.q_dot0, 0.0, m.params)))) \
        <= 1e-15
    times = np.linspace(0.0, 1.6, 17)
    sim = jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, times, m.params, redundant=True)
    q = np.asarray(sim.q)
    assert np.isfinite(q).all() and "17 of 17 times reached" in sim.summary()
    phi, _ = models.n_four_bar_reference(times, windows=1)
    B0 = q[:, :2] + 0.5 * np.stack([np.cos(q[:, 2]), np.sin(q[:, 2])], axis=1)
    assert phi[-1] > 3 * np.pi / 2  # past both crossings
    np.testing.assert_allclose(B0, np.stack([np.sin(phi), np.cos(phi)], axis=1), atol=1e-3)
    np.testing.assert_allclose(B0[:5], np.stack([np.sin(phi), np.cos(phi)], axis=1)[:5],
                               atol=1e-8)  # before the first crossing


def test_forward_and_inverse_dynamics_under_jit_vmap_and_grad():
    m = models.double_pendulum(angles=(0.4, 1.1))
    dyn = m.dynamics
    qs = np.stack([m.q0, models.double_pendulum(angles=(0.2, -0.5)).q0])
    q_dots = np.zeros_like(qs)
    q_ddot, lam, status = jax.jit(jax.vmap(lambda q, v: jaxmb.forward_accelerations(
        dyn, q, v, 0.0, m.params)))(qs, q_dots)
    assert (np.asarray(status) == DynamicsStatus.OK).all()
    for k in range(2):
        single = jaxmb.forward_accelerations(dyn, qs[k], q_dots[k], 0.0, m.params)
        np.testing.assert_allclose(np.asarray(q_ddot[k]), np.asarray(single[0]), atol=1e-13)
    back = jax.vmap(lambda q, v, a: jaxmb.inverse_dynamics(dyn, q, v, a, 0.0, m.params))(
        qs, q_dots, q_ddot)
    assert isinstance(back, jaxmb.Reactions) and np.asarray(back.ok).all()
    np.testing.assert_allclose(np.asarray(back.lam), np.asarray(lam), atol=1e-10)

    def energy_rate(g):  # d(theta1'')/dg by autodiff against central differences
        return jaxmb.forward_accelerations(dyn, qs[0], q_dots[0], 0.0,
                                           dict(m.params, g=g)).q_ddot[2]

    h = 1e-6
    fd = (energy_rate(9.81 + h) - energy_rate(9.81 - h)) / (2 * h)
    np.testing.assert_allclose(float(jax.grad(energy_rate)(9.81)), float(fd), rtol=1e-7)


def test_inverse_dynamics_of_the_driven_slider_crank():
    """The driver's torque (minus its multiplier) times the crank rate is the rate of change
    of kinetic plus potential energy; each body's reactions and gravity give its m a and
    I alpha (Newton-Euler, body by body)."""
    m = models.slider_crank_dynamics(driven=True)
    p = m.params
    times = np.linspace(0.0, 2 * np.pi / p["omega"], 41)
    kin = jaxmb.kinematic_analysis(m.constraints, m.q0, times, p)
    assert not np.asarray(kin.locked).any()
    lam, status = jax.vmap(lambda q, v, a, t: jaxmb.inverse_dynamics(
        m.dynamics, q, v, a, t, p))(kin.q, kin.q_dot, kin.q_ddot, kin.t)
    assert (np.asarray(status) == DynamicsStatus.OK).all()
    torque = -np.asarray(lam)[:, -1]

    def energy(q, v):
        T, V = m.mechanism.energy(q, v, p)
        return T + V

    dE = jax.vmap(lambda q, v, a: jax.jvp(energy, (q, v), (v, a))[1])(kin.q, kin.q_dot,
                                                                      kin.q_ddot)
    power = torque * np.asarray(kin.q_dot)[:, 2]
    np.testing.assert_allclose(power, np.asarray(dE), atol=1e-11 * np.abs(power).max())
    # Newton-Euler per body: a pin's rows P_i - P_j = 0 push body i with -lam and j with +lam
    # at the pin; the slider's normal row and the driver act as their rows say.
    L1, L2 = p["crank"], p["rod"]
    g = np.array([0.0, -p["g"]])
    for k in (0, 13, 27):
        q, a, lk = (np.asarray(x[k]) for x in (kin.q, kin.q_ddot, lam))
        th1, th2 = q[2], q[5]
        u1, u2 = np.array([np.cos(th1), np.sin(th1)]), np.array([np.cos(th2), np.sin(th2)])
        F_O, F_A, F_B = -lk[0:2], lk[2:4], lk[4:6]  # on the crank at O, on the rod at A, ...

        def moment(r, F):
            return r[0] * F[1] - r[1] * F[0]

        # crank: pinned at O (its point -L1/2 u1), pushes the rod at A (+L1/2 u1)
        force = F_O - F_A + p["m1"] * g
        np.testing.assert_allclose(force, p["m1"] * a[0:2], atol=1e-9)
        tau = moment(-L1 / 2 * u1, F_O) + moment(L1 / 2 * u1, -F_A) - lk[8]
        np.testing.assert_allclose(tau, p["m1"] * L1**2 / 12 * a[2], atol=1e-9)
        # rod: pulled by the crank at A, pushes the slider at B
        force = F_A - F_B + p["m2"] * g
        np.testing.assert_allclose(force, p["m2"] * a[3:5], atol=1e-9)
        tau = moment(-L2 / 2 * u2, F_A) + moment(L2 / 2 * u2, -F_B)
        np.testing.assert_allclose(tau, p["m2"] * L2**2 / 12 * a[5], atol=1e-9)
        # slider: the rod's pin and the guide's normal force (its row is the slider's y)
        np.testing.assert_allclose(F_B[0], p["m3"] * a[6], atol=1e-9)


def test_consistent_initial_state():
    m = models.double_pendulum(angles=(0.5, -0.4))
    q0 = m.q0 + 0.05 * np.random.default_rng(0).normal(size=6)
    state = jaxmb.consistent_initial_state(m.dynamics, q0, np.ones(6), 0.0, m.params)
    assert isinstance(state, jaxmb.InitialState) and bool(state.ok)
    q, v, status = state
    cons = m.constraints
    assert int(status) == DynamicsStatus.OK
    assert np.abs(np.asarray(cons(q, 0.0, m.params))).max() < 1e-13
    assert np.abs(np.asarray(cons.C_dot(q, v, 0.0, m.params))).max() < 1e-13
    assert np.abs(np.asarray(q) - q0).max() < 0.2
    far = jaxmb.consistent_initial_state(m.dynamics, np.full(6, np.nan), np.ones(6), 0.0,
                                         m.params)
    assert int(far.status) != DynamicsStatus.OK and not bool(far.ok)
    assert "0 of 1 states ok" in far.summary()


# ---------------------------------------------------------------------------- simulation


def test_pendulum_period_at_170_degrees():
    amp = np.radians(170.0)
    m = models.pendulum(angle=amp)
    T = 4 * np.sqrt(m.params["L"] / m.params["g"]) * ellipk(np.sin(amp / 2) ** 2)
    res = jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, np.array([0.0, T]), m.params, **TIGHT)
    assert np.asarray(res.ok).all()
    # after one period the bob is back at its turning point: theta_dot(T) = 0, so the period
    # error is theta_dot(T) / theta_ddot(T)
    error = float(res.q_dot[-1, 2]) / float(res.q_ddot[-1, 2])
    assert abs(error) / T < 1e-8
    np.testing.assert_allclose(np.asarray(res.q[-1]), m.q0, atol=1e-6)


def test_double_pendulum_keeps_its_energy_and_constraints():
    m = models.double_pendulum(angles=(2.0, 2.5))
    times = np.linspace(0.0, 100.0, 401)
    res = jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, times, m.params, **TIGHT)
    assert np.asarray(res.ok).all(), res.summary()
    E = np.array([float(sum(m.mechanism.energy(q, v, m.params)))
                  for q, v in zip(np.asarray(res.q), np.asarray(res.q_dot), strict=True)])
    assert np.max(np.abs(E - E[0])) < 1e-8 * abs(E[0])
    assert float(np.max(res.drift)) < 1e-10 and float(np.max(res.drift_velocity)) < 1e-10
    assert "401 of 401 times reached" in res.summary()


def test_andrews_squeezer_against_the_published_reference():
    """The IVP test set's problem andrews: positions at t = 0.03 (reference by PSIDE at
    1e-14) from the consistent initial state."""
    m = models.andrews_squeezer(driven=False)
    t_ref, q_ref, v_ref = models.andrews_squeezer_reference()
    res = jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, np.array([0.0, t_ref]),
                         m.params, rtol=1e-10, atol=1e-10)
    assert np.asarray(res.ok).all()
    q, v = np.asarray(res.q[-1]), np.asarray(res.q_dot[-1])
    assert np.max(np.abs(q - q_ref) / np.abs(q_ref)) < 1e-8
    assert np.max(np.abs(v - v_ref) / np.abs(v_ref)) < 1e-6


def test_heavy_top_precesses_steadily_and_conserves_what_it_should():
    m = models.heavy_top()
    p = m.params
    times = np.linspace(0.0, 2.0, 81)
    res = jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, times, p, **TIGHT)
    assert np.asarray(res.ok).all()
    A = jax.vmap(rotations.euler_parameters_to_matrix)(res.q[:, 3:])
    axis = np.asarray(A[:, :, 2])
    np.testing.assert_allclose(axis[:, 2], np.cos(0.3), atol=1e-9)  # the tilt stays
    azimuth = np.unwrap(np.arctan2(axis[:, 1], axis[:, 0]))
    Omega = models.heavy_top_precession(p["m"], p["l"], p["I1"], p["I3"], 0.3, 60.0, p["g"])
    np.testing.assert_allclose(np.polyfit(times, azimuth, 1)[0], Omega, rtol=1e-8)
    # energy, the vertical angular momentum about the fixed point and the spin are constant
    omega = np.asarray(jax.vmap(rotations.angular_velocity)(res.q[:, 3:], res.q_dot[:, 3:]))
    r, r_dot = np.asarray(res.q[:, :3]), np.asarray(res.q_dot[:, :3])
    J = np.diag([p["I1"], p["I1"], p["I3"]])
    H = np.einsum("tij,jk,tlk,tl->ti", A, J, A, omega) + p["m"] * np.cross(r, r_dot)
    spin = np.einsum("ti,ti->t", omega, axis)
    E = np.array([float(sum(m.mechanism.energy(q, v, p)))
                  for q, v in zip(np.asarray(res.q), np.asarray(res.q_dot), strict=True)])
    for conserved in (H[:, 2], spin, E):
        assert np.ptp(conserved) < 1e-8 * max(1.0, np.abs(conserved).max())


def test_a_spring_damper_mass_matches_the_damped_oscillator():
    """A slider on a guide, tied to the ground by a spring-damper: x'' = -(k x + c x') / m."""
    mech = Mechanism("planar")
    block = mech.add_body("block", x=0.3, mass=param("m"))
    mech.add(planar.translational(mech.ground, block, axis_i=(1, 0)),
             planar.spring_damper(mech.ground, block, (-1.0, 0.0), (0.0, 0.0),
                                  stiffness=param("k"), damping=param("c"), length=1.0))
    p = {"m": 2.0, "k": 50.0, "c": 0.8}
    model = mech.to_model(p, q0=[0.3, 0.0, 0.0])
    times = np.linspace(0.0, 3.0, 61)
    res = jaxmb.simulate(model.dynamics, model.q0, np.zeros(3), times, p, **TIGHT)
    zeta_w, w = p["c"] / (2 * p["m"]), np.sqrt(p["k"] / p["m"] - (p["c"] / (2 * p["m"])) ** 2)
    exact = 0.3 * np.exp(-zeta_w * times) * (np.cos(w * times) + zeta_w / w * np.sin(w * times))
    np.testing.assert_allclose(np.asarray(res.q[:, 0]), exact, atol=1e-8)


def test_a_rotational_spring_pendulum_is_a_torsion_oscillator():
    mech = Mechanism("planar")
    disc = mech.add_body("disc", theta=0.2, mass=1.0, inertia=param("I"))
    mech.add(planar.revolute(mech.ground, disc),
             planar.rotational_spring_damper(mech.ground, disc, stiffness=param("k")))
    p = {"I": 0.5, "k": 8.0}
    times = np.linspace(0.0, 2.0, 21)
    res = jaxmb.simulate(mech.dynamics(), [0.0, 0.0, 0.2], np.zeros(3), times, p, **TIGHT)
    np.testing.assert_allclose(np.asarray(res.q[:, 2]), 0.2 * np.cos(4.0 * times), atol=1e-8)


def test_spatial_mass_matrix_and_forces_follow_lagranges_equations():
    """For an Euler-parameter body, M = 4 G^T J' G and Q_v = 8 G_dot^T J' G_dot p (Haug) are
    the Hessian of T = m r_dot^2 / 2 + omega'^T J' omega' / 2 (omega' = 2 G(p) p_dot) in
    q_dot and the term dT/dq - (d2T/dq_dot dq) q_dot of Lagrange's equations."""
    mech = Mechanism("spatial")
    J = np.array([[2.0, 0.3, -0.1], [0.3, 1.5, 0.2], [-0.1, 0.2, 1.0]])
    mech.add_body("b", mass=3.0, inertia=J)
    rng = np.random.default_rng(4)
    p = rng.normal(size=4)
    p /= np.linalg.norm(p)
    p_dot = rng.normal(size=4)
    p_dot -= (p @ p_dot) * p
    q = np.concatenate([rng.normal(size=3), p])
    v = np.concatenate([rng.normal(size=3), p_dot])

    def T(q_, v_):
        w = 2.0 * rotations.g_matrix(q_[3:]) @ v_[3:]
        return 0.5 * 3.0 * v_[:3] @ v_[:3] + 0.5 * w @ J @ w

    M = jax.hessian(T, argnums=1)(q, v)
    Qv = jax.grad(T, argnums=0)(q, v) - jax.jacfwd(jax.grad(T, argnums=1), argnums=0)(q, v) @ v
    np.testing.assert_allclose(np.asarray(mech.mass_matrix(q)), np.asarray(M), atol=1e-12)
    np.testing.assert_allclose(np.asarray(mech.applied_forces(q, v, 0.0)), np.asarray(Qv),
                               atol=1e-12)


def test_spatial_force_and_torque_do_the_right_virtual_work():
    """The generalised force of a force at a point and of a torque, dotted with q_dot, is
    their power F . v_P + n . omega."""
    mech = Mechanism("spatial")
    b = mech.add_body("b", mass=1.0)
    F, n, s = np.array([0.3, -1.2, 2.0]), np.array([0.5, 0.1, -0.7]), np.array([0.2, 0.1, -0.3])
    mech.add(spatial.force(b, F, s), spatial.torque(b, n))
    rng = np.random.default_rng(8)
    p = rng.normal(size=4)
    p /= np.linalg.norm(p)
    p_dot = rng.normal(size=4)
    p_dot -= (p @ p_dot) * p
    q = np.concatenate([rng.normal(size=3), p])
    v = np.concatenate([rng.normal(size=3), p_dot])
    Q = np.asarray(mech.applied_forces(q, v, 0.0))
    omega = np.asarray(rotations.angular_velocity(p, p_dot))
    v_P = v[:3] + np.cross(omega, np.asarray(rotations.euler_parameters_to_matrix(p)) @ s)
    np.testing.assert_allclose(Q @ v, F @ v_P + n @ omega, rtol=1e-12)


# ---------------------------------------------------------------- batches and derivatives


def test_vmap_over_a_thousand_parameter_sets_and_a_nan_set_fails_alone():
    m = models.pendulum(angle=1.0)
    times = np.linspace(0.0, 1.0, 11)
    lengths = np.linspace(0.5, 2.0, 1000)
    lengths[17] = np.nan

    def run(L):  # the bob at distance L, at rest
        return jaxmb.simulate(m.dynamics, m.q0 * jnp.array([L, L, 1.0]), m.q_dot0, times,
                              dict(m.params, L=L))

    sims = jax.vmap(run)(jnp.asarray(lengths))
    status = np.asarray(sims.status)
    assert status[17, 0] == DynamicsStatus.NONFINITE and not np.isfinite(sims.q[17]).any()
    assert (np.delete(status, 17, axis=0) == DynamicsStatus.OK).all()
    for k in (0, 500, 999):
        np.testing.assert_allclose(np.asarray(sims.q[k]), np.asarray(run(lengths[k]).q),
                                   atol=1e-12)


def test_gradients_match_finite_differences():
    """jax.grad of a final angle with respect to params and of a mean angle over the outputs
    (an integral of the state) with respect to the initial velocity."""
    m = models.pendulum(angle=1.2)
    times = np.linspace(0.0, 1.5, 4)
    e = jnp.array([np.cos(0.2), np.sin(0.2), 1.0])  # the pendulum's own velocity direction

    def loss(p, s):
        res = jaxmb.simulate(m.dynamics, m.q0, s * e, times, p)
        return res.q[-1, 2] + jnp.mean(res.q[:, 2])

    gp, gs = jax.grad(loss, argnums=(0, 1))(m.params, 0.0)
    h = 1e-6
    for k in ("L", "g"):
        fd = (loss(dict(m.params, **{k: m.params[k] + h}), 0.0)
              - loss(dict(m.params, **{k: m.params[k] - h}), 0.0)) / (2 * h)
        np.testing.assert_allclose(float(gp[k]), float(fd), rtol=1e-5)
    fd = (loss(m.params, h) - loss(m.params, -h)) / (2 * h)
    np.testing.assert_allclose(float(gs), float(fd), rtol=1e-5)


def test_float32_simulation_follows_its_dtype():
    m = models.pendulum(angle=0.5)
    res = jaxmb.simulate(m.dynamics, m.q0.astype(np.float32), m.q_dot0.astype(np.float32),
                         np.linspace(0.0, 1.0, 5).astype(np.float32), m.params, rtol=1e-5,
                         atol=1e-6)
    assert res.q.dtype == jnp.float32 and np.asarray(res.ok).all()
    E = [float(sum(m.mechanism.energy(q, v, m.params)))
         for q, v in zip(np.asarray(res.q, np.float64), np.asarray(res.q_dot, np.float64),
                         strict=True)]
    assert np.ptp(E) < 1e-4 * abs(E[0]) and float(np.max(res.drift)) < 1e-5


def test_a_run_that_cannot_finish_says_why():
    m = models.pendulum(angle=1.0)
    short = jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, np.linspace(0.0, 10.0, 11), m.params,
                           max_steps=20)
    status = np.asarray(short.status)
    assert status[0] == DynamicsStatus.OK and status[-1] == DynamicsStatus.MAX_STEPS
    assert np.isnan(np.asarray(short.q[-1])).all()
    assert "MAX_STEPS" in short.summary()
    assert "method='generalized-alpha'" in short.summary()  # the way out for a stiff model


def test_edge_times_one_time_a_refused_start_and_a_last_step_onto_the_end():
    """One requested time, a start that f refuses (with one time as with two), and float32
    spans whose last step, cut to land on the end, is a few ulps long: each run says what
    happened, and the last one reaches its end."""
    m = models.pendulum()
    one = jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, np.array([0.0]), m.params)
    assert one.ok.all() and bool(one.reached[0])
    massless = jaxmb.Dynamics(m.constraints, lambda q, p: jnp.zeros((3, 3)), m.dynamics.forces)
    for times in (np.array([0.0]), np.array([0.0, 0.5])):
        refused = jaxmb.simulate(massless, m.q0, m.q_dot0, times, m.params)
        assert (np.asarray(refused.status) == DynamicsStatus.SINGULAR).all()
        assert not np.asarray(refused.reached).any()
    bob = Mechanism("planar", name="spring_bob")
    b = bob.add_body("bob", mass=1.0, inertia=1.0)
    bob.add(planar.spring_damper(bob.ground, b, stiffness=4.0, length=1.0))
    dyn = bob.dynamics()
    q0 = np.array([1.5, 0.0, 0.0], np.float32)
    for end in (0.9969043, 0.9708233, 0.9760841, 0.9873881):  # found to end one step short
        run = jaxmb.simulate(dyn, q0, np.zeros(3, np.float32), np.array([0.0, end], np.float32),
                             rtol=1e-3, atol=1e-3)
        assert run.ok.all(), (end, run.summary())


def test_summary_lists_the_times_passed_with_singular_apart_from_a_stop():
    nan = np.nan
    sim = jaxmb.Simulation(
        t=np.array([0.0, 1.0, 2.0, 3.0]), q=np.array([[0.0], [1.0], [2.0], [nan]]),
        q_dot=np.zeros((4, 1)), q_ddot=np.zeros((4, 1)), lam=np.zeros((4, 0)),
        status=np.array([0, DynamicsStatus.SINGULAR, 0, DynamicsStatus.MAX_STEPS]),
        drift=np.zeros(4), drift_velocity=np.zeros(4), steps=np.int32(9),
        rejected=np.int32(1))
    text = sim.summary()
    assert "3 of 4 times reached, t from 0 to 2" in text
    assert "1 time(s) passed with SINGULAR (t = 1)" in text
    assert "Stopped before t = 3: MAX_STEPS" in text
    np.testing.assert_array_equal(np.asarray(sim.reached), [True, True, True, False])
    np.testing.assert_array_equal(np.asarray(sim.ok), [True, False, True, False])


def test_bad_arguments_raise_clear_errors():
    m = models.pendulum()
    with pytest.raises(TypeError, match="mass_matrix must take"):
        jaxmb.Dynamics(m.constraints, lambda a, b, c: a, m.dynamics.forces)
    with pytest.raises(ValueError, match=r"must return shape \(3, 3\)"):
        wrong = jaxmb.Dynamics(m.constraints, lambda q: jnp.eye(2), m.dynamics.forces)
        jaxmb.forward_accelerations(wrong, m.q0, m.q_dot0)
    with pytest.raises(ValueError, match="times must be a 1-D array"):
        jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, np.zeros((2, 2)), m.params)
    with pytest.raises(ValueError, match="q_dot0 must have the shape of q"):
        jaxmb.simulate(m.dynamics, m.q0, np.zeros(2), np.linspace(0, 1, 3), m.params)
    with pytest.raises(TypeError, match="expected a jaxmb.Dynamics"):
        jaxmb.simulate(m.constraints, m.q0, m.q_dot0, np.linspace(0, 1, 3), m.params)


def test_a_free_body_without_constraints():
    """Zero constraints: solves converge at once, the state is its own consistent state, and
    a free bob in gravity falls as x = x0, y = -g t^2 / 2."""
    mech = Mechanism("planar", gravity=(0.0, -9.81))
    mech.add_body("bob", x=1.0, mass=2.0, inertia=0.5)
    model = mech.to_model({}, q0=[1.0, 0.0, 0.0])
    sol = jaxmb.solve(model.constraints, model.q0)
    assert int(sol.status) == jaxmb.Status.CONVERGED and int(sol.steps) == 0
    batch = jaxmb.solve_batch(model.constraints, np.ones((5, 3)))
    assert np.all(np.asarray(batch.status) == jaxmb.Status.CONVERGED)
    q, q_dot, status = jaxmb.consistent_initial_state(model.dynamics, model.q0, [0.0, 0.0, 0.3])
    np.testing.assert_array_equal(np.asarray(q), model.q0)
    np.testing.assert_array_equal(np.asarray(q_dot), [0.0, 0.0, 0.3])
    assert int(status) == DynamicsStatus.OK
    times = np.linspace(0.0, 1.0, 5)
    res = jaxmb.simulate(model.dynamics, q, q_dot, times, **TIGHT)
    np.testing.assert_allclose(np.asarray(res.q[:, 1]), -9.81 * times**2 / 2, atol=1e-10)
    np.testing.assert_allclose(np.asarray(res.q[:, 2]), 0.3 * times, atol=1e-12)
