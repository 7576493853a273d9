"""The step solvers (jaxmb.solvers): the structural pattern of C_q, its orderings, every
solver's steps against numpy through the solver interface (linearize, solve), the one
selection function, and whole solves through each structured solver against dense LU."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _solve_checks import assert_agrees_with_lu, assert_single_solve_and_gradient

import jaxmb
from jaxmb import Status, solvers
from jaxmb.solvers import Structure, jacobian_pattern

_MODELS = [("slider_crank", ()), ("four_bar", ()), ("spatial_slider_crank", ()),
           ("seed_task3", ()), ("seed_task4", ()), ("closed_chain", (6,))]


# ------------------------------------------------------------------------ structural pattern


def _sampled_pattern(f, q0, rng, count=16, spread=0.5):
    """Nonzeros of jacfwd(f) at random points about q0 (the independent reference)."""
    P = np.zeros((jax.eval_shape(f, q0).shape[0], q0.size), bool)
    for _ in range(count):
        q = q0 + spread * rng.normal(size=q0.size)
        P |= np.asarray(jax.jacfwd(f)(q)) != 0
    return P


@pytest.mark.parametrize("name,args", _MODELS)
def test_structural_pattern_covers_every_sampled_nonzero(rng, name, args):
    model = getattr(jaxmb.models, name)(*args)
    cons = model.constraints
    q0 = np.asarray(model.q0, float)
    P = jacobian_pattern(lambda q, t, p: cons(q, t, p), q0, 0.0, model.params)
    S = _sampled_pattern(lambda q: cons(q, 0.7, model.params), q0, rng)
    assert P.shape == S.shape
    assert not (S & ~P).any()  # a superset: nothing the samples see is missing
    # and not much more: the rules keep structural zeros (those left are products with
    # constant zeros, a body-fixed vector's zero component, which only values reveal)
    assert P.sum() <= 1.25 * S.sum()


def test_structural_pattern_follows_each_kind_of_operation():
    A = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 2.0]])  # a constant with zeros

    def fn(q):
        gathered = q[np.array([4, 0])]  # a gather with constant indices
        branch = jax.lax.cond(q[1] > 0, lambda x: x[2] * 2.0, lambda x: jnp.sin(x[3]), q)
        loop = jax.lax.fori_loop(0, 2, lambda i, x: x * q[5], 1.0)  # conservative: everything
        return jnp.stack([
            gathered[0] * gathered[1],  # q4, q0
            (A @ q[:3])[1],  # the matrix's zero drops q0 and q1: q2 only
            jnp.where(q[6] > 0, q[1], 0.0),  # a predicate has no derivative: q1 only
            jnp.sum(q[1:3] ** 2),  # q1, q2
            jnp.cumsum(q[4:7])[1],  # q4, q5
            branch,  # union of the branches: q2, q3
            jnp.reshape(jnp.outer(q[:2], q[6:8]), -1)[3],  # q1 * q7
            loop,
            (q[:3] * 2.0).at[1].set(q[5] * q[6])[1],  # a scatter: the written value's q5, q6
            (q[:3] * 2.0).at[2].add(q[7])[2],  # a scatter-add: q2 and q7
            jnp.stack([q[:2], q[2:4] * q[7]], axis=1)[1, 1],  # stacked along a new last axis
            jnp.stack([q[:2], q[4:6]], axis=-1)[0, 1],  # q4, through a negative axis
        ])

    P = jacobian_pattern(lambda q: fn(q), np.zeros(8))
    want = [[0, 4], [2], [1], [1, 2], [4, 5], [2, 3], [1, 7], list(range(8)), [5, 6], [2, 7],
            [3, 7], [4]]
    for i, cols in enumerate(want):
        assert list(np.flatnonzero(P[i])) == cols, (i, np.flatnonzero(P[i]))


def test_structural_pattern_of_bfloat16_parts():
    """bfloat16 is not a numpy inexact type: its dependencies must not be dropped."""
    def fn(q):
        x, y = q[0], q[1]
        return jnp.stack([x - (y.astype(jnp.bfloat16) * jnp.bfloat16(3.0)).astype(q.dtype),
                          y - 0.5 * x])

    assert jacobian_pattern(fn, np.zeros(2)).all()


def test_selection_reads_the_pattern_under_a_users_jit(monkeypatch):
    """solve and solve_batch choose their solver with jaxmb.solvers.select, which reads the
    pattern from shapes alone: under a user's jit (a traced closure too) block steps are
    still taken."""
    model = jaxmb.models.slider_crank()
    cons = model.constraints
    chosen = []
    real = solvers.select

    def spy(*args, **kwargs):
        solver = real(*args, **kwargs)
        chosen.append(type(solver).__name__)
        return solver

    monkeypatch.setattr(solvers, "select", spy)

    @jax.jit
    def solved(q0, scale):
        def scaled(q, t, p):  # closes over a traced value: its pattern is still read
            return cons(q, t, p) * scale

        return jaxmb.solve(scaled, q0, 0.0, model.params).q

    q = solved(jnp.asarray(model.q0) + 0.01, 2.0)
    assert float(jnp.max(jnp.abs(cons(q, 0.0, model.params)))) < 1e-12
    q0s = np.asarray(model.q0) + 0.05 * np.random.default_rng(1).normal(size=(64, 9))
    ref = jaxmb.solve_batch(cons, q0s, 0.0, model.params, linear_solver="lu")
    traced = jax.jit(lambda q: jaxmb.solve_batch(cons, q, 0.0, model.params).q)(q0s)
    np.testing.assert_allclose(np.asarray(traced), np.asarray(ref.q), atol=1e-10)
    assert chosen == ["BlockTriangular", "DenseLU", "BlockTriangular"]


# ------------------------------------------------------------------------------- orderings


def _banded_pattern(rng, n, kl, ku):
    i, j = np.indices((n, n))
    inside = (j - i >= -kl) & (j - i <= ku)
    rows, cols = rng.permutation(n), rng.permutation(n)
    return inside[rows][:, cols]


def _inside(band, n):
    pos_r, pos_c = np.empty(n, int), np.empty(n, int)
    pos_r[list(band.rows)], pos_c[list(band.cols)] = np.arange(n), np.arange(n)
    d = pos_c[None, :] - pos_r[:, None]
    return (d >= -band.kl) & (d <= band.ku)


@pytest.mark.parametrize("kl,ku", [(0, 0), (1, 1), (2, 4), (3, 1)])
def test_band_order_recovers_a_scrambled_band(rng, kl, ku):
    n = 40
    P = _banded_pattern(rng, n, kl, ku)
    band = Structure(P).band
    assert sorted(band.rows) == list(range(n)) and sorted(band.cols) == list(range(n))
    assert not (P & ~_inside(band, n)).any()  # every entry inside the band found
    assert band.cost <= 4 * (kl + 1) * (kl + ku + 1)  # and about as narrow as the true one


def test_band_of_the_closed_chain_and_what_has_none():
    model = jaxmb.models.closed_chain(30)
    band = solvers.structure(model.constraints, model.q0, 0.0, model.params).band
    assert (band.kl, band.ku) == (2, 4)  # drivers between the joints of their links
    assert Structure(np.ones((3, 4), bool)).band is None
    P = np.eye(20, dtype=bool)
    P[:, 5] = False  # an empty column: structurally singular
    assert Structure(P).band is None
    dense = Structure(np.ones((20, 20), bool)).band
    assert (dense.kl, dense.ku) == (19, 19)


def _block_triangular(rng, sizes, B=1, scramble=True):
    """B random matrices, block lower triangular with diagonal blocks of the given sizes
    (rows and columns scrambled), and their pattern."""
    n = sum(sizes)
    P = np.zeros((n, n), bool)
    start = 0
    for s in sizes:
        P[start:start + s, start:start + s] = True
        P[start:start + s, :start] = rng.random((s, start)) < 0.3
        start += s
    A = rng.normal(size=(B, n, n)) * P + 2.0 * np.eye(n) * P
    if scramble:
        rows, cols = rng.permutation(n), rng.permutation(n)
        A, P = A[:, rows][:, :, cols], P[rows][:, cols]
    return A, P


def test_block_triangular_form_recovers_the_blocks(rng):
    sizes = [1, 3, 1, 2, 4, 1]
    _, P = _block_triangular(rng, sizes)
    blocks = Structure(P).blocks
    assert sorted(len(c) for _, c in blocks.blocks) == sorted(sizes)
    assert blocks.largest == 4
    # solving order: no row of a block has an entry in the columns of a later block
    seen = set()
    for rows, cols in blocks.blocks:
        seen |= set(cols)
        for i in rows:
            assert set(np.flatnonzero(P[i])) <= seen


def test_block_triangular_form_of_what_cannot_be_ordered():
    assert Structure(np.ones((3, 4), bool)).blocks is None
    P = np.eye(6, dtype=bool)
    P[:, 2] = False  # an empty column: structurally singular
    assert Structure(P).blocks is None
    P = np.zeros((3, 3), bool)
    P[:, 0] = True  # every row only in column 0: no perfect matching
    P[0, 1] = P[0, 2] = True
    assert Structure(P).blocks is None
    P = np.eye(6, dtype=bool)
    P[3, :] = True
    P[:, 3] = True
    P[3, 3] = False  # no entry on the diagonal there, but a perfect matching all the same
    blocks = Structure(P).blocks
    assert sum(len(c) for _, c in blocks.blocks) == 6
    assert len(Structure(np.ones((6, 6), bool)).blocks.blocks) == 1


# ---------------------------------------------------------- the steps, through the interface


def _system(M, dtype):
    """C(q) = M (q*q / 2), so C_q = M diag(q): one fixed pattern, a matrix per lane set by q
    (a zero q_j makes column j zero, a NaN q_j makes it NaN)."""
    Mj = jnp.asarray(M, dtype)
    return lambda q: Mj @ (q * q / 2)


def _steps(solver, M, Q, rhs):
    f = _system(M, Q.dtype)

    @jax.jit
    def run(q, b):
        lin = solver.linearize(f, q)
        return (*solver.solve(lin, b), lin.scale, lin.finite)

    return [np.asarray(x) for x in run(jnp.asarray(Q), jnp.asarray(rhs))]


def _square_case(rng, kind, B=9):
    """(solver, M, n) for one kind of square solver."""
    if kind == "band":
        n, kl, ku = 33, 2, 3
        P = _banded_pattern(rng, n, kl, ku)
        M = rng.normal(size=(n, n)) * P
        s = Structure(P)
        return solvers.Banded(n, n, s.pairs, s.band), M, P
    if kind == "btf":
        A, P = _block_triangular(rng, [1, 2, 1, 3, 1])
        n = P.shape[0]
        # a zero on a block's diagonal, which partial pivoting must step round
        blocks = Structure(P).blocks
        i, k = next((i, k) for r_, c_ in blocks.blocks if len(c_) == 2 for i in r_ for k in c_)
        A[0, i, k] = 0.0
        return solvers.BlockTriangular(n, n, blocks), A[0], P
    n = {"gauss": 3, "lu": 7, "lu40": 40}[kind]
    M = rng.normal(size=(n, n)) + n * np.eye(n)
    P = np.ones((n, n), bool)
    solver = solvers.SmallDense(n, n) if kind == "gauss" else solvers.DenseLU(n, n)
    return solver, M, P


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("kind", ["lu", "lu40", "gauss", "band", "btf"])
def test_square_steps_solve_like_numpy(rng, kind, dtype):
    solver, M, _ = _square_case(rng, kind)
    n = M.shape[0]
    B = 9
    M = M.copy()
    M[min(4, n - 1)] *= 1e6  # a badly scaled row: the equilibration copes
    Q = 1.0 + rng.random((B, n))
    Q[:, min(2, n - 1)] *= 1e-5  # a badly scaled column
    Q[3, 0] = 0.0  # a zero column: a singular lane
    Q[5, n - 1] = np.nan  # a non-finite lane
    rhs = rng.normal(size=(B, n))
    x, singular, scale, finite = _steps(solver, M, Q.astype(dtype), rhs.astype(dtype))
    assert list(np.flatnonzero(singular)) == [3, 5]
    assert list(np.flatnonzero(~finite)) == [5]
    np.testing.assert_array_equal(x[[3, 5]], 0.0)
    tol = 1e-9 if dtype == np.float64 else 2e-3
    good = sorted(set(range(B)) - {3, 5})
    J = M[None] * Q[:, None, :]
    np.testing.assert_allclose(scale[good], np.abs(J[good]).sum(axis=2).max(axis=1), rtol=1e-6)
    for k in good:
        want = np.linalg.solve(J[k], rhs[k])
        np.testing.assert_allclose(x[k], want, rtol=tol, atol=tol * np.abs(want).max())


@pytest.mark.parametrize("kind", ["lu", "gauss", "band", "btf"])
def test_square_steps_under_vmap_and_grad(rng, kind):
    solver, M, _ = _square_case(rng, kind)
    n = M.shape[0]
    f = _system(M, np.float64)
    Q = 1.0 + rng.random((6, n))
    rhs = rng.normal(size=(6, n))

    def steps(q, b):
        return solver.solve(solver.linearize(f, q), b)[0]

    # vmap over an extra axis: the same as one call on the flattened chunk
    got = jax.jit(jax.vmap(steps))(Q.reshape(2, 3, n), rhs.reshape(2, 3, n))
    np.testing.assert_allclose(np.asarray(got).reshape(6, n), np.asarray(jax.jit(steps)(Q, rhs)),
                               rtol=1e-12)
    # the step is differentiable in the right-hand side: d x / d b = J^-1
    g = jax.jit(jax.grad(lambda b: steps(Q[:1], b[None])[0, 0]))(jnp.asarray(rhs[0]))
    J = M * Q[0][None, :]
    np.testing.assert_allclose(np.asarray(g), np.linalg.inv(J)[0], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("m,n", [(8, 5), (5, 8)])
def test_least_squares_steps(rng, m, n):
    M = rng.normal(size=(m, n))
    solver = solvers.LeastSquares(m, n)
    Q = 1.0 + rng.random((4, n))
    Q[2, 1] = 0.0  # rank deficient when m > n; still full row rank when m < n
    rhs = rng.normal(size=(4, m))
    x, singular, _, finite = _steps(solver, M, Q, rhs)
    assert finite.all()
    for k in (0, 1, 3):
        want = np.linalg.lstsq(M * Q[k][None, :], rhs[k], rcond=None)[0]
        np.testing.assert_allclose(x[k], want, rtol=1e-9, atol=1e-12)
    # an inconsistent rank-deficient lane is singular; none of the full-rank ones is
    assert not singular[[0, 1, 3]].any()
    assert bool(singular[2]) == (m > n)


def test_rows_that_sum_past_the_largest_float_are_not_finite(rng):
    n = 7
    M = rng.normal(size=(n, n)) + n * np.eye(n)
    M[4] = 1e308  # finite entries whose row sum overflows
    Q = np.ones((2, n))
    Q[1, 3] = np.inf  # and a lane with an infinite column
    for solver in (solvers.DenseLU(n, n), solvers.BlockTriangular(n, n, Structure(
            np.ones((n, n), bool)).blocks)):
        _, singular, scale, finite = _steps(solver, M, Q, np.ones((2, n)))
        assert not finite.any() and singular.all() and not np.isfinite(scale).any()


def test_rev_mode_entries_equal_fwd_mode(rng):
    """Constraints that ask for reverse mode get C_q's entries from vjps along row colours:
    the same steps."""
    solver, M, P = _square_case(rng, "btf")
    n = M.shape[0]
    rev = solvers.BlockTriangular(n, n, Structure(P).blocks, mode="rev")
    Q = 1.0 + rng.random((5, n))
    rhs = rng.normal(size=(5, n))
    a, b = _steps(solver, M, Q, rhs), _steps(rev, M, Q, rhs)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-14, atol=1e-15)


class _OwnSolver(solvers.DenseLU):
    """A solver that brings only linearize and solve: the interface's default
    value_and_linearize evaluates C on its own."""

    def value_and_linearize(self, f, q):
        return solvers.StepSolver.value_and_linearize(self, f, q)


@pytest.mark.parametrize("index", [
    np.array([0, 1, 2]), np.array([[3, 4], [7, 8]]), np.array([9, 0, 1, 5]),
    np.array([1, 1, 2]), np.zeros((0,), int), np.zeros((2, 0), int),
    np.arange(40) % 10,  # 4 runs
    np.arange(10)[::-1].copy(),  # 10 runs of one
    np.tile(np.arange(10)[::-2], 4),  # more runs than TAKE_MAX_RUNS: the gather
], ids=lambda a: str(a.shape))


# ------------------------------------------------------------------------------- selection


def _coupled():
    def fn(q, t):
        return jnp.stack([q[0] + q[1] ** 2 - 1.0, q[0] * q[1] - 0.2])

    return jaxmb.models.Model(jaxmb.Constraints(fn), np.array([0.9, 0.3]), ("x", "y"), None)


def _picked(model, linear_solver="auto"):
    return type(solvers.select(model.constraints, jnp.asarray(model.q0), 0.0, model.params,
                               linear_solver)).__name__


def test_select_picks_by_structure():
    assert _picked(jaxmb.models.slider_crank()) == "BlockTriangular"  # 1x1 blocks and a 2x2
    assert _picked(jaxmb.models.four_bar()) == "BlockTriangular"  # 1x1 blocks and a 6x6
    assert _picked(jaxmb.models.spatial_slider_crank()) == "DenseLU"  # a block of 10
    assert _picked(jaxmb.models.closed_chain(10)) == "Banded"  # chains: banded steps
    assert _picked(jaxmb.models.seed_task4()) == "BlockTriangular"  # two 1x1 blocks
    assert _picked(_coupled()) == "SmallDense"  # n <= 4 and one block
    assert _picked(jaxmb.models.four_bar(redundant=True)) == "LeastSquares"  # m > n
    assert _picked(jaxmb.models.slider_crank(), "lu") == "DenseLU"
    assert _picked(jaxmb.models.seed_task4(), "band") == "Banded"  # any band when asked
    assert _picked(jaxmb.models.spatial_slider_crank(), "btf") == "DenseLU"  # block > 8
    assert _picked(jaxmb.models.slider_crank(), "lstsq") == "LeastSquares"


def test_select_rejects_what_does_not_fit():
    r = jaxmb.models.four_bar(redundant=True)
    for name in ("lu", "gauss", "band", "btf"):
        with pytest.raises(ValueError, match="needs a square system"):
            jaxmb.solve(r.constraints, r.q0, 0.0, r.params, linear_solver=name)
    m = jaxmb.models.seed_task4()
    with pytest.raises(ValueError, match="linear_solver must be one of"):
        jaxmb.solve(m.constraints, m.q0, params=m.params, linear_solver="qr")


# --------------------------------------------------------- whole solves against dense LU


def _guesses(model, B, sigma, seed=0):
    rng = np.random.default_rng(seed)
    return np.asarray(model.q0) + sigma * rng.normal(size=(B, len(model.q0)))


@pytest.mark.parametrize("name,args,solver", [
    ("closed_chain", (6,), "band"), ("slider_crank", (), "auto"), ("four_bar", (), "auto"),
    ("seed_task4", (), "auto")])
def test_structured_solves_agree_with_dense_lu(name, args, solver):
    model = getattr(jaxmb.models, name)(*args)
    q0s = _guesses(model, 300, 0.1, seed=3)
    q0s[7] = np.nan
    t = 0.4
    got = jaxmb.solve_batch(model.constraints, q0s, t, model.params, linear_solver=solver)
    lu = jaxmb.solve_batch(model.constraints, q0s, t, model.params, linear_solver="lu")
    assert_agrees_with_lu(model.constraints, t, model.params, got, lu, nonfinite=7)


@pytest.mark.parametrize("name,args,solver,param", [
    ("closed_chain", (8,), "band", "ground"), ("slider_crank", (), "btf", "rod")])
def test_single_structured_solve_and_its_gradient(name, args, solver, param):
    model = getattr(jaxmb.models, name)(*args)
    q0 = jnp.asarray(_guesses(model, 1, 0.02)[0])
    assert_single_solve_and_gradient(model, q0, 0.3, param, solver)


@pytest.mark.parametrize("solver", ["auto", "lu"])
def test_float32_guesses_with_float64_params(solver):
    """The guesses' dtype sets the precision: the chain's float64 params must not promote the
    kernel's float32 carry."""
    chain = jaxmb.models.closed_chain(10)
    q0s = _guesses(chain, 64, 0.05).astype(np.float32)
    sol = jaxmb.solve_batch(chain.constraints, q0s, 0.0, chain.params, linear_solver=solver)
    assert sol.q.dtype == jnp.float32
    assert np.asarray(sol.ok).mean() > 0.95
    # and the implicit gradient of a single float32 solve is float32 too
    dq_dt = jax.jacfwd(lambda t: jaxmb.solve(chain.constraints, q0s[0], t, chain.params,
                                             linear_solver=solver).q)(jnp.float32(0.0))
    assert dq_dt.dtype == jnp.float32 and np.isfinite(np.asarray(dq_dt)).all()


