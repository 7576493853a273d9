"""Newton-Raphson: statuses, batches, non-square systems, dtypes and implicit gradients."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmb
from jaxmb import Status
from jaxmb.models import four_bar_closed_form, slider_crank_closed_form

TOL64 = 1e-10  # float64 solutions: a few hundred ulps of O(1) coordinates


def cubic(q, t):
    # x^3 - 2x + 2: real root near -1.7693; Newton from 0 cycles 0 -> 1 -> 0 exactly.
    return jnp.stack([q[0] ** 3 - 2 * q[0] + 2])


CUBIC_ROOT = -1.7692923542386314


def sqrt_sys(q, t):
    # Defined only for q >= 0; root at q = 4.
    return jnp.stack([jnp.sqrt(q[0]) - 2.0])


def _assert_good_unaffected(fn, good, sols_batch, params=None, method="auto"):
    """Each good guess's batched result equals its own single solve."""
    for i, q0 in good:
        single = jaxmb.solve(fn, q0, params=params, method=method)
        assert int(sols_batch.status[i]) == int(single.status)
        np.testing.assert_array_equal(np.asarray(sols_batch.q[i]), np.asarray(single.q))
        assert int(sols_batch.steps[i]) == int(single.steps)


def test_max_iterations_in_a_batch_of_good_guesses():
    q0s = np.array([[-2.0], [0.0], [-1.5], [-3.0]])  # 0.0 cycles forever
    sols = jaxmb.solve_batch(cubic, q0s, max_steps=30, method="newton")
    status = np.asarray(sols.status)
    assert status[1] == Status.MAX_STEPS
    assert int(sols.steps[1]) == 30
    assert np.isfinite(np.asarray(sols.q[1])).all()
    for i in (0, 2, 3):
        assert status[i] == Status.CONVERGED
        np.testing.assert_allclose(np.asarray(sols.q[i]), [CUBIC_ROOT], atol=TOL64)
    _assert_good_unaffected(cubic, [(i, q0s[i]) for i in (0, 2, 3)], sols, method="newton")


def test_nonfinite_q0_and_out_of_domain_guess():
    q0s = np.array([[3.0], [np.nan], [-1.0], [np.inf], [9.0]])
    sols = jaxmb.solve_batch(sqrt_sys, q0s)
    status = np.asarray(sols.status)
    assert list(status) == [Status.CONVERGED, Status.NONFINITE, Status.NONFINITE,
                            Status.NONFINITE, Status.CONVERGED]
    assert not np.asarray(sols.ok)[[1, 2, 3]].any()
    # the out-of-domain guess keeps its last finite iterate (here q0 itself)
    assert float(sols.q[2, 0]) == -1.0
    assert np.isinf(float(sols.residual_norm[2]))
    np.testing.assert_allclose(np.asarray(sols.q[[0, 4], 0]), [4.0, 4.0], atol=TOL64)
    _assert_good_unaffected(sqrt_sys, [(0, q0s[0]), (4, q0s[4])], sols)


def test_newton_step_into_the_undefined_region_is_nonfinite():
    sol = jaxmb.solve(sqrt_sys, jnp.array([400.0]), method="newton")
    # 400 -> 400 - (20 - 2) * 2 * 20 = -320: outside the domain, so C is NaN there
    assert int(sol.status) == Status.NONFINITE
    assert float(sol.q[0]) == 400.0  # the last iterate where C and C_q were finite
    assert float(sol.residual_norm) == pytest.approx(18.0)
    # the default hands such a guess to Levenberg-Marquardt, whose damped steps stay inside
    sol = jaxmb.solve(sqrt_sys, jnp.array([400.0]))
    assert int(sol.status) == Status.CONVERGED
    np.testing.assert_allclose(np.asarray(sol.q), [4.0], atol=1e-12)


