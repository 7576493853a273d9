"""Banded LU steps (linear_solver="band", and "auto" in solve_batch for banded C_q): the band
found from a sparsity pattern, the steps against dense solves, and the fallback to dense LU
when a C_q leaves the sampled band."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _solve_helpers import assert_agrees_with_lu, assert_single_solve_and_gradient

import jaxmb
from jaxmb import Status, _linalg
from jaxmb import newton as _newton


def _banded(rng, n, kl, ku, B=1):
    """B random (n, n) matrices with nonzeros only within kl below and ku above the diagonal,
    diagonally weighted so that they are comfortably regular."""
    i, j = np.indices((n, n))
    inside = (j - i >= -kl) & (j - i <= ku)
    A = rng.normal(size=(B, n, n)) * inside
    A += 3.0 * np.eye(n)
    return A, inside


def _scrambled(rng, n, kl, ku, B=1):
    A, inside = _banded(rng, n, kl, ku, B)
    rows, cols = rng.permutation(n), rng.permutation(n)
    return A[:, rows][:, :, cols], inside[rows][:, cols]


@pytest.mark.parametrize("kl,ku", [(0, 0), (1, 1), (2, 4), (3, 1)])
def test_band_structure_recovers_a_scrambled_band(rng, kl, ku):
    n = 40
    _, pattern = _scrambled(rng, n, kl, ku)
    band = _linalg.band_structure(pattern)
    assert sorted(band.rows) == list(range(n)) and sorted(band.cols) == list(range(n))
    # every nonzero inside the band found, and that band is about as narrow as the true one
    assert not (pattern & ~band.inside()).any()
    assert _linalg.band_cost(band) <= 4 * (kl + 1) * (kl + ku + 1)


def test_band_structure_of_the_closed_chain_is_narrow():
    model = jaxmb.models.closed_chain(30)
    J = np.asarray(jax.jacfwd(lambda q: model.constraints(q, 0.0, model.params))(
        jnp.asarray(model.q0) + 0.01))
    band = _linalg.band_structure(J != 0)
    assert not ((J != 0) & ~band.inside()).any()
    assert (band.kl, band.ku) == (2, 4)  # drivers between the joints of their links
    assert _linalg.band_pays(band)


def test_band_structure_rejects_what_it_cannot_band():
    assert _linalg.band_structure(np.ones((3, 4), bool)) is None
    assert _linalg.band_structure(np.zeros((0, 0), bool)) is None
    P = np.eye(20, dtype=bool)
    P[:, 5] = False  # an empty column: structurally singular
    assert _linalg.band_structure(P) is None
    dense = _linalg.band_structure(np.ones((20, 20), bool))
    assert (dense.kl, dense.ku) == (19, 19) and not _linalg.band_pays(dense)
    assert not _linalg.band_pays(_linalg.band_structure(np.eye(8, dtype=bool)))  # n < 16


def test_compressed_jacobian_gives_the_band_and_the_check_sees_what_leaves_it(rng):
    """w + 1 jvps along band_seeds give the same band rows as the dense Jacobian; an entry
    outside the band, mixed into the band or lost, fails band_check; rounding does not."""
    n, B = 30, 4
    A, pattern = _scrambled(rng, n, 2, 3, B)
    band = _linalg.band_structure(pattern)
    S = _linalg.band_seeds(band)
    w = band.width

    def compressed(M):
        T = M @ S  # what jvps of a linear C(q) = M q along the seeds give
        return _linalg.band_rows_compressed(T[:, :, :w], band), T[:, :, w]

    G, probe = compressed(A)
    np.testing.assert_allclose(np.asarray(G), np.asarray(_linalg.band_rows(A, band)),
                               rtol=1e-15, atol=1e-15)
    sums, maxes = jax.vmap(_linalg.row_norms)(G)
    lay = _linalg._band_layout(band)
    np.testing.assert_allclose(np.sort(np.asarray(sums)[:, lay.row_valid], axis=1),
                               np.sort(np.abs(A).sum(axis=2), axis=1), rtol=1e-14)
    assert np.asarray(_linalg.band_check(G, probe, band)).all()
    # a relative 1e-15 perturbation of the probe (rounding) still passes
    assert np.asarray(_linalg.band_check(G, probe * (1 + 1e-15), band)).all()
    # a pair at j - w and j + w of equal size, which a probe linear in j could not see
    pair = A.copy()
    k = n // 2
    pair[0, band.rows[k], band.cols[k - w]] = pair[0, band.rows[k], band.cols[k + w]] = 1.0
    assert not band.inside()[band.rows[k], band.cols[k - w]]
    G, probe = compressed(pair)
    assert not bool(_linalg.band_check(G, probe, band)[0])
    # outside entries of several sizes, each in one lane
    i, j = np.nonzero(~band.inside())
    bad = A.copy()
    for lane, k, size in ((0, 0, 1.0), (1, len(i) // 2, 1e-3), (2, len(i) - 1, 1e-8)):
        bad[lane, i[k], j[k]] = size
    G, probe = compressed(bad)
    assert list(np.asarray(_linalg.band_check(G, probe, band))) == [False, False, False, True]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_band_steps_solve_like_numpy(rng, dtype):
    n, B = 33, 9
    A, pattern = _scrambled(rng, n, 2, 3, B)
    A[:, 4] *= 1e6  # badly scaled rows and columns: the equilibration copes
    A[:, :, 7] *= 1e-5
    r = rng.normal(size=(B, n))
    A[3, :, 11] = 0.0  # a singular lane
    A[5, 2, 2] = np.nan  # a non-finite lane
    finite = np.isfinite(A).all(axis=(1, 2))
    band = _linalg.band_structure(pattern)
    steps = jax.jit(lambda a, b, f: _linalg.band_newton_steps(
        _linalg.band_rows(a, band), b, band, None, f))
    dq, singular = steps(A.astype(dtype), r.astype(dtype), finite)
    dq, singular = np.asarray(dq), np.asarray(singular)
    assert list(np.flatnonzero(singular)) == [3, 5]
    np.testing.assert_array_equal(dq[[3, 5]], 0.0)
    tol = 1e-9 if dtype == np.float64 else 2e-3
    for k in set(range(B)) - {3, 5}:
        want = np.linalg.solve(A[k], -r[k])
        np.testing.assert_allclose(dq[k], want, rtol=tol, atol=tol * np.abs(want).max())
    # the dense LU step of jaxmb flags the same lanes
    dense = jax.vmap(lambda a, b, f: _linalg.newton_step(a, b, "lu", None, f))
    assert list(np.asarray(dense(A, r, finite)[1])) == list(singular)


def test_band_steps_under_vmap_and_grad(rng):
    n = 20
    A, pattern = _scrambled(rng, n, 1, 2, 6)
    r = rng.normal(size=(6, n))
    band = _linalg.band_structure(pattern)
    # vmap over an extra axis: the same as one call on the flattened chunk
    def steps(a, b):
        return _linalg.band_newton_steps(_linalg.band_rows(a, band), b, band)[0]

    f = jax.vmap(steps)
    np.testing.assert_allclose(np.asarray(f(A.reshape(2, 3, n, n), r.reshape(2, 3, n))),
                               np.asarray(steps(A, r)).reshape(2, 3, n), rtol=1e-12)

    # the step is differentiable in the right-hand side: d dq / d r = -J^-1
    def first(b):
        return steps(A[:1], b[None])[0, 0]

    g = jax.grad(first)(jnp.asarray(r[0]))
    np.testing.assert_allclose(np.asarray(g), -np.linalg.inv(A[0])[0], rtol=1e-9, atol=1e-12)


def _chain_guesses(model, B, sigma, seed=0):
    rng = np.random.default_rng(seed)
    return model.q0 + sigma * rng.normal(size=(B, model.q0.size))


def test_auto_picks_the_band_for_chains_only():
    chain = jaxmb.models.closed_chain(10)
    q0s = _chain_guesses(chain, 8, 0.05)
    cfg = _newton._config(chain.constraints, jnp.asarray(q0s[0]), 0.0, chain.params, 50,
                          False, None)
    assert _newton._with_band(chain.constraints, cfg, q0s, 0.0, chain.params, "auto").solver \
        == "band"
    assert _newton._with_band(chain.constraints, cfg, q0s, 0.0, chain.params, "lu").solver \
        == "lu"
    sc = jaxmb.models.slider_crank()  # n = 9: dense LU
    cfg = _newton._config(sc.constraints, jnp.asarray(sc.q0), 0.0, sc.params, 50, False, None)
    assert _newton._with_band(sc.constraints, cfg, sc.q0[None], 0.0, sc.params,
                              "auto").solver == "lu"


@pytest.mark.parametrize("n_links", [6, 10])
def test_banded_solves_agree_with_dense_lu(n_links):
    chain = jaxmb.models.closed_chain(n_links)
    q0s = _chain_guesses(chain, 300, 0.1)
    q0s[5] = np.nan
    t = 0.3
    band = jaxmb.solve_batch(chain.constraints, q0s, t, chain.params, linear_solver="band")
    dense = jaxmb.solve_batch(chain.constraints, q0s, t, chain.params, linear_solver="lu")
    assert_agrees_with_lu(chain.constraints, t, chain.params, band, dense, nonfinite=5)


def test_single_solve_with_the_band_and_its_gradient():
    chain = jaxmb.models.closed_chain(8)
    q0 = jnp.asarray(_chain_guesses(chain, 1, 0.05)[0])
    assert_single_solve_and_gradient(chain, q0, 0.2, "ground", "band")


@pytest.mark.parametrize("solver", ["band", "lu"])
def test_float32_guesses_with_float64_params(solver):
    """The guesses' dtype sets the precision: the chain's float64 params must not promote the
    kernel's float32 carry (this raised a while_loop TypeError before)."""
    chain = jaxmb.models.closed_chain(10)
    q0s = _chain_guesses(chain, 64, 0.05).astype(np.float32)
    sol = jaxmb.solve_batch(chain.constraints, q0s, 0.0, chain.params, linear_solver=solver)
    assert sol.q.dtype == jnp.float32
    assert np.asarray(sol.converged).mean() > 0.95
    # and the implicit gradient of a single float32 solve is float32 too
    dq_dt = jax.jacfwd(lambda t: jaxmb.solve(chain.constraints, q0s[0], t, chain.params,
                                             linear_solver=solver).q)(jnp.float32(0.0))
    assert dq_dt.dtype == jnp.float32 and np.isfinite(np.asarray(dq_dt)).all()


