"""Every constraint term against sympy, and under jit, vmap and grad.

Reference: each system is also written for sympy, whose exact derivatives (C_q by
``Matrix.jacobian``, the second-order terms by differentiating those again) are lambdified to
NumPy and evaluated at many random states. The sympy derivation runs once per module.

Tolerance: ``_RTOL = 1e-12``, normwise per state: ``max|jax - sympy| <= 1e-12 * max(1, max|sympy|)``
over the entries of one term at one state. Rounding of a sum grows with its largest term, not
with its result, so a per-entry relative test would fail on entries that cancel to near zero;
the floor of 1 keeps terms that vanish identically (C_tt of a system linear in t) testable.
"""

from __future__ import annotations

import dataclasses
import functools
import zlib
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import sympy as sp

import jaxmb

_RTOL = 1e-12  # float64 agreement with sympy, normwise per state (see module docstring)
_FD_RTOL = 1e-6  # central differences with step 1e-5: truncation ~1e-10, rounding ~1e-11
_F32_RTOL = 2e-5  # float32 against float64: a few hundred eps32 through two derivatives
_BATCH = 128  # random states per system


# ---------------------------------------------------------------------------------------------
# the systems, written once for both JAX and sympy through a tiny namespace


class _Jax:
    sin, cos, sqrt, exp, stack = jnp.sin, jnp.cos, jnp.sqrt, jnp.exp, jnp.stack


class _Sym:
    sin, cos, sqrt, exp = sp.sin, sp.cos, sp.sqrt, sp.exp

    @staticmethod
    def stack(xs):
        return list(xs)


def _seed3_sym(q, t, p, lib):
    """The seed's eq. (11), written for sympy (the JAX side is jaxmb.models.seed_task3)."""
    x, y, z, phi1, phi2, phi3 = q
    return [x**2 + y + sp.sqrt(z) + sp.sin(phi1),
            x * y + x * z + y * sp.sin(phi3) + t**3,
            sp.sin(phi2) + x ** sp.Rational(3, 2) + t]


def _rheonomic(q, t, p, lib):
    """Square (4 x 4), explicitly time dependent, params {"a": (3,), "k": (), "w": ()}."""
    u, v, w, th = q
    a, k, om = p["a"], p["k"], p["w"]
    return lib.stack([
        u * lib.cos(th) + v * lib.sin(th) - a[0] * lib.cos(om * t),
        u * v * lib.exp(-k * t) - a[1] * lib.sin(th + t),
        v**2 + w**3 * t + a[2] * lib.sqrt(1 + u**2 * t**2),
        th - om * t - a[0] * lib.sin(2 * t) * v * w,
    ])


def _chain_tip(q, t, p, lib):
    """Non-square, m = 2 < n = 7 (reverse mode under jacobian="auto"): the tip of a planar
    7-link serial chain follows a moving target. params = (lengths (7,), radius, omega)."""
    lengths, radius, om = p
    x = y = angle = 0
    for i in range(7):
        angle = angle + q[i]
        x = x + lengths[i] * lib.cos(angle)
        y = y + lengths[i] * lib.sin(angle)
    return lib.stack([x - radius * lib.cos(om * t) - 0.1 * t**2,
                      y - radius * lib.sin(om * t) * lib.exp(-0.2 * t)])


def _beacons(q, t, p, lib):
    """Non-square, m = 5 > n = 3: a point's smoothed ranges to 5 moving beacons.
    params = {"b": (5, 3) positions at t = 0, "v": (5, 3) velocities, "r": (5,) ranges}."""
    out = []
    for i in range(5):
        d2 = 1
        for k in range(3):
            pos = p["b"][i][k] + p["v"][i][k] * t + 0.05 * k * t**2
            d2 = d2 + (q[k] - pos) ** 2
        out.append(lib.sqrt(d2) - p["r"][i])
    return lib.stack(out)


def _slider_crank(q, t, p, lib):
    """Planar slider-crank in absolute coordinates, q = [x1, y1, th1, x2, y2, th2, x3, y3, th3]
    (centres of mass and angles of crank, rod, slider). The crank turns about the origin, the
    rod joins its tip to the slider's pin, the slider moves along the line y = e, and the crank
    angle is driven as th0 + omega t + alpha t^2 / 2. Square, 9 x 9. params = dict of scalars.
    """
    x1, y1, th1, x2, y2, th2, x3, y3, th3 = q
    l1, l2, e = p["l1"], p["l2"], p["e"]
    h1, h2 = l1 / 2, l2 / 2
    return lib.stack([
        x1 - h1 * lib.cos(th1),                           # revolute crank-ground at O
        y1 - h1 * lib.sin(th1),
        x1 + h1 * lib.cos(th1) - x2 + h2 * lib.cos(th2),  # revolute crank tip-rod start
        y1 + h1 * lib.sin(th1) - y2 + h2 * lib.sin(th2),
        x2 + h2 * lib.cos(th2) - x3,                      # revolute rod end-slider
        y2 + h2 * lib.sin(th2) - y3,
        y3 - e,                                           # translational: slider on y = e
        th3,                                              # ... without rotating
        th1 - p["th0"] - p["omega"] * t - p["alpha"] * t**2 / 2,  # driver
    ])