def test_singular_jacobian_in_a_batch():
    m = jaxmb.models.seed_task4()
    q0s = np.array([[4.0, np.pi / 4], [0.0, 0.5], [-3.0, -2.0]])  # r = 0: C_q row 1 is zero
    sols = jaxmb.solve_batch(m.constraints, q0s, params=m.params, method="newton")
    status = np.asarray(sols.status)
    assert status[1] == Status.SINGULAR_JACOBIAN
    np.testing.assert_array_equal(np.asarray(sols.q[1]), q0s[1])
    assert status[0] == status[2] == Status.CONVERGED
    _assert_good_unaffected(m.constraints, [(0, q0s[0]), (2, q0s[2])], sols, m.params,
                            method="newton")
    # r = 0 is a maximum of |c^2 + h^2 - r^2| along r: the gradient of |C|^2 has no r part
    # there, so the globalised method stops on that line, but at no minimum: C_q is singular
    auto = jaxmb.solve_batch(m.constraints, q0s, params=m.params)
    assert list(np.asarray(auto.status)) == [Status.CONVERGED, Status.SINGULAR_JACOBIAN,
                                             Status.CONVERGED]
    assert float(auto.q[1, 0]) == 0.0


def test_badly_scaled_regular_jacobian_is_not_singular():
    # One equation in micro-units, one in mega-units: regular, only badly scaled.
    f = lambda q, t: jnp.stack([1e-9 * (q[0] - 1.0), 1e9 * (q[1] - 2.0)])  # noqa: E731
    sol = jaxmb.solve(f, jnp.zeros(2), atol=0.0)
    assert int(sol.status) == Status.CONVERGED
    np.testing.assert_allclose(np.asarray(sol.q), [1.0, 2.0], atol=1e-12)


def test_zero_iterations_when_q0_solves():
    m = jaxmb.models.slider_crank()
    sol = jaxmb.solve(m.constraints, m.q0, 0.0, m.params)
    assert int(sol.status) == Status.CONVERGED and int(sol.steps) == 0


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_dtypes_converge_to_their_own_accuracy(dtype):
    m = jaxmb.models.seed_task4()
    sol = jaxmb.solve(m.constraints, jnp.asarray(m.q0, dtype), params=m.params)
    assert sol.q.dtype == dtype
    assert sol.residual_norm.dtype == dtype
    assert int(sol.status) == Status.CONVERGED
    eps = float(jnp.finfo(dtype).eps)
    np.testing.assert_allclose(np.asarray(sol.q, np.float64), [5.0, np.arctan(4 / 3)],
                               rtol=0, atol=100 * eps)
    atol, rtol = jaxmb.default_tolerances(dtype)
    assert atol == pytest.approx(10 * eps)


def test_float32_batch_converges():
    m = jaxmb.models.seed_task4()
    rng = np.random.default_rng(3)
    q0s = np.column_stack([rng.uniform(1, 10, 500), rng.uniform(0.2, 1.3, 500)]).astype(np.float32)
    sols = jaxmb.solve_batch(m.constraints, q0s, params=m.params)
    assert sols.q.dtype == jnp.float32
    ok = np.asarray(sols.ok)
    assert ok.mean() > 0.95
    np.testing.assert_allclose(np.abs(np.asarray(sols.q)[ok, 0]), 5.0, atol=1e-5)


def test_four_bar_both_assembly_modes_from_random_guesses():
    m = jaxmb.models.four_bar()
    t = 0.4
    theta = m.params["theta0"] + m.params["omega"] * t
    lengths = [m.params[k] for k in ("crank", "coupler", "rocker", "ground")]
    exact = {mode: four_bar_closed_form(theta, *lengths, mode=mode) for mode in ("open", "crossed")}
    rng = np.random.default_rng(7)
    q0s = rng.uniform(-4, 4, (4000, 9))
    sols = jaxmb.solve_batch(m.constraints, q0s, t, m.params, method="newton", damped=True)
    assert np.asarray(sols.ok).mean() > 0.8
    configs, counts = jaxmb.unique_solutions(sols, atol=1e-6, angles=[2, 5, 8])
    assert len(counts) == 2
    wrap = lambda d: np.where(np.arange(9) % 3 == 2, (d + np.pi) % (2 * np.pi) - np.pi, d)  # noqa: E731
    for mode, q_exact in exact.items():
        err = [np.max(np.abs(wrap(c - q_exact))) for c in configs]
        assert min(err) < TOL64, mode
    assert np.all(counts > 0.3 * counts.sum())