def test_a_coupling_on_one_branch_is_in_the_pattern():
    """A coupling that C has only for x_0 > 1 is part of the structural pattern (a where takes
    the union of its cases), so the steps stay exact Newton steps after Newton's first step
    takes x_0 past 1: the same iterations as dense LU."""
    n = 20

    def fn(q, t):
        coupling = jnp.where(q[0] > 1.0, 0.3 * q[n - 1] ** 2, 0.0)
        chain = q[1:] - 0.5 * jnp.sin(q[:-1]) - 0.1
        return jnp.concatenate([(q[0] ** 2 - 4.0 + coupling)[None], chain])

    cons = jaxmb.Constraints(fn)
    assert jacobian_pattern(fn, np.zeros(n), 0.0)[0, n - 1]
    q0s = 0.3 + 0.05 * np.random.default_rng(3).normal(size=(12, n))
    got = jaxmb.solve_batch(cons, q0s, linear_solver="band")
    want = jaxmb.solve_batch(cons, q0s, linear_solver="lu")
    assert np.asarray(got.ok).all() and (np.asarray(got.q)[:, 0] > 1.0).all()
    np.testing.assert_array_equal(np.asarray(got.steps), np.asarray(want.steps))
    np.testing.assert_allclose(np.asarray(got.q), np.asarray(want.q), atol=1e-12)