def _uniform(rng, lo, hi, shape):
    return rng.uniform(lo, hi, size=shape)


@dataclasses.dataclass(frozen=True)
class System:
    name: str
    n: int
    sym: Callable[..., list]            # sym(q, t, params, _Sym) -> m sympy expressions
    fn: Callable[..., Any]              # the JAX constraint function
    sample_q: Callable[[Any, int], np.ndarray]
    sample_params: Callable[[Any, int], Any] | None  # batch of params, leading axis B


def _jax_fn(build):
    def fn(q, t, params):
        return build(q, t, params, _Jax)

    fn.__name__ = build.__name__.strip("_")
    return fn


SYSTEMS = {
    "seed_task3": System(
        "seed_task3", 6, _seed3_sym, jaxmb.models.seed_task3().constraints.fn,
        # domain: x >= 0, z > 0; kept off the boundary where C_q and gamma blow up
        lambda rng, b: np.column_stack([_uniform(rng, 0.2, 3.0, b), _uniform(rng, -2, 2, b),
                                        _uniform(rng, 0.2, 3.0, b),
                                        _uniform(rng, -3, 3, (b, 3))]),
        None),
    "rheonomic": System(
        "rheonomic", 4, _rheonomic, _jax_fn(_rheonomic),
        lambda rng, b: _uniform(rng, -2, 2, (b, 4)),
        lambda rng, b: {"a": _uniform(rng, 0.5, 2, (b, 3)), "k": _uniform(rng, 0.1, 1, b),
                        "w": _uniform(rng, 0.5, 3, b)}),
    "chain_tip": System(
        "chain_tip", 7, _chain_tip, _jax_fn(_chain_tip),
        lambda rng, b: _uniform(rng, -np.pi, np.pi, (b, 7)),
        lambda rng, b: (_uniform(rng, 0.2, 1.0, (b, 7)), _uniform(rng, 0.5, 2, b),
                        _uniform(rng, 0.5, 3, b))),
    "beacons": System(
        "beacons", 3, _beacons, _jax_fn(_beacons),
        lambda rng, b: _uniform(rng, -3, 3, (b, 3)),
        lambda rng, b: {"b": _uniform(rng, -5, 5, (b, 5, 3)), "v": _uniform(rng, -1, 1, (b, 5, 3)),
                        "r": _uniform(rng, 1, 4, (b, 5))}),
    "slider_crank": System(
        "slider_crank", 9, _slider_crank, _jax_fn(_slider_crank),
        lambda rng, b: np.column_stack([_uniform(rng, -1, 1, (b, 2)),
                                        _uniform(rng, -np.pi, np.pi, b),
                                        _uniform(rng, -1, 1, (b, 2)),
                                        _uniform(rng, -np.pi, np.pi, b),
                                        _uniform(rng, -1, 1, (b, 2)),
                                        _uniform(rng, -np.pi, np.pi, b)]),
        lambda rng, b: {"l1": _uniform(rng, 0.1, 0.4, b), "l2": _uniform(rng, 0.5, 1.0, b),
                        "e": _uniform(rng, -0.05, 0.05, b), "th0": _uniform(rng, -1, 1, b),
                        "omega": _uniform(rng, 0.5, 5, b), "alpha": _uniform(rng, -2, 2, b)}),
}

TERMS = ("C", "C_q", "C_t", "C_qt", "C_tt", "quadratic_velocity_term", "C_dot", "C_ddot",
         "velocity_rhs", "acceleration_rhs")
# which of (q, q_dot, q_ddot) each term takes before (t, params)
_STATE_ARGS = {"quadratic_velocity_term": 2, "C_dot": 2, "acceleration_rhs": 2, "C_ddot": 3}


def _method(cons, term):
    return cons if term == "C" else getattr(cons, term)


def _args(term, q, qd, qdd, t, params):
    k = _STATE_ARGS.get(term, 1)
    return (q, qd, qdd)[:k] + (t, params)