def test_redundant_four_bar_solves_by_least_squares():
    m = jaxmb.models.four_bar(redundant=True)
    assert m.constraints(m.q0, 0.0, m.params).shape == (10,)
    assert tuple(jaxmb.degrees_of_freedom(m.constraints, m.q0, 0.0, m.params)) == (0, 9, 1)
    t = 0.7
    exact = four_bar_closed_form(m.params["theta0"] + t, 1.0, 3.0, 2.5, 3.0)
    rng = np.random.default_rng(1)
    q0s = exact + 0.1 * rng.normal(size=(64, 9))
    sols = jaxmb.solve_batch(m.constraints, q0s, t, m.params)
    assert np.asarray(sols.ok).all()
    np.testing.assert_allclose(np.asarray(sols.q), np.broadcast_to(exact, (64, 9)), atol=TOL64)


def test_underdetermined_system_takes_minimum_norm_steps():
    circle = lambda q, t: jnp.stack([q[0] ** 2 + q[1] ** 2 - 1.0])  # noqa: E731
    sol = jaxmb.solve(circle, jnp.array([2.0, 0.0]))
    assert int(sol.status) == Status.CONVERGED
    np.testing.assert_allclose(np.asarray(sol.q), [1.0, 0.0], atol=1e-12)
    sol = jaxmb.solve(circle, jnp.array([0.6, 0.8]) * 3)
    np.testing.assert_allclose(np.asarray(sol.q), [0.6, 0.8], atol=1e-12)  # radial projection


def test_inconsistent_rank_deficient_system_is_singular():
    f = lambda q, t: jnp.stack([q[0] + q[1] - 1.0, q[0] + q[1] - 2.0, q[0] - q[1]])  # noqa: E731
    # m = 3 > n = 2, rank 2: least squares fits but never zeroes C -> not converged
    sol = jaxmb.solve(f, jnp.zeros(2), max_steps=5)
    assert int(sol.status) != Status.CONVERGED
    g = lambda q, t: jnp.stack([q[0] + q[1] - 1.0, q[0] + q[1] - 2.0])  # noqa: E731
    sol = jaxmb.solve(g, jnp.zeros(2), method="newton")
    assert int(sol.status) == Status.SINGULAR_JACOBIAN
    # the least-squares point of two parallel lines is a minimum of |C| that is not a root
    assert int(jaxmb.solve(g, jnp.zeros(2)).status) == Status.LOCAL_MINIMUM


def test_damped_newton_rescues_the_cubic_cycle():
    plain = jaxmb.solve(cubic, jnp.array([0.0]), max_steps=50, method="newton")
    damped = jaxmb.solve(cubic, jnp.array([0.0]), max_steps=50, method="newton", damped=True)
    assert int(plain.status) == Status.MAX_STEPS
    assert int(damped.status) == Status.CONVERGED
    np.testing.assert_allclose(np.asarray(damped.q), [CUBIC_ROOT], atol=TOL64)


# ---------------------------------------------------------------------------------- gradients


def _x3_of_rod(rod, t=0.3):
    m = jaxmb.models.slider_crank()
    params = dict(m.params, rod=rod)
    return jaxmb.solve(m.constraints, m.q0, t, params).q[6]


def test_gradient_wrt_link_length_matches_closed_form_and_fd():
    m = jaxmb.models.slider_crank()
    rod, crank, t = 0.5, m.params["crank"], 0.3
    theta = m.params["omega"] * t
    closed = rod / np.sqrt(rod**2 - (crank * np.sin(theta)) ** 2)
    g = float(jax.grad(_x3_of_rod)(rod))
    np.testing.assert_allclose(g, closed, rtol=1e-10)
    h = 1e-6
    fd = (float(_x3_of_rod(rod + h)) - float(_x3_of_rod(rod - h))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-7)
    # forward mode agrees, and the full Jacobian dq/drod matches the closed form's derivative
    jac = jax.jacfwd(lambda r: jaxmb.solve(m.constraints, m.q0, t, dict(m.params, rod=r)).q)(rod)
    fd_q = (slider_crank_closed_form(theta, crank, rod + h)
            - slider_crank_closed_form(theta, crank, rod - h)) / (2 * h)
    np.testing.assert_allclose(np.asarray(jac), fd_q, atol=1e-7)