def test_a_diagonal_band_solves():
    """Width-1 bands (kl = ku = 0: decoupled equations) pay, and their steps are divisions."""
    n = 20

    def fn(q, t):
        return q**3 + q - 1.0

    solver = solvers.select(jaxmb.Constraints(fn), jnp.zeros(n), 0.0, None)
    assert isinstance(solver, solvers.Banded) and solver.band.width == 1
    sol = jaxmb.solve_batch(fn, np.random.default_rng(1).normal(size=(5, n)))
    assert np.asarray(sol.ok).all()
    np.testing.assert_allclose(np.asarray(sol.q), 0.6823278038280193, atol=1e-12)
    one = jaxmb.solve(lambda q, t: q**3 + q - 1.0, jnp.ones(1), linear_solver="band")
    assert int(one.status) == Status.CONVERGED


def test_a_numerically_singular_block_is_reported_singular():
    """Two equations in (x, y) with proportional gradients everywhere, and z on its own:
    structurally a 2x2 block and a 1x1 (block steps are taken), numerically singular; block
    steps must say so, as dense LU does. A structurally singular C (two rows in one column
    only) has no block structure and takes LU steps."""

    def fn(q, t):
        x, y, z = q
        return jnp.stack([x + y**3 - 1.0, 2.0 * x + 2.0 * y**3 - 2.5, z**2 - 1.0])

    cons = jaxmb.Constraints(fn)
    assert isinstance(solvers.select(cons, jnp.zeros(3), 0.0, None), solvers.BlockTriangular)
    q0s = 1.0 + 0.3 * np.random.default_rng(0).normal(size=(16, 3))
    for solver in ("auto", "lu"):
        sol = jaxmb.solve_batch(cons, q0s, 0.0, linear_solver=solver, method="newton")
        assert set(np.asarray(sol.status).tolist()) == {Status.SINGULAR_JACOBIAN}

    def twice(q, t):
        return jnp.stack([q[0] - 1.0, 2.0 * q[0] - 2.0, q[1] + q[2]])

    assert isinstance(solvers.select(jaxmb.Constraints(twice), jnp.zeros(3), 0.0, None, "btf"),
                      solvers.DenseLU)
    assert int(jaxmb.solve(twice, jnp.zeros(3), method="newton").status) == \
        Status.SINGULAR_JACOBIAN