# ---------------------------------------------------------------------------------------------
# sympy references


class Reference:
    """Lambdified sympy terms of one system; ``self(term, q, qd, qdd, t, params)`` evaluates
    a term at a batch of states (leading axis B on every array and params leaf)."""

    def __init__(self, system: System, params_template):
        n = system.n
        q = sp.symbols(f"q0:{n}", real=True)
        qd = sp.symbols(f"qd0:{n}", real=True)
        qdd = sp.symbols(f"qdd0:{n}", real=True)
        t = sp.Symbol("t", real=True)
        leaves, self.treedef = jax.tree_util.tree_flatten(params_template)
        psyms, sym_leaves = [], []
        for j, leaf in enumerate(leaves):
            shape = np.shape(leaf)
            syms = np.array(sp.symbols(f"p{j}_0:{max(1, int(np.prod(shape)))}", real=True),
                            dtype=object)
            psyms.extend(syms)
            sym_leaves.append(syms.reshape(shape) if shape else syms[0])
        p = None if params_template is None else jax.tree_util.tree_unflatten(
            self.treedef, sym_leaves)

        Q, QD, QDD = sp.Matrix(q), sp.Matrix(qd), sp.Matrix(qdd)
        C = sp.Matrix(system.sym(list(q), t, p, _Sym))
        Cq = C.jacobian(Q)
        Ct = C.diff(t)
        Cqt = Ct.jacobian(Q)
        Ctt = Ct.diff(t)
        quad = (Cq * QD).jacobian(Q) * QD
        terms = {
            "C": C, "C_q": Cq, "C_t": Ct, "C_qt": Cqt, "C_tt": Ctt,
            "quadratic_velocity_term": quad,
            "C_dot": Cq * QD + Ct,
            "C_ddot": Cq * QDD + quad + 2 * Cqt * QD + Ctt,
            "velocity_rhs": -Ct,
            "acceleration_rhs": -(quad + 2 * Cqt * QD + Ctt),
        }
        self.m = C.shape[0]
        self.shapes = {k: v.shape for k, v in terms.items()}
        args = [*q, *qd, *qdd, t, *psyms]
        self.exprs = terms
        self.symbols = dict(q=q, qd=qd, qdd=qdd, t=t, p=psyms)
        self.funcs = {k: sp.lambdify(args, list(v), modules="numpy", cse=True)
                      for k, v in terms.items()}

    def _columns(self, q, qd, qdd, t, params):
        b = q.shape[0]
        cols = [*q.T, *qd.T, *qdd.T, np.broadcast_to(t, (b,))]
        if params is not None:
            for leaf in jax.tree_util.tree_leaves(params):
                cols.extend(np.asarray(leaf, float).reshape(b, -1).T)
        return cols

    def __call__(self, term, q, qd, qdd, t, params):
        b = q.shape[0]
        vals = self.funcs[term](*self._columns(q, qd, qdd, t, params))
        out = np.stack([np.broadcast_to(np.asarray(v, float), (b,)) for v in vals], axis=-1)
        shape = self.shapes[term]
        return out.reshape((b,) + (shape if shape[1] > 1 else shape[:1]))


@dataclasses.dataclass
class Case:
    system: System
    ref: Reference
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    t: np.ndarray
    params: Any  # batched (leading axis B) or None

    def one(self, i=0):
        p = None if self.params is None else jax.tree_util.tree_map(lambda x: x[i], self.params)
        return self.q[i], self.qd[i], self.qdd[i], self.t[i], p

    def ref_at(self, term, q, qd, qdd, t, params):
        """Reference for one state (unbatched arguments)."""
        p = None if params is None else jax.tree_util.tree_map(lambda x: np.asarray(x)[None],
                                                                 params)
        return self.ref(term, q[None], qd[None], qdd[None], np.atleast_1d(t), p)[0]


@functools.cache
def _make_case(name):
    """Random states and the sympy reference of one system, built once per test run."""
    system = SYSTEMS[name]
    rng = np.random.default_rng(zlib.crc32(system.name.encode()))
    b = _BATCH
    params = None if system.sample_params is None else system.sample_params(rng, b)
    template = None if params is None else jax.tree_util.tree_map(lambda x: x[0], params)
    ref = Reference(system, template)
    return Case(system, ref, system.sample_q(rng, b), rng.normal(size=(b, system.n)),
                rng.normal(size=(b, system.n)), _uniform(rng, -2, 2, b), params)


@pytest.fixture(scope="module", params=list(SYSTEMS))
def case(request):
    """Every system."""
    return _make_case(request.param)