def test_a_jacobian_that_leaves_the_sampled_band_takes_dense_steps():
    """A coupling that only appears for x_0 > 1 is missing from the pattern sampled at guesses
    with x_0 near 0.3; Newton's first step takes x_0 past 1 (to the root near 2), and from
    there on the steps must be exact Newton steps (dense LU), not banded ones that ignore it."""
    n = 20

    def fn(q, t):
        coupling = jnp.where(q[0] > 1.0, 0.3 * q[n - 1] ** 2, 0.0)
        chain = q[1:] - 0.5 * jnp.sin(q[:-1]) - 0.1
        return jnp.concatenate([(q[0] ** 2 - 4.0 + coupling)[None], chain])

    cons = jaxmb.Constraints(fn)
    rng = np.random.default_rng(3)
    q0s = 0.3 + 0.05 * rng.normal(size=(12, n))
    cfg = _newton._config(cons, jnp.asarray(q0s[0]), 0.0, None, 50, False, None)
    band = _newton._with_band(cons, cfg, q0s, 0.0, None, "band").band
    assert band.kl + band.ku == 1 and not band.inside()[0, n - 1]
    got = jaxmb.solve_batch(cons, q0s, linear_solver="band")
    want = jaxmb.solve_batch(cons, q0s, linear_solver="lu")
    assert np.asarray(got.converged).all() and (np.asarray(got.q)[:, 0] > 1.0).all()
    np.testing.assert_array_equal(np.asarray(got.iterations), np.asarray(want.iterations))
    np.testing.assert_allclose(np.asarray(got.q), np.asarray(want.q), atol=1e-12)