# ----------------------------------------------- positive definite and saddle-point systems


def _mass_and_jacobian(rng, n, m, dtype=np.float64):
    """A badly scaled positive definite M (masses 1e3, inertias 1e-4) and a full-rank J."""
    A = rng.normal(size=(n, n))
    d = np.where(np.arange(n) % 3 == 2, 1e-4, 1e3)
    M = (A @ A.T / n + np.eye(n)) * np.sqrt(d[:, None] * d[None, :])
    return M.astype(dtype), rng.normal(size=(m, n)).astype(dtype)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("n,m", [(6, 4), (7, 5), (3, 0), (9, 8), (20, 10)])  # unrolled, LU
def test_saddle_solve_against_numpy(rng, n, m, dtype):
    M, J = _mass_and_jacobian(rng, n, m, dtype)
    f, g = rng.normal(size=n).astype(dtype), rng.normal(size=m).astype(dtype)
    x, lam, singular = jax.jit(solvers.saddle_solve)(M, J, f, g)
    K = np.block([[M, J.T], [J, np.zeros((m, m))]]).astype(np.float64)
    want = np.linalg.solve(K, np.concatenate([f, g]).astype(np.float64))
    assert not bool(singular)
    tol = 1e-8 if dtype == np.float64 else 2e-2
    got = np.concatenate([x, lam])
    # the error bound scales with the condition of K: compare the residual, then the solution
    # where K is tame
    r = K @ got - np.concatenate([f, g])
    assert np.max(np.abs(r)) <= tol * (np.abs(K).max() * np.abs(got).max() + 1)
    np.testing.assert_allclose(x, want[:n], rtol=tol, atol=tol * np.abs(want[:n]).max())