# The transformation tests compile one function per term and argument, so they run on a square
# system with a dict of array params (forward-mode Jacobians) and a non-square one with tuple
# params (reverse-mode Jacobians); the all-at-once vmap of test_term_matches_sympy covers the rest.
@pytest.fixture(scope="module", params=["rheonomic", "chain_tip"])
def tcase(request):
    return _make_case(request.param)


# exact (sympy) derivatives of gamma with respect to params and state: systems whose symbolic
# differentiation stays quick (beacons has 35 params)
@pytest.fixture(scope="module", params=["rheonomic", "chain_tip", "slider_crank"])
def pcase(request):
    return _make_case(request.param)


def assert_close(actual, expected, rtol=_RTOL):
    """Normwise per state: max over a term's entries of |actual - expected| within
    rtol * max(1, max |expected|). ``actual``/``expected`` have the batch as leading axis."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    assert np.all(np.isfinite(actual)), "non-finite values"
    axes = tuple(range(1, actual.ndim))
    err = np.max(np.abs(actual - expected), axis=axes)
    scale = np.maximum(1.0, np.max(np.abs(expected), axis=axes))
    worst = int(np.argmax(err / scale))
    assert np.all(err <= rtol * scale), (
        f"state {worst}: error {err[worst]:.3e} against scale {scale[worst]:.3e} "
        f"(relative {err[worst] / scale[worst]:.3e} > {rtol:.0e})")


def _batched(term, cons, case):
    """jit(vmap(term)) over every argument at once: q, q_dot, q_ddot, t and params."""
    f = jax.jit(jax.vmap(_method(cons, term)))
    return f(*_args(term, case.q, case.qd, case.qdd, case.t, case.params))


# ---------------------------------------------------------------------------------------------
# agreement with sympy


@pytest.mark.parametrize("term", TERMS)
def test_term_matches_sympy(case, term):
    cons = jaxmb.Constraints(case.system.fn)
    got = _batched(term, cons, case)
    want = case.ref(term, case.q, case.qd, case.qdd, case.t, case.params)
    assert_close(got, want)


@pytest.mark.parametrize("mode", ["fwd", "rev"])
@pytest.mark.parametrize("term", ["C_q", "C_qt"])
def test_jacobian_modes_match_sympy(case, term, mode):
    cons = jaxmb.Constraints(case.system.fn, jacobian=mode)
    got = _batched(term, cons, case)
    assert_close(got, case.ref(term, case.q, case.qd, case.qdd, case.t, case.params))


def test_eager_single_state_matches_sympy():
    """No jit, no vmap: the plain call path, one state, every term (op-by-op dispatch is
    slow, so one system: the seed's)."""
    case = _make_case("seed_task3")
    cons = jaxmb.Constraints(case.system.fn)
    args = case.one(3)
    for term in ("C", "C_q", "C_qt", "C_tt", "acceleration_rhs", "C_ddot"):
        got = _method(cons, term)(*_args(term, *args))
        assert_close(np.asarray(got)[None], case.ref_at(term, *args)[None])


def test_shapes(case):
    cons = jaxmb.Constraints(case.system.fn)
    q, qd, qdd, t, p = case.one()
    m, n = case.ref.m, case.system.n
    for term in TERMS:
        want = (m, n) if term in ("C_q", "C_qt") else (m,)
        got = jax.eval_shape(_method(cons, term), *_args(term, q, qd, qdd, t, p))
        assert got.shape == want, term


def test_float32_follows_dtype(case):
    """float32 inputs give float32 terms, accurate to float32 rounding."""
    cons = jaxmb.Constraints(case.system.fn)
    p32 = None if case.params is None else jax.tree_util.tree_map(
        lambda x: np.asarray(x, np.float32), case.params)
    for term in ("C_q", "acceleration_rhs"):
        f = jax.jit(jax.vmap(_method(cons, term)))
        got = f(*_args(term, case.q.astype(np.float32), case.qd.astype(np.float32),
                       case.qdd.astype(np.float32), case.t.astype(np.float32), p32))
        assert got.dtype == jnp.float32, term
        # reference at the float32-rounded inputs, so only arithmetic rounding differs
        want = case.ref(term, *(np.asarray(a, np.float32).astype(float) for a in
                                (case.q, case.qd, case.qdd, case.t)),
                        None if p32 is None else jax.tree_util.tree_map(
                            lambda x: x.astype(float), p32))
        assert_close(got, want, rtol=_F32_RTOL)


# ---------------------------------------------------------------------------------------------
# transformations: jit, vmap over each argument alone, grad with respect to params


@pytest.mark.parametrize("term", TERMS)
def test_jit_matches_sympy(tcase, term):
    case = tcase
    cons = jaxmb.Constraints(case.system.fn)
    args = case.one(5)
    got = jax.jit(_method(cons, term))(*_args(term, *args))
    assert_close(np.asarray(got)[None], case.ref_at(term, *args)[None])


_VMAP_AXES = ("q", "q_dot", "t", "params")


@pytest.mark.parametrize("term", TERMS)
def test_vmap_each_argument(term):
    """Batch one argument at a time (the others fixed at state 0) and compare to sympy, on the
    non-square system with tuple params and reverse-mode Jacobians."""
    case = _make_case("chain_tip")
    cons = jaxmb.Constraints(case.system.fn)
    k = _STATE_ARGS.get(term, 1)
    b = 16
    q0, qd0, qdd0, t0, p0 = case.one(0)
    for axis in _VMAP_AXES:
        if axis == "q_dot" and k < 2:
            continue
        if axis == "params" and p0 is None:
            continue
        q = case.q[:b] if axis == "q" else np.broadcast_to(q0, (b, case.system.n))
        qd = case.qd[:b] if axis == "q_dot" else np.broadcast_to(qd0, (b, case.system.n))
        qdd = np.broadcast_to(qdd0, (b, case.system.n))
        t = case.t[:b] if axis == "t" else np.broadcast_to(t0, (b,))
        p = (jax.tree_util.tree_map(lambda x: x[:b], case.params) if axis == "params"
             else None if p0 is None else jax.tree_util.tree_map(
                 lambda x: np.broadcast_to(x, (b,) + np.shape(x)), p0))
        keys = ("q", "q_dot", "q_ddot", "t", "params")
        full = dict(zip(keys, (q, qd, qdd, t, p), strict=True))
        single = dict(zip(keys, (q0, qd0, qdd0, t0, p0), strict=True))
        names = ("q", "q_dot", "q_ddot")[:k] + ("t", "params")
        call_args = tuple(full[a] if a == axis else single[a] for a in names)
        in_axes = tuple(0 if a == axis else None for a in names)
        got = jax.jit(jax.vmap(_method(cons, term), in_axes=in_axes))(*call_args)
        assert_close(got, case.ref(term, q, qd, qdd, t, p))


def _fd_grad(f, params, h=1e-5):
    """Central differences of the scalar f with respect to every entry of every leaf."""
    leaves, treedef = jax.tree_util.tree_flatten(params)
    grads = []
    for j, leaf in enumerate(leaves):
        leaf = np.asarray(leaf, float)
        g = np.zeros_like(leaf)
        for idx in np.ndindex(leaf.shape):
            def at(delta, j=j, idx=idx):
                moved = [np.array(x, float) for x in leaves]
                moved[j][idx] += delta
                return float(f(jax.tree_util.tree_unflatten(treedef, moved)))
            step = h * max(1.0, abs(leaf[idx]))
            g[idx] = (at(step) - at(-step)) / (2 * step)
        grads.append(g)
    return jax.tree_util.tree_unflatten(treedef, grads)


@pytest.mark.parametrize("term", TERMS)
def test_grad_wrt_params_matches_finite_differences(tcase, term):
    case = tcase
    cons = jaxmb.Constraints(case.system.fn)
    q, qd, qdd, t, p = case.one(7)
    shape = case.ref.shapes[term]
    w = np.random.default_rng(1).normal(size=shape if shape[1] > 1 else shape[:1])

    def loss(params):
        return jnp.sum(w * _method(cons, term)(*_args(term, q, qd, qdd, t, params)))

    loss_jit = jax.jit(loss)
    got = jax.jit(jax.grad(loss))(p)
    want = _fd_grad(loss_jit, p)
    for g, fd in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want),
                     strict=True):
        np.testing.assert_allclose(g, fd, rtol=_FD_RTOL,
                                   atol=_FD_RTOL * max(1.0, np.max(np.abs(fd))))


