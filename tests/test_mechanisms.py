"""Mechanism building blocks: assembled equations, layout, degrees of freedom, built models.

The builders are checked against the hand-written models (equal to rounding at random q, t),
each joint against a configuration built to satisfy it (residual zero, the expected number of
degrees of freedom), and the spatial slider-crank over a crank turn against its closed form:
slider position, velocity and acceleration, the crank's angular velocity against its driver,
and the normalisation constraint p^T p = 1 of every body.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxmb
from jaxmb import models
from jaxmb import rotations as rot
from jaxmb.mechanisms import Mechanism, geometric_joint, param, planar, spatial

ROUNDING = 1e-14


# --------------------------------------------------------------------------------------------
# builders equal the hand-written models


@pytest.mark.parametrize("hand, built", [
    (models.slider_crank, models.slider_crank_built),
    (models.four_bar, models.four_bar_built),
])
def test_built_models_equal_hand_written(hand, built, rng):
    h, b = hand(), built()
    assert b.coordinate_names == h.coordinate_names
    assert b.params == h.params
    np.testing.assert_array_equal(b.q0, h.q0)

    def terms(cons):
        def at(q, q_dot, t, params):
            return (cons(q, t, params), cons.C_q(q, t, params), cons.C_t(q, t, params),
                    cons.C_tt(q, t, params), cons.acceleration_rhs(q, q_dot, t, params))

        return jax.jit(jax.vmap(at))

    k = 8  # random states, and random link lengths and rates around the defaults
    q, q_dot, t = rng.normal(size=(k, 9)) * 2, rng.normal(size=(k, 9)), rng.normal(size=k)
    params = {key: v * (1 + 0.3 * rng.random(k)) for key, v in h.params.items()}
    for name, a, c in zip(("C", "C_q", "C_t", "C_tt", "gamma"), terms(h.constraints)(
            q, q_dot, t, params), terms(b.constraints)(q, q_dot, t, params), strict=True):
        np.testing.assert_allclose(c, a, rtol=ROUNDING, atol=ROUNDING, err_msg=name)


def test_built_slider_crank_layout_and_dof():
    mech = models.slider_crank_mechanism()
    assert mech.coordinate_names == models.slider_crank().coordinate_names
    assert (mech.n, mech.m, mech.nominal_dof) == (9, 9, 0)
    assert mech.equation_names[:3] == ("revolute(1, ground).x", "revolute(1, ground).y",
                                       "revolute(1, 2).x")
    assert mech.equation_names[-1] == "angle_driver(1).driver"
    m = models.slider_crank_built()
    assert mech.degrees_of_freedom(m.q0, 0.0, m.params) == (0, 9, 0)
    assert "rows 6..7: translational(ground, 3)" in mech.describe()


def test_built_slider_crank_accepts_a_short_rod():
    m = models.slider_crank_built(crank=0.5, rod=0.3)
    np.testing.assert_allclose(m.constraints(m.q0, 0.0, m.params), 0, atol=ROUNDING)
    with pytest.raises(ValueError, match="crank > 0 and rod > 0"):
        models.slider_crank_built(rod=0.0)


# --------------------------------------------------------------------------------------------
# planar blocks


def _one_body(kind="planar"):
    mech = Mechanism(kind)
    return mech, mech.add_body("b")


def _dof(mech, q, params=None):
    np.testing.assert_allclose(mech.constraints(q, 0.3, params), 0, atol=1e-13)
    return mech.degrees_of_freedom(q, 0.3, params).dof


def test_planar_joints_residuals_and_dof(rng):
    x, y, th = rng.normal(size=3)
    q = np.array([x, y, th])
    s = np.array([0.3, -0.2])
    P = np.array([x, y]) + rot_2d(th) @ s  # body point, global

    mech, b = _one_body()
    mech.add(planar.revolute(mech.ground, b, P, s))  # a pendulum: one dof
    assert _dof(mech, q) == 1
    mech, b = _one_body()
    mech.add(planar.revolute(b, mech.ground, s, P))
    assert mech.m == 2 and _dof(mech, q) == 1

    mech, b = _one_body()
    mech.add(planar.ground(b, x, y, th))
    assert _dof(mech, q) == 0

    mech, b = _one_body()
    mech.add(planar.distance(mech.ground, b, (1.0, 2.0), s,
                             length=np.linalg.norm(P - [1.0, 2.0])))
    assert _dof(mech, q) == 2

    u = np.array([np.cos(0.4), np.sin(0.4)])  # a slide through (1, 2) along u, reaching P
    base = P - 1.7 * u
    mech, b = _one_body()
    mech.add(planar.point_on_line(mech.ground, b, base, s, axis_i=3 * u))
    assert _dof(mech, q) == 2
    mech, b = _one_body()
    mech.add(planar.translational(mech.ground, b, base, s, axis_i=u, angle=th))
    assert _dof(mech, q) == 1
    mech.add(planar.translation_driver(mech.ground, b, base, s, axis_i=u, f=lambda t: 1.7))
    assert _dof(mech, q) == 0


def rot_2d(th):
    return np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])


def test_planar_drivers_follow_functions_of_time():
    mech = Mechanism("planar")
    a = mech.add_body("a", x=0.4)
    b = mech.add_body("b", x=1.2)
    L = param("L")
    mech.add(planar.revolute(mech.ground, a, (0, 0), (-L / 2, 0)),
             planar.angle_driver(a, lambda t: 0.5 * t),                  # f(t)
             planar.revolute(a, b, (L / 2, 0), (-L / 2, 0)),
             planar.relative_angle_driver(a, b, lambda t, p: p["w"] * t))  # f(t, params)
    params = {"L": 0.8, "w": -1.5}
    times = np.linspace(0.0, 2.0, 21)
    res = jaxmb.kinematic_analysis(mech.constraints, mech.initial_guess(), times, params)
    th_a, th_b = 0.5 * times, (0.5 - 1.5) * times
    tip = 0.8 * np.stack([np.cos(th_a) + np.cos(th_b) / 2, np.sin(th_a) + np.sin(th_b) / 2], -1)
    np.testing.assert_allclose(res.q[:, 5], th_b, atol=1e-12)
    np.testing.assert_allclose(res.q[:, 3:5], tip, atol=1e-12)
    np.testing.assert_allclose(res.q_dot[:, 5], -1.0, atol=1e-12)


def test_coordinate_and_distance_drivers():
    mech = Mechanism("planar")
    a = mech.add_body("a")
    mech.add(planar.coordinate_driver(a, "x", lambda t: jnp.sin(t)),
             planar.coordinate_driver(a, 1, 0.25),                # constant
             planar.distance_driver(mech.ground, a, (0, 0), (1.0, 0.0),
                                    f=lambda t: 1.2 + 0.2 * t))
    t = 0.7
    sol = jaxmb.solve(mech.constraints, np.array([0.5, 0.2, 0.3]), t)
    assert sol.ok
    x, y, th = np.asarray(sol.q)
    assert abs(x - np.sin(t)) < 1e-13 and abs(y - 0.25) < 1e-13
    assert abs(np.hypot(x + np.cos(th), y + np.sin(th)) - (1.2 + 0.2 * t)) < 1e-12


# --------------------------------------------------------------------------------------------
# spatial blocks


def _random_p(rng):
    return Rotation.random(random_state=rng).as_quat()[[3, 0, 1, 2]]


def _A(p):
    return np.asarray(rot.euler_parameters_to_matrix(p))


def _ep(R):
    return np.asarray(rot.matrix_to_euler_parameters(R))


def _spatial_pair(rng, build, relative):
    """Body i random; body j placed by ``relative(A_i, P_i) -> (A_j, P_j)``; one joint."""
    mech = Mechanism("spatial")
    bi, bj = mech.add_body("i"), mech.add_body("j")
    s_i, s_j = rng.normal(size=3), rng.normal(size=3)
    p_i = _random_p(rng)
    r_i = rng.normal(size=3)
    A_i = _A(p_i)
    A_j, P_j = relative(A_i, r_i + A_i @ s_i)
    r_j = P_j - A_j @ s_j
    mech.add(build(bi, bj, s_i, s_j))
    q = np.concatenate([r_i, p_i, r_j, _ep(A_j)])
    return mech, q


def _about(u, phi):
    return Rotation.from_rotvec(np.asarray(u) / np.linalg.norm(u) * phi).as_matrix()


U = np.array([0.3, -0.5, 0.8])


@pytest.mark.parametrize("name, build, relative, rows, dof", [
    ("spherical", lambda i, j, si, sj: spatial.spherical(i, j, si, sj),
     lambda A, P: (A @ _about([1, 2, 3], 0.7), P), 3, 3),
    ("revolute", lambda i, j, si, sj: spatial.revolute(i, j, si, sj, axis_i=U),
     lambda A, P: (A @ _about(U, 1.1), P), 5, 1),
    ("universal", lambda i, j, si, sj: spatial.universal(i, j, si, sj, (1, 0, 0), (0, 1, 0)),
     lambda A, P: (A @ _about([1, 0, 0], 0.6) @ _about([0, 1, 0], -0.4), P), 4, 2),
    ("cylindrical", lambda i, j, si, sj: spatial.cylindrical(i, j, si, sj, axis_i=U),
     lambda A, P: (A @ _about(U, -0.9), P + 0.6 * A @ (U / np.linalg.norm(U))), 4, 2),
    ("translational", lambda i, j, si, sj: spatial.translational(i, j, si, sj, axis_i=U),
     lambda A, P: (A, P - 0.8 * A @ (U / np.linalg.norm(U))), 5, 1),
    ("distance", lambda i, j, si, sj: spatial.distance(i, j, si, sj, length=0.9),
     lambda A, P: (A @ _about([0, 0, 1], 2.0), P + A @ np.array([0.0, 0.9, 0.0])), 1, 5),
])
def test_spatial_joints_hold_and_leave_the_right_dof(name, build, relative, rows, dof, rng):
    mech, q = _spatial_pair(rng, build, relative)
    assert mech.joints[0].n_eq == rows and mech.m == rows + 2
    np.testing.assert_allclose(mech.constraints(q), 0, atol=1e-13)
    # body i is free too (6 dof), so the pair keeps 6 + the joint's dof
    assert mech.degrees_of_freedom(q).dof == 6 + dof, name
    q_bad = q + 1e-3 * rng.normal(size=14)
    assert np.max(np.abs(np.asarray(mech.constraints(q_bad)))) > 1e-6


def test_spatial_ground_and_coordinate_driver(rng):
    mech = Mechanism("spatial")
    b = mech.add_body("b", x=0.1, p=[1.0, 0.1, 0.0, 0.0])
    p0 = _random_p(rng)
    mech.add(spatial.ground(b, r=(1.0, 2.0, 3.0), p=p0))
    q = np.r_[1.0, 2.0, 3.0, p0]
    for sign in (1, -1):  # p and -p are the same rotation: both satisfy the joint
        np.testing.assert_allclose(mech.constraints(np.r_[q[:3], sign * p0]), 0, atol=1e-15)
    assert mech.degrees_of_freedom(q).dof == 0
    turned = np.r_[q[:3], _ep(_A(p0) @ _about([0, 0, 1], 1e-3))]
    assert np.max(np.abs(np.asarray(mech.constraints(turned)))) > 1e-4

    mech = Mechanism("spatial")
    b = mech.add_body("b")
    mech.add(spatial.translational(mech.ground, b, axis_i=(1, 0, 0)),
             spatial.coordinate_driver(b, "x", lambda t: t**2))
    t = 0.6
    q = np.array([t**2, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(mech.constraints(q, t), 0, atol=1e-15)
    assert mech.degrees_of_freedom(q, t).dof == 0
    C_tt = np.asarray(mech.constraints.C_tt(q, t))
    assert C_tt[mech.equation_names.index("coordinate_driver(b.x).driver")] == -2.0


def test_rotation_driver_and_translation_driver():
    """At the exact screw motion C, C_dot and C_ddot vanish, and C_q has full rank, so that
    motion is the one kinematic analysis finds (checked eagerly: no compile)."""
    mech = Mechanism("spatial")
    b = mech.add_body("b")
    axis = np.array([1.0, 1.0, 1.0]) / np.sqrt(3)
    mech.add(spatial.cylindrical(mech.ground, b, axis_i=axis),
             spatial.rotation_driver(mech.ground, b, lambda t: 3.0 * t, axis_i=axis),
             spatial.translation_driver(mech.ground, b, axis_i=axis, f=lambda t: 0.5 * t))
    assert mech.nominal_dof == 0
    cons = mech.constraints
    omega = 3.0 * axis
    for t in (0.0, 0.4, 1.7):
        p = np.asarray(rot.axis_angle_to_euler_parameters(axis, 3.0 * t))
        p_dot = np.asarray(rot.euler_parameter_rates(p, omega))
        p_ddot = -np.dot(omega, omega) / 4 * p  # constant omega: p(t) turns uniformly
        q = np.r_[0.5 * t * axis, p]
        q_dot, q_ddot = np.r_[0.5 * axis, p_dot], np.r_[np.zeros(3), p_ddot]
        np.testing.assert_allclose(cons(q, t), 0, atol=1e-14)
        np.testing.assert_allclose(cons.C_dot(q, q_dot, t), 0, atol=1e-14)
        np.testing.assert_allclose(cons.C_ddot(q, q_dot, q_ddot, t), 0, atol=1e-13)
        assert mech.degrees_of_freedom(q, t).dof == 0
        # and the driver row is sin(phi - f): off by a small angle, it reads that angle
        q_off = np.r_[q[:3], rot.axis_angle_to_euler_parameters(axis, 3.0 * t + 1e-3)]
        row = mech.equation_names.index("rotation_driver(ground, b).driver")
        np.testing.assert_allclose(cons(q_off, t)[row], np.sin(1e-3), rtol=1e-9)


# --------------------------------------------------------------------------------------------
# the spatial slider-crank over a turn


SP = dict(crank=0.1, rod=0.3, offset=0.1)
SP_OMEGA = 2.0
SP_TIMES = np.linspace(0.0, 2 * np.pi / SP_OMEGA, 121)


@pytest.fixture(scope="module")
def spatial_turn():
    m = models.spatial_slider_crank(**SP, omega=SP_OMEGA)
    return m, jaxmb.kinematic_analysis(m.constraints, m.q0, SP_TIMES, m.params)


def _slider_x(t):
    a, L, h = SP["crank"], SP["rod"], SP["offset"]
    th = SP_OMEGA * t
    return a * jnp.cos(th) + jnp.sqrt(L**2 - h**2 - (a * jnp.sin(th)) ** 2)


def test_spatial_slider_crank_matches_closed_form(spatial_turn):
    m, res = spatial_turn
    assert m.constraints(m.q0, 0.0, m.params).shape == (21,)
    assert np.all(np.asarray(res.status) == jaxmb.Status.CONVERGED) and int(res.lock_index) == -1
    names = m.coordinate_names
    i = names.index("x_slider")
    t = jnp.asarray(SP_TIMES)

    def vel(t):
        return jax.jvp(_slider_x, (t,), (jnp.ones_like(t),))[1]

    v = jax.vmap(vel)(t)
    a = jax.vmap(lambda t: jax.jvp(vel, (t,), (jnp.ones_like(t),))[1])(t)
    np.testing.assert_allclose(res.q[:, i], jax.vmap(_slider_x)(t), atol=1e-9)
    np.testing.assert_allclose(res.q_dot[:, i], v, atol=1e-9)
    np.testing.assert_allclose(res.q_ddot[:, i], a, atol=1e-9)
    ref = models.spatial_slider_crank_closed_form(SP_OMEGA * SP_TIMES, **SP)
    q = np.asarray(res.q)
    for body in range(3):
        sl = slice(7 * body, 7 * body + 3)
        np.testing.assert_allclose(q[:, sl], ref[:, sl], atol=1e-9)
        R, R_ref = _A(q[:, 7 * body + 3:7 * body + 7]), _A(ref[:, 7 * body + 3:7 * body + 7])
        np.testing.assert_allclose(R, R_ref, atol=1e-9)


def test_spatial_angular_velocity_follows_the_driver(spatial_turn):
    m, res = spatial_turn
    p, p_dot, p_ddot = (np.asarray(x)[:, 3:7] for x in (res.q, res.q_dot, res.q_ddot))
    w = rot.angular_velocity(p, p_dot)
    np.testing.assert_allclose(w, np.tile([0.0, 0.0, SP_OMEGA], (len(SP_TIMES), 1)), atol=1e-12)
    w_body = rot.angular_velocity(p, p_dot, frame="body")
    np.testing.assert_allclose(w_body[:, 2], SP_OMEGA, atol=1e-12)
    # angular acceleration 2 E(p) p_ddot vanishes for a constant-rate driver
    alpha = 2 * np.einsum("tij,tj->ti", np.asarray(rot.e_matrix(p)), p_ddot)
    np.testing.assert_allclose(alpha, 0, atol=1e-11)
    # the slider translates: no angular velocity
    ps = np.asarray(res.q)[:, 17:21], np.asarray(res.q_dot)[:, 17:21]
    np.testing.assert_allclose(rot.angular_velocity(*ps), 0, atol=1e-12)


def test_spatial_normalisation_held_to_rounding(spatial_turn):
    _, res = spatial_turn
    q, v, a = (np.asarray(x).reshape(len(SP_TIMES), 3, 7)[..., 3:]
               for x in (res.q, res.q_dot, res.q_ddot))
    # to the Newton tolerance, 10 eps times the size of the terms of C
    np.testing.assert_allclose(np.sum(q * q, -1), 1.0, rtol=0, atol=5e-15)
    np.testing.assert_allclose(np.sum(q * v, -1), 0.0, atol=1e-14)           # d/dt p.p = 0
    np.testing.assert_allclose(np.sum(q * a + v * v, -1), 0.0, atol=1e-13)   # d2/dt2 p.p = 0


def test_spatial_model_rejects_a_rod_too_short():
    with pytest.raises(ValueError, match="full crank turn"):
        models.spatial_slider_crank(crank=0.2, rod=0.2, offset=0.1)


# --------------------------------------------------------------------------------------------
# parameters, guesses, models, errors


def test_params_are_differentiable_through_the_geometry():
    mech = Mechanism("planar")
    b = mech.add_body("b", x=0.5)
    mech.add(planar.revolute(mech.ground, b, (0, 0), (-param("L") / 2, 0)),
             planar.angle_driver(b, 0.3))
    cons = mech.constraints

    def tip_x(L):
        sol = jaxmb.solve(cons, jnp.array([0.5, 0.0, 0.0]), 0.0, {"L": L})
        return sol.q[0]

    np.testing.assert_allclose(jax.grad(tip_x)(1.0), np.cos(0.3) / 2, atol=1e-12)
    expr = 2 * param("L") - 1 + param("L") ** 2 / param("L") * (-1)
    assert float(expr({"L": 3.0})) == pytest.approx(2.0)
    assert "params['L']" in repr(expr)


def test_model_from_mechanism_and_guesses():
    mech = Mechanism("spatial", name="pendulum")
    link = mech.add_body("link", z=-0.5, A=_about([1, 0, 0], 0.1))
    mech.add(spatial.revolute(mech.ground, link, (0, 0, 0), (0, 0, 0.5), axis_i=(1, 0, 0)),
             spatial.rotation_driver(mech.ground, link, lambda t: t, axis_i=(1, 0, 0),
                                     ref_i=(0, 0, -1)))
    mech.set_guess(link, y=0.01)
    q0 = mech.initial_guess()
    assert q0.shape == (7,) and q0[1] == 0.01
    np.testing.assert_allclose(np.linalg.norm(q0[3:]), 1.0)
    model = mech.to_model(description="a pendulum")
    assert model.coordinate_names[:4] == ("x_link", "y_link", "z_link", "e0_link")
    assert model.description == "a pendulum" and model.params is None
    assert mech.index("e3_link") == 6
    sol = jaxmb.solve(model.constraints, model.q0, 0.0)
    assert sol.ok
    np.testing.assert_allclose(sol.q[:3], [0.0, 0.0, -0.5], atol=1e-13)
    assert mech.equation_names[-1] == "normalisation(link)"
    assert mech.constraints is mech.constraints  # cached: jit caches hold


def test_structural_errors():
    planar_mech = Mechanism("planar")
    a = planar_mech.add_body("a")
    spatial_mech = Mechanism("spatial")
    s = spatial_mech.add_body("s")
    with pytest.raises(ValueError, match="already exists"):
        planar_mech.add_body("a")
    with pytest.raises(ValueError, match="joins planar bodies, but 's' is spatial"):
        planar.revolute(a, s)
    with pytest.raises(ValueError, match="different mechanisms"):
        planar.revolute(a, Mechanism("planar").add_body("b"))
    with pytest.raises(ValueError, match="two different bodies"):
        planar.revolute(a, a)
    with pytest.raises(ValueError, match=r"s_i must have shape \(2,\)"):
        planar.revolute(a, planar_mech.ground, (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="nonzero"):
        planar.point_on_line(a, planar_mech.ground, axis_i=(0.0, 0.0))
    with pytest.raises(ValueError, match="coordinate must be one of"):
        planar.coordinate_driver(a, "z", 1.0)
    with pytest.raises(ValueError, match="the ground does not move"):
        planar.angle_driver(planar_mech.ground, 1.0)
    with pytest.raises(TypeError, match="driver function must take"):
        planar.angle_driver(a, lambda: 1.0)
    with pytest.raises(ValueError, match="spatial joint; this mechanism is planar"):
        planar_mech.add(spatial.spherical(s, spatial_mech.ground))
    with pytest.raises(ValueError, match="planar bodies take x, y and theta"):
        planar_mech.add_body("c", z=1.0)
    with pytest.raises(ValueError, match="kind must be one of"):
        Mechanism("3d")
    with pytest.raises(ValueError, match=r"q must have shape \(3,\)"):
        planar_mech.add(planar.angle_driver(a, 0.0)).constraints(np.zeros(4))
    b = Mechanism("planar")
    c = b.add_body("c")
    b.add(planar.revolute(c, b.ground, (-param("L"), 0.0), (0, 0)))
    with pytest.raises(ValueError, match=r"params\['L'\], but params is None"):
        b.constraints(np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="has no entry 'L'"):
        b.constraints(np.zeros(3), 0.0, {"M": 1.0})


def _joint_by_joint(mech, q, t, params):
    """C of a mechanism evaluated one joint at a time from each joint's own fn (no blocks)."""
    as_frame = spatial.as_frame
    q = jnp.asarray(q)
    rows = []
    for j in mech.joints:
        coords = []
        for b in j.bodies:
            qb = b.coordinates(q)
            coords.append(as_frame(qb) if mech.kind == "spatial" else qb)
        rows.append(jnp.reshape(j.fn(tuple(coords), t, params, q.dtype), (-1,)))
    if mech.kind == "spatial":
        ps = jnp.reshape(q, (-1, 7))[:, 3:]
        rows.append(jnp.sum(ps * ps, axis=1) - 1.0)
    return jnp.concatenate(rows)