def test_saddle_solve_with_a_singular_mass_matrix_regular_on_the_tangent_space():
    # two coordinates, the second massless but fixed by a constraint: the saddle is regular
    M = np.diag([2.0, 0.0])
    J = np.array([[0.0, 1.0]])
    x, lam, singular = jax.jit(solvers.saddle_solve)(M, J, np.array([4.0, 1.0]), np.array([3.0]))
    assert not bool(singular)
    np.testing.assert_allclose(x, [2.0, 3.0], rtol=1e-14)
    np.testing.assert_allclose(lam, [1.0], rtol=1e-14)


@pytest.mark.parametrize("case", ["mass_free_direction", "dependent_rows", "indefinite"])
def test_saddle_solve_says_singular(case):
    M, J = np.diag([1.0, 2.0, 0.0]), np.array([[1.0, 0.0, 0.0]])
    if case == "dependent_rows":
        M, J = np.eye(3), np.array([[1.0, 1.0, 0.0], [2.0, 2.0, 0.0]])
    if case == "indefinite":
        M, J = np.diag([1.0, -1.0, -2.0]), np.array([[1.0, 0.0, 0.0]])
    m = J.shape[0]
    x, lam, singular = jax.jit(solvers.saddle_solve)(M, J, np.ones(3), np.ones(m))
    assert bool(singular)
    np.testing.assert_array_equal(np.concatenate([x, lam]), 0.0)