def test_gradient_wrt_time_is_the_velocity():
    m = jaxmb.models.slider_crank()
    t = 0.3
    dq_dt = jax.jacfwd(lambda t_: jaxmb.solve(m.constraints, m.q0, t_, m.params).q)(t)
    h = 1e-6
    theta = lambda tt: m.params["omega"] * tt  # noqa: E731
    fd = (slider_crank_closed_form(theta(t + h), 0.2, 0.5)
          - slider_crank_closed_form(theta(t - h), 0.2, 0.5)) / (2 * h)
    np.testing.assert_allclose(np.asarray(dq_dt), fd, atol=1e-7)


def test_gradient_of_redundant_system_and_under_vmap():
    m = jaxmb.models.four_bar(redundant=True)

    def rocker_angle(crank):
        return jaxmb.solve(m.constraints, m.q0, 0.2, dict(m.params, crank=crank)).q[8]

    g = jax.vmap(jax.grad(rocker_angle))(jnp.array([0.9, 1.0, 1.1]))
    for c, gi in zip([0.9, 1.0, 1.1], np.asarray(g), strict=True):
        h = 1e-6
        th = m.params["theta0"] + 0.2
        fd = (four_bar_closed_form(th, c + h, 3.0, 2.5, 3.0)[8]
              - four_bar_closed_form(th, c - h, 3.0, 2.5, 3.0)[8]) / (2 * h)
        np.testing.assert_allclose(gi, fd, rtol=1e-6)


def test_gradient_of_seed_task4_closed_form():
    m = jaxmb.models.seed_task4()
    grad = jax.grad(lambda p: jaxmb.solve(m.constraints, m.q0, params=p).q[1])(m.params)
    # phi = atan(h / c): dphi/dc = -h / (c^2 + h^2), dphi/dh = c / (c^2 + h^2)
    np.testing.assert_allclose(float(grad["c"]), -4 / 25, rtol=1e-12)
    np.testing.assert_allclose(float(grad["h"]), 3 / 25, rtol=1e-12)


# ---------------------------------------------------------------- transformations from user code


def test_solve_inside_user_jit_and_vmap():
    m = jaxmb.models.seed_task4()

    @jax.jit
    def solve_for(c):
        return jaxmb.solve(m.constraints, m.q0, params={"c": c, "h": 4.0})

    sol = solve_for(3.0)
    np.testing.assert_allclose(np.asarray(sol.q), [5.0, np.arctan(4 / 3)], atol=1e-12)
    cs = jnp.array([3.0, 6.0, 1.0])
    sols = jax.vmap(solve_for)(cs)
    np.testing.assert_allclose(np.asarray(sols.q[:, 0]), np.sqrt(np.asarray(cs) ** 2 + 16),
                               atol=1e-12)
    q0s = jnp.array([[4.0, 0.7], [6.0, 1.0]])
    sols = jax.jit(jax.vmap(lambda q0: jaxmb.solve(m.constraints, q0, params=m.params)))(q0s)
    assert np.asarray(sols.ok).all()
    batch = jaxmb.solve_batch(m.constraints, q0s, params=m.params)
    np.testing.assert_allclose(np.asarray(batch.q), np.asarray(sols.q), atol=1e-14)


def test_solution_is_a_pytree_and_summary_reads_well():
    q0s = np.array([[-2.0], [0.0], [-1.0]])
    sols = jaxmb.solve_batch(cubic, q0s, max_steps=20, method="newton")
    leaves = jax.tree_util.tree_leaves(sols)
    assert len(leaves) == 5 and all(leaf.shape[0] == 3 for leaf in leaves)
    text = sols.summary()
    assert "2 of 3 solves converged" in text
    assert "1 MAX_STEPS" in text and "max_steps" in text


