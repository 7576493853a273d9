"""The four tasks of the seed assignment, each against an independent reference.

Tasks 1-2: scipy.spatial.transform.Rotation. Task 3: sympy. Task 4: a plain NumPy Newton loop
with a hand-written Jacobian. The corrected values (docs/seed.md) are checked too.
"""

import numpy as np
import pytest
import sympy as sp
from scipy.spatial.transform import Rotation

import jaxmb
from jaxmb import rotations as rot

TOL64 = 1e-12  # float64: agreement to rounding of a few operations


def test_task1_zxz_matrix_matches_scipy_and_seed():
    angles = np.deg2rad([45.0, 45.0, 45.0])
    A = np.asarray(rot.euler_to_matrix(angles, seq="ZXZ"))
    ref = Rotation.from_euler("ZXZ", angles).as_matrix()
    np.testing.assert_allclose(A, ref, atol=TOL64)
    seed = np.array([[0.1464, -0.8536, 0.5], [0.8536, -0.1464, -0.5], [0.5, 0.5, 0.7071]])
    np.testing.assert_allclose(A, seed, atol=5e-5)  # the report prints 4 decimals


def test_task2_euler_angles_and_parameters():
    ref = Rotation.from_rotvec([0.0, np.pi / 6, 0.0])
    p = np.asarray(rot.axis_angle_to_euler_parameters(np.array([0.0, 1.0, 0.0]), np.pi / 6))
    x, y, z, w = ref.as_quat()  # scipy: scalar last
    np.testing.assert_allclose(p, [w, x, y, z], atol=TOL64)
    np.testing.assert_allclose(p, [np.cos(np.pi / 12), 0, np.sin(np.pi / 12), 0], atol=TOL64)
    np.testing.assert_allclose(p[[0, 2]], [0.96593, 0.25882], atol=5e-6)  # the corrected value

    A = np.asarray(rot.euler_parameters_to_matrix(p))
    np.testing.assert_allclose(A, ref.as_matrix(), atol=TOL64)
    angles = np.asarray(rot.matrix_to_euler(A, seq="ZXZ"))
    np.testing.assert_allclose(angles, [np.pi / 2, np.pi / 6, -np.pi / 2], atol=1e-10)
    np.testing.assert_allclose(angles, ref.as_euler("ZXZ"), atol=1e-10)
    np.testing.assert_allclose(np.asarray(rot.matrix_to_euler_parameters(A)), p, atol=TOL64)


@pytest.fixture(scope="module")
def task3_sympy():
    x, y, z, p1, p2, p3, t = sp.symbols("x y z phi1 phi2 phi3 t", real=True)
    q = sp.Matrix([x, y, z, p1, p2, p3])
    C = sp.Matrix([
        x**2 + y + sp.sqrt(z) + sp.sin(p1),
        x * y + x * z + y * sp.sin(p3) + t**3,
        sp.sin(p2) + x**sp.Rational(3, 2) + t,
    ])
    qd = sp.Matrix(sp.symbols("xd yd zd p1d p2d p3d", real=True))
    qdd = sp.Matrix(sp.symbols("xdd ydd zdd p1dd p2dd p3dd", real=True))
    Cq = C.jacobian(q)
    Ct = C.diff(t)
    c_dot = Cq * qd + Ct
    c_ddot = Cq * qdd + (Cq * qd).jacobian(q) * qd + 2 * Ct.jacobian(q) * qd + Ct.diff(t)
    args = (list(q), list(qd), list(qdd), t)
    return sp.lambdify(args, c_dot, "numpy"), sp.lambdify(args, c_ddot, "numpy")


def test_task3_total_derivatives_match_sympy_and_corrected_closed_form(task3_sympy, rng):
    f_dot, f_ddot = task3_sympy
    cons = jaxmb.models.seed_task3().constraints
    for _ in range(20):
        q = rng.uniform(-1.5, 1.5, 6)
        q[[0, 2]] = rng.uniform(0.1, 3.0, 2)  # domain: x >= 0, z > 0
        qd, qdd = rng.normal(size=6), rng.normal(size=6)
        t = rng.uniform(-2, 2)
        ref_dot = np.asarray(f_dot(q, qd, qdd, t), float).ravel()
        ref_ddot = np.asarray(f_ddot(q, qd, qdd, t), float).ravel()
        got_dot = np.asarray(cons.C_dot(q, qd, t))
        got_ddot = np.asarray(cons.C_ddot(q, qd, qdd, t))
        np.testing.assert_allclose(got_dot, ref_dot, rtol=TOL64, atol=TOL64)
        np.testing.assert_allclose(got_ddot, ref_ddot, rtol=TOL64, atol=TOL64)
        closed_dot, closed_ddot = jaxmb.models.seed_task3_closed_form(q, qd, qdd, t)
        np.testing.assert_allclose(closed_dot, ref_dot, rtol=TOL64, atol=TOL64)
        np.testing.assert_allclose(closed_ddot, ref_ddot, rtol=TOL64, atol=TOL64)


def _numpy_newton_task4(q0, c=3.0, h=4.0, tol=1e-12, max_iter=50):
    q = np.array(q0, float)
    for k in range(max_iter + 1):
        r, phi = q
        C = np.array([c**2 + h**2 - r**2, c * np.tan(phi) - h])
        if np.max(np.abs(C)) <= tol:
            return q, k
        J = np.array([[-2 * r, 0.0], [0.0, c / np.cos(phi) ** 2]])
        q = q - np.linalg.solve(J, C)
    raise AssertionError("reference Newton did not converge")


def test_task4_matches_plain_numpy_newton():
    m = jaxmb.models.seed_task4()
    ref_q, ref_k = _numpy_newton_task4(m.q0)
    sol = jaxmb.solve(m.constraints, m.q0, params=m.params, atol=1e-12, rtol=0.0)
    assert int(sol.status) == jaxmb.Status.CONVERGED
    assert int(sol.steps) == ref_k == 5  # 5 iterations to 1e-12
    np.testing.assert_allclose(np.asarray(sol.q), ref_q, atol=TOL64)
    np.testing.assert_allclose(np.asarray(sol.q), [5.0, np.arctan(4 / 3)], atol=TOL64)
    # default tolerances reach the same point
    sol = jaxmb.solve(m.constraints, m.q0, params=m.params)
    assert bool(sol.ok)
    np.testing.assert_allclose(np.asarray(sol.q), [5.0, 0.927295218], atol=1e-9)


def test_task4_batch_finds_all_four_solutions():
    m = jaxmb.models.seed_task4()
    rng = np.random.default_rng(0)
    q0s = np.column_stack([rng.uniform(-10, 10, 2000), rng.uniform(-np.pi, np.pi, 2000)])
    sols = jaxmb.solve_batch(m.constraints, q0s, params=m.params)
    configs, counts = jaxmb.unique_solutions(sols, atol=1e-6, angles=[1])
    a = np.arctan(4 / 3)
    exact = np.array([[5, a], [-5, a], [5, a - np.pi], [-5, a - np.pi]])
    assert len(counts) == 4
    assert counts.sum() == int(np.sum(np.asarray(sols.ok)))
    for e in exact:
        assert np.min(np.max(np.abs(configs - e), axis=1)) < 1e-9
    # every converged guess satisfies C = 0 in its own right
    C = np.asarray([m.constraints(q, 0.0, m.params) for q in np.asarray(sols.q)[:50]])
    assert np.max(np.abs(C)) < 1e-10