@pytest.mark.parametrize("outside", ["single", "cancelling pair"])
def test_outside_entries_that_a_linear_probe_would_miss_are_caught(outside):
    """A tridiagonal system whose row 10 gains, on a branch the sampled guesses miss, either
    6 q13 or 6 (q13 - q14): entries at distance 3 and 4 from a band of width 3. With a probe
    linear in j the pair shifted the check by amounts that cancel exactly and the banded
    steps (ignoring it) never converged; the random probe sees both."""
    n = 20

    def fn(q, t):
        qm = jnp.concatenate([q[:1] * 0, q[:-1]])
        qp = jnp.concatenate([q[1:], q[:1] * 0])
        c = 3 * q + 0.5 * (qm + qp) + 0.1 * q**3 - 1.0
        c = c.at[0].set(q[0] - 2.0)
        extra = 6.0 * q[13] if outside == "single" else 6.0 * (q[13] - q[14])
        return c.at[10].add(jnp.where(q[0] > 1.0, extra, 0.0))

    rng = np.random.default_rng(0)
    q0s = 0.3 * rng.normal(size=(8, n))
    q0s[:, 0] = 0.5  # the samples: q0 < 1, no coupling; Newton's first step takes q0 to 2
    want = jaxmb.solve_batch(fn, q0s, linear_solver="lu")
    for solver in ("auto", "band"):
        got = jaxmb.solve_batch(fn, q0s, linear_solver=solver)
        assert np.asarray(got.converged).all()
        np.testing.assert_array_equal(np.asarray(got.iterations), np.asarray(want.iterations))
        np.testing.assert_allclose(np.asarray(got.q), np.asarray(want.q), atol=1e-12)