def test_grad_wrt_params_matches_sympy(pcase):
    """Exact check of one reverse-over-forward-over-forward path: d gamma / d params."""
    case = pcase
    cons = jaxmb.Constraints(case.system.fn)
    q, qd, qdd, t, p = case.one(9)
    got = jax.jacrev(cons.acceleration_rhs, argnums=3)(q, qd, t, p)
    got = np.concatenate([np.asarray(g).reshape(case.ref.m, -1)
                          for g in jax.tree_util.tree_leaves(got)], axis=1)
    gamma = case.ref.exprs["acceleration_rhs"]
    syms = case.ref.symbols
    jac = gamma.jacobian(sp.Matrix(syms["p"]))
    f = sp.lambdify([*syms["q"], *syms["qd"], syms["t"], *syms["p"]], jac, modules="numpy")
    pcols = [float(x) for leaf in jax.tree_util.tree_leaves(p) for x in np.ravel(leaf)]
    want = np.asarray(f(*q, *qd, t, *pcols), float)
    assert_close(got[None], want[None])


@pytest.mark.parametrize("name", ["rheonomic", "slider_crank"])
def test_derivatives_wrt_state_and_time(name):
    """jacfwd of gamma with respect to q, q_dot and t (one more level of AD) vs sympy."""
    case = _make_case(name)
    cons = jaxmb.Constraints(case.system.fn)
    q, qd, qdd, t, p = case.one(11)
    gamma = case.ref.exprs["acceleration_rhs"]
    syms = case.ref.symbols
    args = [*syms["q"], *syms["qd"], syms["t"], *syms["p"]]
    pcols = [] if p is None else [float(x) for leaf in jax.tree_util.tree_leaves(p)
                                  for x in np.ravel(leaf)]
    got = jax.jit(jax.jacfwd(cons.acceleration_rhs, argnums=(0, 1, 2)))(q, qd, t, p)
    for g, wrt in zip(got, (syms["q"], syms["qd"], [syms["t"]]), strict=True):
        f = sp.lambdify(args, gamma.jacobian(sp.Matrix(wrt)), modules="numpy")
        want = np.asarray(f(*q, *qd, t, *pcols), float).reshape(np.shape(g))
        assert_close(np.asarray(g)[None], want[None])