def _mass_matrix_by_body(mech, q, params):
    """M body by body: diag(m, m, I) planar; m I_3 and 4 G^T J G spatial (Haug)."""
    blocks = []
    for b in mech.bodies:
        m = float(b.mass(params, np.float64))
        if mech.kind == "planar":
            blocks.append(np.diag([m, m, float(b.inertia(params, np.float64))]))
        else:
            G = np.asarray(rot.g_matrix(np.asarray(q)[b.offset + 3:b.offset + 7]))
            J = np.asarray(b.inertia(params, np.float64))
            block = np.zeros((7, 7))
            block[:3, :3] = m * np.eye(3)
            block[3:, 3:] = 4.0 * G.T @ J @ G
            blocks.append(block)
    n = sum(x.shape[0] for x in blocks)
    M = np.zeros((n, n))
    k = 0
    for x in blocks:
        M[k:k + x.shape[0], k:k + x.shape[0]] = x
        k += x.shape[0]
    return M


@pytest.mark.parametrize("name", ["bricard", "flyball_governor", "slider_crank_built",
                                  "n_four_bar", "spatial_slider_crank"])
def test_vectorised_blocks_equal_the_joints_one_by_one(name, rng):
    """A mechanism evaluates joints of one kind as one vectorised block; C equals each
    joint's own equations stacked, M the body-by-body formula, at configurations off the
    constraints; the ground keeps C_q's zeros (the pattern of a slide along its x axis)."""
    model = getattr(jaxmb.models, name)()
    mech = model.mechanism
    blocks = jax.jit(lambda q: mech(q, 0.7, model.params))
    one_by_one = jax.jit(lambda q: _joint_by_joint(mech, q, 0.7, model.params))
    mass = jax.jit(lambda q: mech.mass_matrix(q, model.params))
    for _ in range(3):
        q = np.asarray(model.q0) + 0.3 * rng.normal(size=model.q0.shape)
        np.testing.assert_allclose(np.asarray(blocks(q)), np.asarray(one_by_one(q)),
                                   rtol=1e-13, atol=1e-13)
        if mech.has_mass:
            np.testing.assert_allclose(np.asarray(mass(q)),
                                       _mass_matrix_by_body(mech, q, model.params),
                                       rtol=1e-13, atol=1e-13)
    if name == "slider_crank_built":  # translational(ground, slider) along x: no x3 in row 6
        pattern = np.asarray(jaxmb.solvers.structure(mech.constraints, model.q0, 0.0,
                                                     model.params).pattern)
        assert not pattern[6, 6] and pattern[6, 7]


def test_geometric_joints_made_by_hand_join_a_block():
    """Joints a user makes with geometric_joint (one rows function, several joints) give the
    equations they say."""
    def rows(coords, geo, dtype):  # point s of body i at the height h (one row)
        (qb,), (s, h) = coords, geo
        return jnp.stack([planar.point(qb, s)[1] - h])

    mech = Mechanism("planar")
    a, b = mech.add_body("a"), mech.add_body("b")
    for body, s, h in ((a, (0.5, 0.0), 1.0), (b, (0.0, 0.2), -2.0)):
        mech.add(geometric_joint(f"height({body.name})", (body,), rows,
                                 (lambda p, d, s=s: np.asarray(s, d),
                                  lambda p, d, h=h: np.asarray(h, d)),
                                 ("y",), "planar"))
    q = np.array([0.1, 0.2, 0.3, -0.4, 0.5, 0.6])
    want = [0.2 + 0.5 * np.sin(0.3) - 1.0, 0.5 + 0.2 * np.cos(0.6) + 2.0]
    np.testing.assert_allclose(np.asarray(mech(q)), want, rtol=1e-14)
    assert mech.joints[0].batch[0] is mech.joints[1].batch[0]