def test_a_diagonal_band_solves():
    """Width-1 bands (kl = ku = 0: decoupled equations) pay, and their steps are divisions."""
    n = 20

    def fn(q, t):
        return q**3 + q - 1.0

    cfg = _newton._config(jaxmb.Constraints(fn), jnp.zeros(n), 0.0, None, 50, False, None)
    q0s = np.random.default_rng(1).normal(size=(5, n))
    picked = _newton._with_band(jaxmb.Constraints(fn), cfg, q0s, 0.0, None, "auto")
    assert picked.solver == "band" and picked.band.width == 1
    sol = jaxmb.solve_batch(fn, q0s)
    assert np.asarray(sol.converged).all()
    np.testing.assert_allclose(np.asarray(sol.q), 0.6823278038280193, atol=1e-12)
    one = jaxmb.solve(lambda q, t: q**3 + q - 1.0, jnp.ones(1), linear_solver="band")
    assert int(one.status) == Status.CONVERGED


def test_band_option_errors():
    chain = jaxmb.models.closed_chain(6)
    with pytest.raises(ValueError, match="full Newton steps only"):
        jaxmb.solve_batch(chain.constraints, chain.q0[None], 0.0, chain.params,
                          linear_solver="band", jacobian_every=2)
    four = jaxmb.models.four_bar(redundant=True)
    with pytest.raises(ValueError, match="needs a square system"):
        jaxmb.solve(four.constraints, four.q0, 0.0, four.params, linear_solver="band")
    # traced arguments (a user's jit): no pattern to read, so dense LU steps, same results
    q0 = jnp.asarray(_chain_guesses(chain, 1, 0.05)[0])
    for solver in ("band", "auto"):
        one = jax.jit(lambda q, s=solver: jaxmb.solve(chain.constraints, q, 0.0, chain.params,
                                                      linear_solver=s).q)(q0)
        many = jax.jit(lambda q, s=solver: jaxmb.solve_batch(
            chain.constraints, q, 0.0, chain.params, linear_solver=s).q)(q0[None])
        ref = jaxmb.solve(chain.constraints, q0, 0.0, chain.params, linear_solver="lu").q
        np.testing.assert_allclose(np.asarray(one), np.asarray(ref), atol=1e-12)
        np.testing.assert_allclose(np.asarray(many[0]), np.asarray(ref), atol=1e-12)