# ---------------------------------------------------------------------------------------------
# the seed's task 3 as the report wrote it (with the correction of C_ddot row 2)


def _seed_report(q, qd, qdd, t):
    x, y, z, p1, p2, p3 = q.T
    xd, yd, zd, p1d, p2d, p3d = qd.T
    xdd, ydd, zdd, p1dd, p2dd, p3dd = qdd.T
    c_dot = np.stack([
        yd + 2 * xd * x + p1d * np.cos(p1) + zd / (2 * np.sqrt(z)),
        3 * t**2 + xd * (y + z) + zd * x + yd * (x + np.sin(p3)) + p3d * y * np.cos(p3),
        p2d * np.cos(p2) + 3 * xd * np.sqrt(x) / 2 + 1,
    ], axis=-1)
    c_ddot = np.stack([
        ydd - p1d**2 * np.sin(p1) + 2 * xdd * x + p1dd * np.cos(p1) + zdd / (2 * np.sqrt(z))
        + 2 * xd**2 - zd**2 / (4 * z**1.5),
        6 * t + x * (ydd + zdd) + xdd * (y + z) + ydd * np.sin(p3)
        + y * (p3dd * np.cos(p3) - p3d**2 * np.sin(p3)) + 2 * yd * p3d * np.cos(p3)
        + 2 * xd * yd + 2 * xd * zd,
        p2dd * np.cos(p2) - p2d**2 * np.sin(p2) + 3 * xdd * np.sqrt(x) / 2
        + 3 * xd**2 / (4 * np.sqrt(x)),
    ], axis=-1)
    return c_dot, c_ddot


def test_seed_task3_matches_the_corrected_report(rng):
    cons = jaxmb.models.seed_task3().constraints
    b = 64
    q = SYSTEMS["seed_task3"].sample_q(rng, b)
    qd, qdd, t = rng.normal(size=(b, 6)), rng.normal(size=(b, 6)), rng.uniform(-2, 2, b)
    want_dot, want_ddot = _seed_report(q, qd, qdd, t)
    assert_close(jax.jit(jax.vmap(cons.C_dot))(q, qd, t), want_dot)
    assert_close(jax.jit(jax.vmap(cons.C_ddot))(q, qd, qdd, t), want_ddot)


