"""Block substitution steps (linear_solver="btf", and "auto" in solve_batch for C_q that orders
block triangular with small blocks): the structural sparsity read from the program of C, the
block structure, the steps against numpy, and solves against dense LU."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _solve_helpers import assert_agrees_with_lu, assert_single_solve_and_gradient

import jaxmb
from jaxmb import Status, _linalg
from jaxmb import newton as _newton
from jaxmb._sparsity import jacobian_pattern

_MODELS = [("slider_crank", ()), ("four_bar", ()), ("spatial_slider_crank", ()),
           ("seed_task3", ()), ("seed_task4", ()), ("closed_chain", (6,))]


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
    cons = jaxmb.constraints.as_constraints(model.constraints)
    q0 = np.asarray(model.q0, float)
    P = jacobian_pattern(lambda q, t, p: cons._call(q, t, p), q0, 0.0, model.params)
    S = _sampled_pattern(lambda q: cons._call(q, 0.7, model.params), q0, rng)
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
        ])

    P = jacobian_pattern(lambda q: fn(q), np.zeros(8))
    want = [[0, 4], [2], [1], [1, 2], [4, 5], [2, 3], [1, 7], list(range(8)), [5, 6], [2, 7]]
    for i, cols in enumerate(want):
        assert list(np.flatnonzero(P[i])) == cols, (i, np.flatnonzero(P[i]))


def test_structural_pattern_is_read_under_a_users_jit():
    model = jaxmb.models.slider_crank()
    cons = model.constraints
    chosen = []

    @jax.jit
    def solved(q0, scale):
        cfg = _newton._config(cons, q0, 0.0, model.params, 50, False, None, "btf")
        chosen.append(_newton._with_blocks(cons, cfg, q0, 0.0, model.params, "btf").solver)
        # a function closing over a traced value: its pattern is still read (the value is not)
        def scaled(q, t, p):
            return cons(q, t, p) * scale

        return jaxmb.solve(scaled, q0, 0.0, model.params, linear_solver="btf").q

    q = solved(jnp.asarray(model.q0) + 0.01, 2.0)
    assert chosen == ["btf"]  # block steps under the trace, not the LU fallback
    assert float(jnp.max(jnp.abs(cons(q, 0.0, model.params)))) < 1e-12
    M = jnp.asarray(np.triu(np.ones((4, 4))))
    closes = jax.jit(lambda a, q0s: jaxmb.solve_batch(lambda q, t: (a * M) @ q + q**3 - 1.0,
                                                      q0s).q)
    q = closes(2.0, jnp.full((3, 4), 0.3))
    np.testing.assert_allclose(np.asarray((2.0 * M) @ q[0] + q[0] ** 3), 1.0, atol=1e-10)


def test_structural_pattern_of_bfloat16_parts():
    """bfloat16 is not a numpy inexact type: its dependencies must not be dropped."""
    def fn(q):
        x, y = q[0], q[1]
        return jnp.stack([x - (y.astype(jnp.bfloat16) * jnp.bfloat16(3.0)).astype(q.dtype),
                          y - 0.5 * x])

    P = jacobian_pattern(fn, np.zeros(2))
    assert P.all()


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


def test_btf_structure_recovers_the_blocks(rng):
    sizes = [1, 3, 1, 2, 4, 1]
    _, P = _block_triangular(rng, sizes)
    blocks = _linalg.btf_structure(P)
    assert sorted(len(c) for _, c in blocks.blocks) == sorted(sizes)
    # solving order: no row of a block has an entry in the columns of a later block
    seen = set()
    for rows, cols in blocks.blocks:
        seen |= set(cols)
        for i in rows:
            assert set(np.flatnonzero(P[i])) <= seen
    assert _linalg.btf_pays(blocks) and blocks.largest == 4


def test_btf_structure_rejects_what_it_cannot_order():
    assert _linalg.btf_structure(np.ones((3, 4), bool)) is None
    assert _linalg.btf_structure(np.zeros((0, 0), bool)) is None
    P = np.eye(6, dtype=bool)
    P[:, 2] = False  # an empty column: structurally singular
    assert _linalg.btf_structure(P) is None
    P = np.eye(6, dtype=bool)
    P[3, :] = True
    P[:, 3] = True
    P[3, 3] = False  # a full row and column but no perfect matching through them...
    P[0, 3] = P[1, 3] = False
    assert _linalg.btf_structure(P) is not None  # ...still has one: row 3 takes column 0, etc.
    assert not _linalg.btf_pays(_linalg.btf_structure(np.ones((6, 6), bool)))  # one block
    assert not _linalg.btf_pays(_linalg.btf_structure(
        _block_triangular(np.random.default_rng(0), [2, 9])[1]))  # a block of 9 > 8
    # many small blocks, but too many coordinates to unroll (compile time)
    assert not _linalg.btf_pays(_linalg.btf_structure(np.eye(_linalg.BTF_MAX_N + 1, dtype=bool)))
    assert _linalg.btf_pays(_linalg.btf_structure(np.eye(_linalg.BTF_MAX_N, dtype=bool)))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_btf_steps_solve_like_numpy(rng, dtype):
    B = 9
    A, P = _block_triangular(rng, [1, 2, 1, 3, 1], B)
    n = A.shape[1]
    blocks = _linalg.btf_structure(P)
    rows, cols = np.nonzero(P)
    # a zero on a block's diagonal, which partial pivoting must step round
    i, k = next((i, k) for r_, c_ in blocks.blocks if len(c_) == 2 for i in r_ for k in c_)
    A[:, i, k] = 0.0
    A[:, 4] *= 1e6  # badly scaled rows and columns: the equilibration copes
    A[:, :, 2] *= 1e-5
    r = rng.normal(size=(B, n))
    singular_block = next(c for _, c in blocks.blocks if len(c) == 1)
    A[3][:, singular_block] = 0.0  # a singular lane (a 1x1 block that is zero)
    A[5, rows[0], cols[0]] = np.nan  # a non-finite lane

    @jax.jit
    def steps(a, b):
        return _linalg.btf_newton_steps(jnp.moveaxis(a, 0, -1), b, blocks)

    dq, singular, scale, finite = map(np.asarray, steps(A.astype(dtype), r.astype(dtype)))
    assert list(np.flatnonzero(singular)) == [3, 5]
    assert list(np.flatnonzero(~finite)) == [5]
    np.testing.assert_array_equal(dq[[3, 5]], 0.0)
    tol = 1e-9 if dtype == np.float64 else 2e-3
    good = sorted(set(range(B)) - {3, 5})
    np.testing.assert_allclose(scale[good], np.abs(A[good]).sum(axis=2).max(axis=1),
                               rtol=1e-6)
    for k in good:
        want = np.linalg.solve(A[k], -r[k])
        np.testing.assert_allclose(dq[k], want, rtol=tol, atol=tol * np.abs(want).max())
    # the dense LU step of jaxmb flags the same lanes
    dense = jax.vmap(lambda a, b: _linalg.newton_step(a, b, "lu", None, jnp.all(jnp.isfinite(a))))
    assert list(np.asarray(dense(A, r)[1])) == list(singular)


def test_btf_steps_under_vmap_and_grad(rng):
    A, P = _block_triangular(rng, [2, 1, 3], 6)
    n = A.shape[1]
    blocks = _linalg.btf_structure(P)
    r = rng.normal(size=(6, n))

    def steps(a, b):  # a: (B, n, n)
        return _linalg.btf_newton_steps(jnp.moveaxis(a, 0, -1), b, blocks)[0]

    f = jax.vmap(steps)
    np.testing.assert_allclose(np.asarray(f(A.reshape(2, 3, n, n), r.reshape(2, 3, n))),
                               np.asarray(steps(A, r)).reshape(2, 3, n), rtol=1e-12)
    g = jax.grad(lambda b: steps(A[:1], b[None])[0, 0])(jnp.asarray(r[0]))
    np.testing.assert_allclose(np.asarray(g), -np.linalg.inv(A[0])[0], rtol=1e-9, atol=1e-12)


def _config(model, solver="auto"):
    cons = model.constraints
    n = len(model.q0)
    q0s = np.asarray(model.q0, float)[None] + np.zeros((8, n))
    cfg = _newton._config(cons, jnp.zeros(n), 0.0, model.params, 50, False, None, solver)
    cfg = _newton._with_band(cons, cfg, q0s, 0.0, model.params, solver)
    if cfg.solver != "band":
        cfg = _newton._with_blocks(cons, cfg, jnp.zeros(n), 0.0, model.params, solver)
    return cfg


def _coupled_model():
    def fn(q, t):
        return jnp.stack([q[0] + q[1] ** 2 - 1.0, q[0] * q[1] - 0.2])

    return jaxmb.models.Model(jaxmb.Constraints(fn), np.array([0.9, 0.3]), ("x", "y"), None)


def test_auto_picks_block_substitution_where_it_pays():
    assert _config(jaxmb.models.slider_crank()).solver == "btf"
    assert _config(jaxmb.models.four_bar()).solver == "btf"
    assert _config(jaxmb.models.spatial_slider_crank()).solver == "lu"  # a block of 10
    assert _config(jaxmb.models.closed_chain(10)).solver == "band"  # chains: banded steps
    assert _config(jaxmb.models.seed_task4()).solver == "btf"  # two 1x1 blocks
    # n <= 4 and one block: unrolled elimination
    assert _config(_coupled_model()).solver == "gauss"
    assert _config(jaxmb.models.slider_crank(), "lu").solver == "lu"


@pytest.mark.parametrize("name", ["slider_crank", "four_bar", "seed_task4"])
def test_block_solves_agree_with_dense_lu(name):
    model = getattr(jaxmb.models, name)()
    rng = np.random.default_rng(3)
    q0s = np.asarray(model.q0) + 0.1 * rng.normal(size=(500, len(model.q0)))
    q0s[7] = np.nan
    t = 0.4
    btf = jaxmb.solve_batch(model.constraints, q0s, t, model.params)  # "auto"
    lu = jaxmb.solve_batch(model.constraints, q0s, t, model.params, linear_solver="lu")
    assert_agrees_with_lu(model.constraints, t, model.params, btf, lu, nonfinite=7)


def test_a_numerically_singular_block_is_reported_singular():
    """Two equations in (x, y) with proportional gradients everywhere, and z on its own:
    structurally a 2x2 block and a 1x1 (block steps are taken), numerically singular; block
    steps must say so, as dense LU does. A structurally singular C (two rows in one column
    only) has no block structure and takes LU steps."""

    def fn(q, t):
        x, y, z = q
        return jnp.stack([x + y**3 - 1.0, 2.0 * x + 2.0 * y**3 - 2.5, z**2 - 1.0])

    cons = jaxmb.Constraints(fn)
    cfg = _newton._config(cons, jnp.zeros(3), 0.0, None, 50, False, None, "auto")
    assert _newton._with_blocks(cons, cfg, jnp.zeros(3), 0.0, None, "auto").solver == "btf"
    q0s = 1.0 + 0.3 * np.random.default_rng(0).normal(size=(16, 3))
    for solver in ("auto", "lu"):
        sol = jaxmb.solve_batch(cons, q0s, 0.0, linear_solver=solver)
        assert set(np.asarray(sol.status).tolist()) == {Status.SINGULAR_JACOBIAN}

    def twice(q, t):
        return jnp.stack([q[0] - 1.0, 2.0 * q[0] - 2.0, q[1] + q[2], q[2] - 0.5])[:3]

    twice_cons = jaxmb.Constraints(twice)
    cfg = _newton._config(twice_cons, jnp.zeros(3), 0.0, None, 50, False, None, "btf")
    assert _newton._with_blocks(twice_cons, cfg, jnp.zeros(3), 0.0, None,
                                "btf").solver == "lu"


def test_single_solve_with_blocks_and_its_gradient():
    model = jaxmb.models.slider_crank()
    assert_single_solve_and_gradient(model, jnp.asarray(model.q0) + 0.02, 0.3, "rod", "btf")


def test_traced_solve_batch_and_float32_take_block_steps(monkeypatch):
    model = jaxmb.models.slider_crank()
    q0s = np.asarray(model.q0) + 0.05 * np.random.default_rng(1).normal(size=(64, 9))
    ref = jaxmb.solve_batch(model.constraints, q0s, 0.0, model.params, linear_solver="lu")
    solvers = []
    real = _newton._with_blocks

    def spy(*args):
        cfg = real(*args)
        solvers.append(cfg.solver)
        return cfg

    monkeypatch.setattr(_newton, "_with_blocks", spy)
    traced = jax.jit(lambda q: jaxmb.solve_batch(model.constraints, q, 0.0, model.params).q)
    np.testing.assert_allclose(np.asarray(traced(q0s)), np.asarray(ref.q), atol=1e-10)
    assert solvers == ["btf"]
    sol = jaxmb.solve_batch(model.constraints, q0s.astype(np.float32), 0.0, model.params)
    assert sol.q.dtype == jnp.float32 and np.asarray(sol.converged).all()


def test_btf_option_errors_and_fallback():
    model = jaxmb.models.slider_crank()
    with pytest.raises(ValueError, match="full Newton steps only"):
        jaxmb.solve_batch(model.constraints, model.q0[None], 0.0, model.params,
                          linear_solver="btf", jacobian_every=3)
    with pytest.raises(ValueError, match="needs a square system"):
        jaxmb.solve(lambda q, t: q[:2] - 1.0, jnp.zeros(3), linear_solver="btf")
    # every equation couples every coordinate: one block, unrolled up to 8, dense LU above
    def dense(q, t):
        return jnp.sin(jnp.sum(q) * jnp.arange(1.0, q.size + 1.0)) + q - 0.5

    for n, solver in ((6, "btf"), (10, "lu")):
        cons = jaxmb.Constraints(dense)
        cfg = _newton._config(cons, jnp.zeros(n), 0.0, None, 50, False, None, "btf")
        cfg = _newton._with_blocks(cons, cfg, jnp.zeros(n), 0.0, None, "btf")
        assert cfg.solver == solver
        if solver == "btf":
            assert not _linalg.btf_pays(cfg.blocks)  # "auto" would not take it
            q = jaxmb.solve(cons, jnp.zeros(n), linear_solver="btf").q
            assert float(jnp.max(jnp.abs(dense(q, 0.0)))) < 1e-12