def test_every_status_says_what_to_do():
    hints = {Status.CONVERGED: "within", Status.MAX_STEPS: "raise max_steps",
             Status.SINGULAR_JACOBIAN: "degrees_of_freedom", Status.NONFINITE: "domain",
             Status.LOCAL_MINIMUM: "other guesses"}
    assert set(hints) == set(Status)
    for status, hint in hints.items():
        assert hint in status.message, status


def test_unique_solutions_treats_angles_modulo_two_pi():
    sols = jaxmb.Solution(
        q=np.array([[1.0, 0.5], [1.0, 0.5 + 2 * np.pi], [1.0, np.pi - 1e-9], [1.0, -np.pi + 1e-9],
                    [2.0, 0.5], [7.0, 7.0]]),
        status=np.array([0, 0, 0, 0, 0, 3]), steps=np.zeros(6), residual_norm=np.zeros(6),
        step_norm=np.zeros(6))
    configs, counts = jaxmb.unique_solutions(sols, atol=1e-6, angles=[1])
    assert sorted(counts.tolist()) == [1, 2, 2]
    configs, counts = jaxmb.unique_solutions(sols, atol=1e-6)
    assert sorted(counts.tolist()) == [1, 1, 1, 1, 1]  # without angles nothing wraps
    with pytest.raises(ValueError, match="angles must index"):
        jaxmb.unique_solutions(sols, angles=[5])


def test_bad_arguments_raise_clear_errors():
    m = jaxmb.models.seed_task4()
    with pytest.raises(ValueError, match=r"q0 must be a 1-D array of shape \(n,\)"):
        jaxmb.solve(m.constraints, np.zeros((2, 2)), params=m.params)
    with pytest.raises(ValueError, match=r"q0s must have shape \(B, n\)"):
        jaxmb.solve_batch(m.constraints, np.zeros(2), params=m.params)
    with pytest.raises(ValueError, match="max_steps"):
        jaxmb.solve(m.constraints, m.q0, params=m.params, max_steps=-1)
    with pytest.raises(ValueError, match="atol"):
        jaxmb.solve(m.constraints, m.q0, params=m.params, atol=-1.0)
    with pytest.raises(ValueError, match="t must be a scalar"):
        jaxmb.solve(m.constraints, m.q0, t=np.zeros(3), params=m.params)


# ------------------------------------------------------------------ batching machinery (speed)


def _batch_fields(s):
    return [np.asarray(x) for x in (s.q, s.status, s.steps, s.residual_norm, s.step_norm)]


def test_chunking_and_packing_do_not_change_results():
    m = jaxmb.models.seed_task4()
    rng = np.random.default_rng(11)
    q0s = np.column_stack([rng.uniform(-10, 10, 3001), rng.uniform(-np.pi, np.pi, 3001)])
    q0s[17] = [1e30, 0.5]  # runs to max_steps: forces packing into small chunks
    q0s[18] = [np.nan, 0.5]
    ref = jaxmb.solve_batch(m.constraints, q0s, params=m.params, method="newton")
    assert int(ref.status[17]) == Status.MAX_STEPS
    assert int(ref.status[18]) == Status.NONFINITE
    for chunk in (64, 1000, 4096):
        other = jaxmb.solve_batch(m.constraints, q0s, params=m.params, chunk_size=chunk,
                                  method="newton")
        # statuses and counts exactly; floats to rounding (XLA may vectorise a loop
        # differently for another chunk shape). The last step is a small difference of O(|q|)
        # numbers, so it carries rounding of the size of an ulp of q.
        fields_ref, fields_other = _batch_fields(ref), _batch_fields(other)
        for a, b in zip(fields_ref[:4], fields_other[:4], strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=0)
        q_scale = np.nanmax(np.abs(np.where(np.isfinite(ref.q), ref.q, np.nan)), axis=1)
        np.testing.assert_array_less(np.abs(fields_ref[4] - fields_other[4]),
                                     8 * np.finfo(float).eps * np.maximum(1.0, q_scale) + 1e-300)
    # the same guesses solved one by one through the traced vmap path agree too
    traced = jax.jit(lambda q: jaxmb.solve_batch(m.constraints, q, params=m.params,
                                                 method="newton"))(q0s[:300])
    for a, b in zip(_batch_fields(ref), _batch_fields(traced), strict=True):
        np.testing.assert_allclose(a[:300], b, rtol=1e-12, atol=1e-14)