def test_c_ddot_is_the_second_total_derivative_along_a_trajectory():
    """Along q(t) = q0 + v t + a t^2 / 2 (so q_dot = v + a t, q_ddot = a), sympy's
    d^2/dt^2 C(q(t), t) is C_ddot: a check of the formula itself, not only of the terms."""
    s = sp.Symbol("s", real=True)
    q0 = np.array([1.2, 0.4, 1.5, 0.3, -0.7, 1.1])
    v = np.array([0.3, -0.2, 0.25, 1.0, -0.5, 0.8])
    a = np.array([0.1, 0.5, -0.2, 0.3, 0.2, -0.4])
    path = [sp.nsimplify(q0[i]) + sp.nsimplify(v[i]) * s + sp.nsimplify(a[i]) * s**2 / 2
            for i in range(6)]
    C = sp.Matrix(_seed3_sym(path, s, None, _Sym))
    f = sp.lambdify(s, [C.diff(s), C.diff(s, 2)], modules="numpy")
    cons = jaxmb.models.seed_task3().constraints
    for tt in (0.0, 0.4, 0.9):
        want_dot, want_ddot = (np.asarray(x, float).ravel() for x in f(tt))
        qt, vt = q0 + v * tt + a * tt**2 / 2, v + a * tt
        assert_close(cons.C_dot(qt, vt, tt)[None], want_dot[None])
        assert_close(cons.C_ddot(qt, vt, a, tt)[None], want_ddot[None])


# ---------------------------------------------------------------------------------------------
# the slider-crank: a consistent motion, compared with the closed-form slider position


def test_slider_crank_motion_matches_closed_form():
    """Assemble the slider-crank at several times, solve C_q q_dot = nu and C_q q_ddot = gamma,
    and compare the slider's x, velocity and acceleration with sympy's derivatives of
    x3(t) = l1 cos th + sqrt(l2^2 - (l1 sin th - e)^2), th = th0 + omega t + alpha t^2 / 2."""
    p = {"l1": 0.2, "l2": 0.5, "e": 0.03, "th0": 0.3, "omega": 2.0, "alpha": 0.7}
    cons = jaxmb.Constraints(SYSTEMS["slider_crank"].fn)
    s = sp.Symbol("s", real=True)
    th = p["th0"] + p["omega"] * s + p["alpha"] * s**2 / 2
    x3 = p["l1"] * sp.cos(th) + sp.sqrt(p["l2"] ** 2 - (p["l1"] * sp.sin(th) - p["e"]) ** 2)
    f = sp.lambdify(s, [x3, x3.diff(s), x3.diff(s, 2)], modules="numpy")
    for t in (0.0, 0.37, 1.3, 2.9):
        th1 = p["th0"] + p["omega"] * t + p["alpha"] * t**2 / 2
        ax, ay = p["l1"] * np.cos(th1), p["l1"] * np.sin(th1)
        xb = ax + np.sqrt(p["l2"] ** 2 - (ay - p["e"]) ** 2)
        th2 = np.arctan2(p["e"] - ay, xb - ax)
        q = np.array([ax / 2, ay / 2, th1, ax + p["l2"] / 2 * np.cos(th2),
                      ay + p["l2"] / 2 * np.sin(th2), th2, xb, p["e"], 0.0])
        assert np.max(np.abs(cons(q, t, p))) < 1e-14
        J = np.asarray(cons.C_q(q, t, p))
        qd = np.linalg.solve(J, np.asarray(cons.velocity_rhs(q, t, p)))
        qdd = np.linalg.solve(J, np.asarray(cons.acceleration_rhs(q, qd, t, p)))
        want = np.array(f(t), float)
        np.testing.assert_allclose([q[6], qd[6], qdd[6]], want, rtol=1e-11, atol=1e-12)
        # the motion satisfies the velocity and acceleration level constraints
        assert np.max(np.abs(cons.C_dot(q, qd, t, p))) < 1e-13
        assert np.max(np.abs(cons.C_ddot(q, qd, qdd, t, p))) < 1e-12
        assert tuple(jaxmb.degrees_of_freedom(cons, q, t, p)) == (0, 9, 0)
    # without its driver (the last row) the mechanism keeps one degree of freedom
    free = jaxmb.Constraints(lambda q, t, p: SYSTEMS["slider_crank"].fn(q, t, p)[:8])
    assert tuple(jaxmb.degrees_of_freedom(free, q, t, p)) == (1, 8, 0)


# ---------------------------------------------------------------------------------------------
# cons.batched: one term over a batch of states, in one compiled call


def _shared(case, i=0):
    """The params of state i, shared by the batch (batched terms take shared params), and the
    same params broadcast to the batch for the sympy reference."""
    if case.params is None:
        return None, None
    one = jax.tree_util.tree_map(lambda x: np.asarray(x)[i], case.params)
    return one, jax.tree_util.tree_map(lambda x: np.broadcast_to(x, (_BATCH,) + x.shape), one)


