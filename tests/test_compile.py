"""How jaxmb compiles its kernels (jaxmb/_compile.py), seen from the public API: the XLA options
it measured are applied only on the jaxlib release they were measured on, can be switched off,
never change a result, and never get in the way of a user's own transformations."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxmb
from jaxmb import _compile


def _slider_crank_batch(B, seed=0):
    """The library's slider-crank model and B guesses scattered about its assembled q0."""
    m = jaxmb.models.slider_crank()
    rng = np.random.default_rng(seed)
    return m, np.asarray(m.q0) + 0.05 * rng.normal(size=(B, len(m.q0)))


def test_options_follow_the_release_and_the_switch(monkeypatch):
    from importlib.metadata import version

    monkeypatch.delenv("JAXMB_XLA_DEFAULTS", raising=False)
    measured = ".".join(version("jaxlib").split(".")[:2]) == _compile.MEASURED_ON
    assert _compile.tuning() == measured
    opts = _compile.kernel_options()
    assert set(opts.items()) <= set(_compile._OPTIONS) and bool(opts) <= measured
    monkeypatch.setenv("JAXMB_XLA_DEFAULTS", "1")
    assert not _compile.tuning() and _compile.kernel_options() == {}
    monkeypatch.setenv("JAXMB_XLA_DEFAULTS", "0")
    assert _compile.kernel_options() == opts


def test_solve_batch_same_results_with_and_without_options(monkeypatch):
    m, q0s = _slider_crank_batch(300)
    q0s[7] = np.nan  # one bad guess, flagged alone either way
    monkeypatch.setenv("JAXMB_XLA_DEFAULTS", "1")
    ref = jaxmb.solve_batch(m.constraints, q0s, 0.3, m.params)
    monkeypatch.setenv("JAXMB_XLA_DEFAULTS", "0")
    got = jaxmb.solve_batch(m.constraints, q0s, 0.3, m.params)
    np.testing.assert_array_equal(np.asarray(got.status), np.asarray(ref.status))
    np.testing.assert_array_equal(np.asarray(got.iterations), np.asarray(ref.iterations))
    ok = np.asarray(ref.converged)
    assert ok.sum() >= 290 and not ok[7]
    # a reduction may be summed in another order: agreement to rounding, not bit for bit
    np.testing.assert_allclose(np.asarray(got.q)[ok], np.asarray(ref.q)[ok], rtol=0,
                               atol=1e-13)


def test_kernels_inline_into_a_users_transformations():
    """solve's kernel under a user's jit with traced and with concrete arguments (a nested jit
    takes no compiler options, so it must inline), vmap and grad."""
    m = jaxmb.models.seed_task4()
    want = np.array([5.0, np.arctan(4 / 3)])
    q0 = jnp.asarray(m.q0)
    np.testing.assert_allclose(jax.jit(lambda q: jaxmb.solve(m.constraints, q,
                                                             params=m.params).q)(q0), want)
    np.testing.assert_allclose(jax.jit(lambda: jaxmb.solve(m.constraints, q0,
                                                           params=m.params).q)(), want)
    np.testing.assert_allclose(jax.vmap(lambda q: jaxmb.solve(m.constraints, q,
                                                              params=m.params).q)(q0[None]),
                               want[None])
    g = jax.grad(lambda h: jaxmb.solve(m.constraints, q0, params={"c": 3.0, "h": h}).q[0])(4.0)
    np.testing.assert_allclose(g, 4.0 / 5.0, rtol=1e-12)


def test_a_batched_term_inlined_into_a_users_jit_times_nothing():
    m, q = _slider_crank_batch(50)
    cons = jaxmb.Constraints(lambda q_, t, p: m.constraints(q_, t, p))  # a fresh function
    f = cons.batched("C")
    want = np.asarray(jax.vmap(lambda x: m.constraints(x, 0.3, m.params))(q))
    np.testing.assert_allclose(jax.jit(lambda: f(q, 0.3, m.params))(), want, atol=1e-14)
    assert not f.choices and not f.timings
    np.testing.assert_allclose(f(q, 0.3, m.params), want, atol=1e-14)
    assert len(f.choices) == 1