def test_threads_are_checked():
    m = jaxmb.models.seed_task4()
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="threads"):
            jaxmb.solve_batch(m.constraints, m.q0[None], params=m.params, threads=bad)
    sols = jaxmb.solve_batch(m.constraints, np.tile(m.q0, (100, 1)), params=m.params, threads=8,
                             memory_budget=2**16)
    assert np.all(np.asarray(sols.status) == Status.CONVERGED)


def test_empty_batch_and_one_guess():
    m = jaxmb.models.seed_task4()
    empty = jaxmb.solve_batch(m.constraints, np.zeros((0, 2)), params=m.params)
    assert empty.q.shape == (0, 2) and empty.status.shape == (0,)
    one = jaxmb.solve_batch(m.constraints, m.q0[None], params=m.params)
    np.testing.assert_allclose(np.asarray(one.q[0]), [5.0, np.arctan(4 / 3)], atol=1e-12)


def test_linear_solver_choices_agree():
    m = jaxmb.models.seed_task4()
    a = jaxmb.solve(m.constraints, m.q0, params=m.params, linear_solver="gauss")
    b = jaxmb.solve(m.constraints, m.q0, params=m.params, linear_solver="lu")
    c = jaxmb.solve(m.constraints, m.q0, params=m.params, linear_solver="lstsq")
    for s in (a, b, c):
        np.testing.assert_allclose(np.asarray(s.q), [5.0, np.arctan(4 / 3)], atol=1e-12)
    r = jaxmb.models.four_bar(redundant=True)
    with pytest.raises(ValueError, match="square system"):
        jaxmb.solve(r.constraints, r.q0, 0.0, r.params, linear_solver="lu")
    with pytest.raises(ValueError, match="linear_solver must be"):
        jaxmb.solve(m.constraints, m.q0, params=m.params, linear_solver="qr")
    with pytest.raises(ValueError, match="chunk_size"):
        jaxmb.solve_batch(m.constraints, m.q0[None], params=m.params, chunk_size=0)


def test_progress_callback_sees_every_guess_finish():
    m = jaxmb.models.seed_task4()
    seen = []
    q0s = np.tile(m.q0, (200, 1))
    jaxmb.solve_batch(m.constraints, q0s, params=m.params, chunk_size=64,
                      progress=lambda done, total: seen.append((done, total)))
    assert seen and seen[-1] == (200, 200)
    assert all(t == 200 for _, t in seen)


def test_memory_budget_bounds_the_chunk():
    """A tiny memory budget gives the smallest chunks (64 lanes: one progress report per
    chunk) and the same results as the default."""
    m = jaxmb.models.closed_chain(10)
    rng = np.random.default_rng(2)
    q0s = m.q0 + 0.05 * rng.normal(size=(300, 30))
    reports = []
    small = jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params, memory_budget=1,
                              progress=lambda done, total: reports.append(done))
    big = jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params)
    assert len(reports) >= 300 // 64
    np.testing.assert_allclose(np.asarray(small.q), np.asarray(big.q), rtol=0, atol=1e-14)