def test_spd_solve_against_numpy_and_its_statuses(rng):
    for k in (1, 4, 6, 10):  # unrolled, then LU
        A = rng.normal(size=(k, k))
        A = A @ A.T + 0.1 * np.eye(k)
        b = rng.normal(size=k)
        x, singular = jax.jit(solvers.spd_solve)(A, b)
        assert not bool(singular)
        np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-9)
    x, singular = jax.jit(solvers.spd_solve)(np.array([[1.0, 1.0], [1.0, 1.0]]), np.ones(2))
    assert bool(singular) and not np.any(x)
    x, singular = jax.jit(solvers.spd_solve)(np.array([[-1.0, 0.0], [0.0, 1.0]]), np.ones(2))
    assert bool(singular) and not np.any(x)
    x, singular = jax.jit(solvers.spd_solve)(np.array([[np.nan, 0.0], [0.0, 1.0]]), np.ones(2))
    assert bool(singular) and not np.any(np.isnan(x))


def test_saddle_solve_under_vmap_and_its_derivatives(rng):
    M, J = _mass_and_jacobian(rng, 6, 4)
    f, g = rng.normal(size=(5, 6)), rng.normal(size=(5, 4))
    xs, lams, _ = jax.jit(jax.vmap(solvers.saddle_solve, in_axes=(None, None, 0, 0)))(M, J, f, g)
    one = jax.jit(solvers.saddle_solve)
    for k in range(5):
        x, lam, _ = one(M, J, f[k], g[k])
        np.testing.assert_allclose(xs[k], x, rtol=1e-12)
    # derivatives with respect to M and J against central differences
    dM = rng.normal(size=(6, 6))
    dM = (dM + dM.T) * 1e-2
    dJ = rng.normal(size=(4, 6))

    def x_of(s):
        return solvers.saddle_solve(M + s * dM, J + s * dJ, f[0], g[0])[0]

    x_of = jax.jit(x_of)
    grad = jax.jit(jax.grad(lambda s: jnp.sum(x_of(s) ** 2)))(0.0)
    h = 1e-6
    fd = (np.sum(np.asarray(x_of(h)) ** 2) - np.sum(np.asarray(x_of(-h)) ** 2)) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)