def test_the_command_keeps_compiled_programs_on_disk(tmp_path):
    """A second run of the command in a fresh process finds every program it compiles in
    the cache: the directory gains nothing; --no-cache leaves it alone."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, JAXMB_CACHE_DIR=str(tmp_path / "cache"))
    env.pop("JAXMB_NO_CACHE", None)
    command = [sys.executable, "-m", "jaxmb", "analyze", "seed-task4", "--steps", "3"]

    def run(*extra):
        subprocess.run(command + list(extra), env=env, check=True, capture_output=True)
        return sorted(p.name for p in (tmp_path / "cache").rglob("*") if p.is_file())

    first = run()
    assert len(first) > 0
    assert run() == first
    (tmp_path / "other").mkdir()
    env["JAXMB_CACHE_DIR"] = str(tmp_path / "other")
    run("--no-cache")
    assert not any((tmp_path / "other").iterdir())


_STORED_KERNEL_SCRIPT = r"""
import sys, json
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from jax import export
import jaxmb

exports = []
original = export.export
def counting(*a, **k):
    exports.append(1)
    return original(*a, **k)
export.export = counting
if sys.argv[1] != "off":
    jaxmb.enable_compilation_cache(sys.argv[1])

def circle(q, t, params):  # two functions of the same shapes: each must get its own kernel
    return jax.numpy.stack([q[0] ** 2 + q[1] ** 2 - params["r"] ** 2, q[1] - 0.5 * q[0]])

def parabola(q, t, params):
    return jax.numpy.stack([q[1] - q[0] ** 2 + params["r"], q[0] - 2.0 * q[1]])

out = {}
rng = np.random.default_rng(0)
for fn in (circle, parabola):
    q0s = 1.0 + 0.1 * rng.normal(size=(300, 2))
    sol = jaxmb.solve_batch(fn, q0s, 0.0, {"r": 1.5}, atol=1e-12)
    res = np.asarray(jax.vmap(lambda q: fn(q, 0.0, {"r": 1.5}))(sol.q))
    out[fn.__name__] = [np.asarray(sol.q).tolist(), np.asarray(sol.status).tolist(),
                        float(np.max(np.abs(res)))]
m = jaxmb.models.slider_crank()
q0s = np.asarray(m.q0) + 0.05 * rng.normal(size=(500, 9))
sol = jaxmb.solve_batch(m.constraints, q0s, 0.1, m.params)
out["slider_crank"] = [np.asarray(sol.q).tolist(), np.asarray(sol.status).tolist(), 0.0]
ka = jaxmb.kinematic_analysis(m.constraints, m.q0, np.linspace(0.0, 1.0, 11), m.params)
out["analysis"] = [np.asarray(ka.q_ddot).tolist(), np.asarray(ka.status).tolist(), 0.0]
p = jaxmb.models.pendulum()
times = np.linspace(0.0, 0.5, 6)
sim = jaxmb.simulate(p.dynamics, p.q0, p.q_dot0, times, p.params)
out["simulate"] = [np.asarray(sim.q).tolist(), np.asarray(sim.status).tolist(), 0.0]
# concrete arguments under a user's jit: the stored kernel cannot nest, the plain one inlines
args = [jax.numpy.asarray(x) for x in (p.q0, p.q_dot0, times)]
nested = jax.jit(lambda: jaxmb.simulate(p.dynamics, *args, p.params).q)()
out["simulate_in_jit"] = [np.asarray(nested).tolist(), [], 0.0]
sims = jaxmb.simulate_batch(p.dynamics, np.stack([p.q0] * 3), np.stack([p.q_dot0] * 3), times,
                            p.params)