@pytest.mark.parametrize("n", [2, 9])  # the unrolled elimination and block steps
def test_overflowing_jacobian_norm_is_nonfinite_not_converged(n):
    """Rows of C_q that sum past the largest float make the relative tolerance infinite: that
    must not pass a residual of 1e308 as converged."""

    def fn(q, t):
        return jnp.concatenate([(1e308 * q[0] + 1e308 * q[1] - 1e308)[None], q[1:] - q[:-1]])

    one = jaxmb.solve(fn, jnp.zeros(n), method="newton")
    many = jaxmb.solve_batch(fn, np.zeros((3, n)), method="newton")
    assert int(one.status) == Status.NONFINITE
    assert list(np.asarray(many.status)) == [Status.NONFINITE] * 3
    # with an absolute tolerance only, the same guess is simply not converged yet
    assert int(jaxmb.solve(fn, jnp.zeros(n), atol=1e-9, rtol=0.0).status) != Status.CONVERGED


def test_float32_batch_converges_and_isolates_a_nan_guess(rng):
    m = jaxmb.models.slider_crank()
    q0s = (m.q0 + 0.05 * rng.normal(size=(300, 9))).astype(np.float32)
    q0s[5] = np.nan
    sols = jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params)
    assert sols.q.dtype == jnp.float32
    status = np.asarray(sols.status)
    assert status[5] == Status.NONFINITE
    assert (np.delete(status, 5) == Status.CONVERGED).all()
    _assert_good_unaffected(m.constraints, [(i, q0s[i]) for i in (0, 1, 299)], sols, m.params)


def test_ninety_coordinates_solve_and_repacking_keeps_counts(rng):
    m = jaxmb.models.closed_chain(30)  # n = 90: the loop back substitution, 64-lane chunks
    q0s = m.q0 + 0.1 * rng.normal(size=(300, 90))
    ref = jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params)
    assert np.asarray(ref.ok).all()
    C = jax.vmap(lambda q: m.constraints(q, 0.0, m.params))(ref.q)
    assert float(jnp.max(jnp.abs(C))) < 1e-12
    # a batch that runs in one chunk to the end against one repacked in many rounds
    one = jaxmb.solve_batch(m.constraints, q0s, 0.0, m.params, chunk_size=512)
    np.testing.assert_array_equal(np.asarray(one.steps), np.asarray(ref.steps))
    np.testing.assert_allclose(np.asarray(one.q), np.asarray(ref.q), rtol=0, atol=1e-13)


# ------------------------------------------------------ constraints that ask for reverse mode


@jax.custom_vjp
def _circle(q, r):
    return jnp.stack([q[0] ** 2 + q[1] ** 2 - r**2, q[1] - 0.5 * q[0]])


def _circle_fwd(q, r):
    return _circle(q, r), (q, r)


def _circle_bwd(res, g):
    q, r = res
    gq = jnp.stack([2 * q[0] * g[0] - 0.5 * g[1], 2 * q[1] * g[0] + g[1]])
    return gq, -2 * r * g[0]


_circle.defvjp(_circle_fwd, _circle_bwd)


def test_a_custom_vjp_constraint_solves_with_reverse_mode():
    """C with a jax.custom_vjp rule cannot be differentiated forward: with jacobian="rev" C_q
    comes from vjps in every solver and in the implicit gradient; the terms that need forward
    mode say so."""
    cons = jaxmb.Constraints(lambda q, t, p: _circle(q, p["r"]), jacobian="rev")
    exact = lambda r: r * np.array([2.0, 1.0]) / np.sqrt(5.0)  # noqa: E731
    params = {"r": 2.0}
    sol = jaxmb.solve(cons, jnp.array([1.5, 0.5]), 0.0, params)
    assert int(sol.status) == Status.CONVERGED
    np.testing.assert_allclose(np.asarray(sol.q), exact(2.0), atol=1e-12)
    q0s = exact(2.0) + 0.3 * np.random.default_rng(0).normal(size=(50, 2))
    for linear_solver in ("auto", "lu"):
        sols = jaxmb.solve_batch(cons, q0s, 0.0, params, linear_solver=linear_solver)
        assert np.asarray(sols.ok).all()
        np.testing.assert_allclose(np.asarray(sols.q), np.broadcast_to(exact(2.0), (50, 2)),
                                   atol=1e-12)
    g = jax.grad(lambda r: jaxmb.solve(cons, jnp.array([1.5, 0.5]), 0.0, {"r": r}).q[0])(2.0)
    np.testing.assert_allclose(float(g), 2.0 / np.sqrt(5.0), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(cons.C_t(sol.q, 0.0, params)), 0.0)  # no t in C
    with pytest.raises(TypeError, match="C_dot of .* needs forward-mode differentiation"):
        cons.C_dot(sol.q, jnp.ones(2), 0.0, params)
    with pytest.raises(TypeError, match="acceleration_rhs .* needs forward-mode"):
        cons.acceleration_rhs(sol.q, jnp.ones(2), 0.0, params)