@pytest.mark.parametrize("term", TERMS)
def test_batched_term_matches_sympy(case, term):
    cons = jaxmb.Constraints(case.system.fn)
    p, p_batch = _shared(case)
    f = cons.batched(term)
    got = f(*_args(term, case.q, case.qd, case.qdd, case.t, p))
    want = case.ref(term, case.q, case.qd, case.qdd, case.t, p_batch)
    assert_close(got, want)
    # one time for every state: a scalar t, broadcast
    got = f(*_args(term, case.q, case.qd, case.qdd, 0.7, p))
    want = case.ref(term, case.q, case.qd, case.qdd, np.full(_BATCH, 0.7), p_batch)
    assert_close(got, want)


@pytest.mark.parametrize("term", TERMS)
def test_batched_term_on_columns_matches_sympy(tcase, term):
    """batch_axis=-1: states as columns (n, B) in, the batch as the last axis out."""
    case = tcase
    cons = jaxmb.Constraints(case.system.fn)
    p, p_batch = _shared(case)
    f = cons.batched(term, batch_axis=-1)
    cols = [np.ascontiguousarray(x.T) for x in (case.q, case.qd, case.qdd)]
    got = np.moveaxis(np.asarray(f(*_args(term, *cols, case.t, p))), -1, 0)
    assert_close(got, case.ref(term, case.q, case.qd, case.qdd, case.t, p_batch))


def test_batched_under_jit_vmap_and_grad():
    case = _make_case("rheonomic")
    cons = jaxmb.Constraints(case.system.fn)
    f = cons.batched("acceleration_rhs")
    p, p_batch = _shared(case)
    want = case.ref("acceleration_rhs", case.q, case.qd, case.qdd, case.t, p_batch)
    assert_close(jax.jit(f)(case.q, case.qd, case.t, p), want)
    # vmap over two halves of the batch: q of shape (2, B/2, n) outside, (B/2, n) inside
    halves = [x.reshape((2, _BATCH // 2) + x.shape[1:]) for x in (case.q, case.qd, case.t)]
    got = jax.vmap(f, in_axes=(0, 0, 0, None))(*halves, p)
    assert_close(np.asarray(got).reshape(want.shape), want)
    # grad with respect to the shared params, against central differences
    w = np.random.default_rng(2).normal(size=want.shape)

    def loss(params):
        return jnp.sum(w * f(case.q, case.qd, case.t, params))

    got = jax.grad(loss)(p)
    fd = _fd_grad(jax.jit(loss), p)
    for g, d in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(fd), strict=True):
        np.testing.assert_allclose(g, d, rtol=_FD_RTOL, atol=_FD_RTOL * max(1.0, np.max(np.abs(d))))


def test_batched_float32_follows_q():
    case = _make_case("slider_crank")
    cons = jaxmb.Constraints(case.system.fn)
    p, p_batch = _shared(case)
    p32 = jax.tree_util.tree_map(lambda x: np.float32(x), p)
    got = cons.batched("acceleration_rhs")(case.q.astype(np.float32),
                                           case.qd.astype(np.float32), case.t, p32)
    assert got.dtype == jnp.float32
    want = case.ref("acceleration_rhs", case.q, case.qd, case.qdd, case.t, p_batch)
    assert_close(got, want, rtol=_F32_RTOL)


def test_batched_errors():
    case = _make_case("slider_crank")
    cons = jaxmb.Constraints(case.system.fn)
    p, _ = _shared(case)
    f = cons.batched("acceleration_rhs")
    with pytest.raises(ValueError, match=r"unknown term 'gamma'"):
        cons.batched("gamma")
    with pytest.raises(ValueError, match=r"batch_axis must be 0 .* or -1"):
        cons.batched("C", batch_axis=2)
    with pytest.raises(ValueError, match=r"t must be a scalar or have shape \(128,\)"):
        cons.batched("C", batch_axis=-1)(case.q.T, case.t[:9], p)
    with pytest.raises(ValueError, match=r"q must have shape \(B, n\).*got shape \(9,\)"):
        f(case.q[0], case.qd[0], 0.0, p)
    with pytest.raises(ValueError, match=r"q_dot must have the shape of q"):
        f(case.q, case.qd[:5], 0.0, p)
    with pytest.raises(ValueError, match=r"t must be a scalar or have shape \(128,\)"):
        f(case.q, case.qd, case.t[:5], p)
    with pytest.raises(TypeError, match=r"batched acceleration_rhs: missing a required"):
        f(case.q)
    with pytest.raises(TypeError, match=r"q_dot must be a real floating-point array"):
        f(case.q, np.full(case.q.shape, "x"), 0.0, p)
    # numpy arrays of bfloat16 (an ml_dtypes type, numpy kind "V") are floating arrays
    assert np.isfinite(np.asarray(cons(np.asarray(case.q[0], jnp.bfloat16), 0.0, p))).all()