out["simulate_batch"] = [np.asarray(sims.lam).tolist(), np.asarray(sims.status).tolist(), 0.0]
print(json.dumps({"exports": len(exports), "out": out}))
"""


def test_stored_kernels_are_loaded_by_a_new_process(tmp_path):
    """With the compilation cache on, the kernels of solve_batch, kinematic_analysis,
    simulate and simulate_batch are stored traced and lowered: a second process loads them (no
    export), with results identical to a run without the cache, also for a call under a
    user's jit; two constraint functions of the same shapes never share one; a damaged file
    is replaced."""
    import json
    import os
    import subprocess
    import sys

    script = tmp_path / "run.py"
    script.write_text(_STORED_KERNEL_SCRIPT)
    cache = tmp_path / "cache"
    env = dict(os.environ)
    env.pop("JAXMB_NO_CACHE", None)

    def run(where):
        done = subprocess.run([sys.executable, str(script), where], env=env, check=True,
                              capture_output=True, text=True)
        return json.loads(done.stdout.strip().splitlines()[-1])

    plain = run("off")
    first = run(str(cache))
    kernels = sorted((cache / _compile.KERNEL_DIR).iterdir())
    assert first["exports"] >= 6 and len(kernels) >= 6  # one at least per function
    second = run(str(cache))
    assert second["exports"] == 0
    assert sorted((cache / _compile.KERNEL_DIR).iterdir()) == kernels
    for got in (first, second):
        assert got["out"] == plain["out"]
    for name in ("circle", "parabola"):
        assert set(plain["out"][name][1]) == {0} and plain["out"][name][2] < 1e-10
    for path in kernels:
        path.write_bytes(b"not a kernel")
    third = run(str(cache))
    assert third["exports"] == len(kernels) and third["out"] == plain["out"]


def test_stable_keys():
    import dataclasses
    from typing import NamedTuple

    class Pair(NamedTuple):
        a: int
        b: tuple

    @dataclasses.dataclass(frozen=True)
    class Spec:
        n: int
        table: np.ndarray

    key = _compile.stable_key
    assert key(Pair(1, (2.0, "x"))) == key(Pair(1, (2.0, "x")))
    assert key(Pair(1, (2.0, "x"))) != key((1, (2.0, "x")))  # the type is part of it
    assert key({"b": 1, "a": 2}) == key({"a": 2, "b": 1})
    big = np.arange(5000.0)
    other = big.copy()
    other[2500] = -1.0  # a change in the middle, where a printed array shows "..."
    assert key(Spec(3, big)) == key(Spec(3, big.copy())) != key(Spec(3, other))
    for bad in (lambda q: q, object()):
        try:
            key(bad)
        except _compile.Unkeyable:
            continue
        raise AssertionError(f"{bad!r} got a key")


def test_a_constraint_function_with_python_rules_is_not_stored():
    """A custom derivative rule prints by name only in a jaxpr: such a C gets no stored
    kernel name (its kernels are traced in every process), while plain ones do."""
    from jaxmb.newton._kernel import constraints_key

    lane = jax.ShapeDtypeStruct((2,), jnp.float64)

    def smooth(q, t):
        return jnp.stack([jax.nn.softplus(q[0]) - 1.0, q[1]])

    def plain(q, t):
        return jnp.stack([jnp.linalg.norm(q) - 1.0, q[1]])

    try:
        constraints_key(jaxmb.Constraints(smooth), lane, 0.0, None)
    except _compile.Unkeyable:
        pass
    else:
        raise AssertionError("a custom_jvp C got a stored-kernel name")
    one = constraints_key(jaxmb.Constraints(plain), lane, 0.0, None)
    assert "norm" in one or "sqrt" in one
    assert one == constraints_key(jaxmb.Constraints(plain), lane, 0.0, None)


def test_a_stored_kernel_keeps_only_its_recent_runners(tmp_path, monkeypatch):
    """A process that keeps calling a stored kernel with new static arguments (new constraint
    functions, say) keeps at most RUNNERS_KEPT loaded kernels; one that was dropped is loaded
    again from disk with the same result."""
    import functools

    monkeypatch.setattr(_compile, "kernel_directory", lambda: str(tmp_path))
    monkeypatch.setattr(_compile, "RUNNERS_KEPT", 2)

    @functools.partial(_compile.stored_kernel, static_argnames=("k",))
    def scaled_sine(x, k):
        return jnp.sin(x) * k

    x = jnp.linspace(0.0, 1.0, 5)
    for k in range(5):
        np.testing.assert_allclose(scaled_sine(x, k), k * np.sin(np.linspace(0.0, 1.0, 5)),
                                   rtol=1e-15)
        assert scaled_sine.cached_runners() == min(k + 1, 2)
    assert len(list(tmp_path.iterdir())) == 5  # every one was stored
    np.testing.assert_allclose(scaled_sine(x, 0), np.zeros(5))  # dropped, loaded again
    assert scaled_sine.cached_runners() == 2


_NO_SUCH = ("xla_cpu_no_such_option_in_any_release", True)


def _with_a_refused_option(monkeypatch):
    """Options as on a jaxlib that knows one of jaxmb's options and not the other: the
    compiler refuses it at the first compile that asks for it."""
    monkeypatch.setattr(_compile, "tuning", lambda: True)
    monkeypatch.setattr(_compile, "_OPTIONS", (*_compile._OPTIONS, _NO_SUCH))
    monkeypatch.setattr(_compile, "_REFUSED", set())


def test_a_refused_option_is_left_out_and_the_kernel_compiled_without_it(monkeypatch):
    m, q0s = _slider_crank_batch(40)
    monkeypatch.setenv("JAXMB_XLA_DEFAULTS", "1")
    ref = jaxmb.solve_batch(m.constraints, q0s, 0.3, m.params)
    monkeypatch.delenv("JAXMB_XLA_DEFAULTS")
    _with_a_refused_option(monkeypatch)
    assert _NO_SUCH[0] in _compile.kernel_options()
    got = jaxmb.solve_batch(m.constraints, q0s, 0.3, m.params)
    assert _compile._REFUSED == {_NO_SUCH[0]}
    assert _compile.kernel_options() == dict(_compile._OPTIONS[:-1])  # the known one stays
    np.testing.assert_array_equal(np.asarray(got.status), np.asarray(ref.status))
    np.testing.assert_allclose(np.asarray(got.q), np.asarray(ref.q), rtol=0, atol=1e-13)


def test_a_refused_option_in_a_stored_kernel_and_a_tuned_function(tmp_path, monkeypatch):
    import functools

    _with_a_refused_option(monkeypatch)
    monkeypatch.setattr(_compile, "kernel_directory", lambda: str(tmp_path))

    @functools.partial(_compile.stored_kernel, static_argnames=("k",))
    def scaled_sine(x, k):
        return jnp.sin(x) * k

    x = jnp.linspace(0.0, 1.0, 5)
    np.testing.assert_allclose(scaled_sine(x, 3), 3 * np.sin(np.linspace(0.0, 1.0, 5)),
                               rtol=1e-15)
    assert _compile._REFUSED == {_NO_SUCH[0]}
    monkeypatch.setattr(_compile, "_REFUSED", set())
    tuned = _compile.tuned_jit(lambda x: jnp.cos(x) * 2.0,
                               variants=(("default", ()), ("unknown", (_NO_SUCH,))))
    np.testing.assert_allclose(tuned(x), 2 * np.cos(np.linspace(0.0, 1.0, 5)), rtol=1e-15)
    assert _NO_SUCH[0] in _compile._REFUSED
    assert "unknown" not in tuned.variants() and "default" in tuned.variants()


def test_an_error_that_names_no_option_is_raised_as_it_was(monkeypatch):
    _with_a_refused_option(monkeypatch)

    @_compile.kernel_jit
    def bad(x):
        raise ValueError("the user's own error")

    try:
        bad(jnp.ones(3))
    except ValueError as err:
        assert "the user's own error" in str(err)
    else:
        raise AssertionError("the error was swallowed")
    assert not _compile._REFUSED