# ------------------------------------------------------------- one parameter set per guess


def test_solve_batch_with_one_parameter_set_per_guess():
    """Task 4 for B points (c, h): r = hypot(c, h), phi = atan2(h, c), dr/dh = h / r."""
    m = jaxmb.models.seed_task4()
    B = 11
    c, h = np.linspace(1.0, 4.0, B), np.linspace(2.0, 6.0, B)
    q0s = np.tile([4.0, 0.8], (B, 1))
    q0s[3] = np.nan  # fails alone
    params = {"c": c, "h": h}
    done = []
    sols = jaxmb.solve_batch(m.constraints, q0s, 0.0, params, batch_params=True, chunk_size=4,
                             progress=lambda k, total: done.append((k, total)))
    assert done == [(4, 11), (8, 11), (11, 11)]
    good = np.arange(B) != 3
    assert list(np.asarray(sols.ok)) == list(good)
    assert int(sols.status[3]) == Status.NONFINITE
    np.testing.assert_allclose(np.asarray(sols.q)[good],
                               np.stack([np.hypot(c, h), np.arctan2(h, c)], 1)[good], atol=1e-12)
    # a guess with its own parameters takes the steps solve takes for it alone
    for i in (0, 7):
        one = jaxmb.solve(m.constraints, q0s[i], 0.0, {"c": c[i], "h": h[i]})
        assert int(one.steps) == int(sols.steps[i])
    traced = jax.jit(lambda p: jaxmb.solve_batch(m.constraints, q0s, 0.0, p,
                                                 batch_params=True).q)(params)
    np.testing.assert_allclose(np.asarray(traced)[good], np.asarray(sols.q)[good], atol=1e-14)
    grad = jax.grad(lambda hh: jnp.sum(jaxmb.solve_batch(
        m.constraints, q0s[good], 0.0, {"c": c[good], "h": hh}, batch_params=True).q[:, 0]))(
        h[good])
    np.testing.assert_allclose(np.asarray(grad), h[good] / np.hypot(c, h)[good], rtol=1e-12)
    with pytest.raises(ValueError, match="leading axis of length B = 11"):
        jaxmb.solve_batch(m.constraints, q0s, 0.0, {"c": c[:3], "h": h}, batch_params=True)
    with pytest.raises(ValueError, match="one after another on one device"):
        jaxmb.solve_batch(m.constraints, q0s, 0.0, params, batch_params=True, threads=2)


def test_old_spellings_name_their_replacements():
    m = jaxmb.models.seed_task4()
    sol = jaxmb.solve(m.constraints, m.q0, 0.0, m.params)
    for old, new in (("converged", "ok"), ("iterations", "steps")):
        with pytest.raises(AttributeError, match=f"Solution.{old} was renamed: use {new}"):
            getattr(sol, old)
    with pytest.raises(AttributeError, match="use Status.MAX_STEPS"):
        Status.MAX_ITERATIONS  # noqa: B018
    for fn in (jaxmb.solve, jaxmb.solve_batch):
        with pytest.raises(TypeError, match="no longer takes max_iter=: use max_steps="):
            fn(m.constraints, m.q0, 0.0, m.params, max_iter=5)
    with pytest.raises(TypeError, match="use atol="):
        jaxmb.unique_solutions(jaxmb.solve_batch(m.constraints, m.q0[None], 0.0, m.params),
                               tol=1e-6)
