"""The speed devices change no result: every solve, sweep and simulation gives the same statuses,
the same iteration counts and the same numbers (to a few units of rounding) with each device
off (``JAXMB_DISABLE``) as with all of them on."""

import json
import logging
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmb
from jaxmb import Status


@jax.jit
def _inner(x):
    return jnp.sin(x[0]) * x[1]


def _nested(q, t):
    """cos and sin (in a nested jit) of scalars, exp, atan2, a sqrt of a sum with cos^2 (a
    function of another), a tanh of a vector and a polynomial row."""
    a = jnp.sqrt(1.0 + jnp.cos(q[0]) ** 2)
    return jnp.stack([_inner(q) - 0.2 * t, a * jnp.exp(q[1] * t) - 1.6, jnp.tanh(q) @ q - 0.3,
                      jnp.atan2(q[0], q[1]) - 0.4, 2.0 * q[0] - q[1] + 0.1 * jnp.sin(2.0)])


_UNARY = {"sin": jnp.sin, "cos": jnp.cos, "sinh": jnp.sinh, "cosh": jnp.cosh, "tan": jnp.tan,
          "tanh": jnp.tanh, "logistic": jax.nn.sigmoid, "exp": jnp.exp, "expm1": jnp.expm1,
          "log": jnp.log, "log1p": jnp.log1p, "sqrt": jnp.sqrt, "rsqrt": jax.lax.rsqrt,
          "atan": jnp.arctan, "cbrt": jnp.cbrt, "softplus": jax.nn.softplus,
          "atan2": lambda x: jnp.arctan2(x, 1.3)}


_ROOT = np.linspace(0.3, 0.9, len(_UNARY))  # in every function's domain


def _every_function(q, t):
    """A system with the root q_i = a_i whose Newton steps read each function v_i and its
    derivative at the iterate: row i is q_i - a_i + 0.1 (v_i(q_i) - v_i(a_i)), and a last row
    couples the last coordinate to t through all of them."""
    a = jnp.asarray(_ROOT, q.dtype)
    rows = [q[i] - a[i] + 0.1 * (v(q[i]) - v(a[i])) for i, v in enumerate(_UNARY.values())]
    return jnp.stack(rows + [q[-1] - t * sum(v(q[i]) for i, v in enumerate(_UNARY.values()))])


def _same(a, b, rtol=1e-13):
    """Statuses and iteration counts equal; q equal to a few units of rounding."""
    np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
    np.testing.assert_array_equal(np.asarray(a.steps), np.asarray(b.steps))
    np.testing.assert_allclose(np.asarray(a.q), np.asarray(b.q), rtol=rtol, atol=rtol)


def _both(monkeypatch, device, call):
    monkeypatch.setenv("JAXMB_DISABLE", "")
    on = call()
    monkeypatch.setenv("JAXMB_DISABLE", device)
    off = call()
    monkeypatch.setenv("JAXMB_DISABLE", "")
    return on, off


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_buffering_takes_the_same_newton_steps(monkeypatch, dtype, rng):
    """With C's transcendental functions evaluated once per pass (their derivatives formed
    from the values kept) Newton takes the steps it takes without, for every function the
    buffering has a derivative rule for and for some it has none, in float64 and float32."""
    rtol = 1e-13 if dtype == np.float64 else 1e-5
    n = len(_UNARY) + 1
    root = np.append(_ROOT, 0.5 * sum(float(v(jnp.asarray(a))) for a, v in zip(
        _ROOT, _UNARY.values(), strict=True)))
    q0s = (root + rng.uniform(-0.2, 0.2, (200, n))).astype(dtype)
    q0s[5] = np.nan
    on, off = _both(monkeypatch, "buffering", lambda: jaxmb.solve_batch(
        _every_function, q0s, 0.5, method="newton", threads=1))
    _same(on, off, rtol)
    ok = np.asarray(on.status) == Status.CONVERGED
    assert ok.mean() > 0.9 and int(on.status[5]) == Status.NONFINITE
    np.testing.assert_allclose(np.asarray(on.q)[ok], np.broadcast_to(root, (ok.sum(), n)),
                               rtol=10 * rtol, atol=10 * rtol)


def test_buffering_with_nested_jits_and_vector_functions(monkeypatch, rng):
    q0s = np.array([0.9, 0.3]) + 0.3 * rng.normal(size=(300, 2))
    fn = jaxmb.Constraints(lambda q, t: _nested(q, t)[jnp.array([0, 3])])
    on, off = _both(monkeypatch, "buffering",
                    lambda: jaxmb.solve_batch(fn, q0s, 0.5, method="auto", threads=1))
    _same(on, off)
    # the full, non-square system: least-squares steps
    on, off = _both(monkeypatch, "buffering",
                    lambda: jaxmb.solve_batch(_nested, q0s, 0.5, method="newton", threads=1))
    _same(on, off)


def test_every_device_off_gives_the_same_batches(monkeypatch, rng):
    """Seed task 4 (tan; Newton, then Levenberg-Marquardt for the guesses in trouble) and the
    slider-crank (sin and cos; block steps), with damping too, with every device off at once
    (buffering alone is checked above, threads below, the queue over forced devices in
    tests/scripts/sharded_solves.py)."""
    m = jaxmb.models.seed_task4()
    s = jaxmb.models.slider_crank()
    cases = [(m.constraints, np.column_stack([rng.uniform(-10, 10, 1500),
                                              rng.uniform(-np.pi, np.pi, 1500)]), m.params),
             (s.constraints, s.q0 + 0.3 * rng.normal(size=(600, s.q0.size)), s.params)]
    for cons, q0s, params in cases:
        for method, damped in (("auto", False), ("newton", True)):
            on, off = _both(monkeypatch, "all", lambda c=cons, q=q0s, p=params, m=method,
                            d=damped: jaxmb.solve_batch(c, q, 0.0, p, method=m, damped=d,
                                                        chunk_size=256))
            _same(on, off)
            assert np.mean(np.asarray(on.status) == Status.CONVERGED) > 0.5


def test_every_device_off_gives_the_same_sweeps_and_simulations(monkeypatch):
    sc = jaxmb.models.slider_crank()
    times = np.linspace(0.0, 2.0, 41)
    on, off = _both(monkeypatch, "all", lambda: jaxmb.kinematic_analysis(
        sc.constraints, sc.q0, times, sc.params))
    np.testing.assert_array_equal(np.asarray(on.status), np.asarray(off.status))
    np.testing.assert_array_equal(np.asarray(on.steps), np.asarray(off.steps))
    for a, b in ((on.q, off.q), (on.q_dot, off.q_dot), (on.q_ddot, off.q_ddot)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
    p = jaxmb.models.pendulum()
    t = np.linspace(0.0, 1.0, 11)
    on, off = _both(monkeypatch, "all", lambda: jaxmb.simulate(p.dynamics, p.q0, p.q_dot0, t,
                                                               p.params))
    np.testing.assert_array_equal(np.asarray(on.status), np.asarray(off.status))
    assert int(on.steps) == int(off.steps) and int(on.rejected) == int(off.rejected)
    np.testing.assert_allclose(np.asarray(on.q), np.asarray(off.q), rtol=1e-11, atol=1e-12)


def test_chunks_on_threads_give_the_same_bits(rng, caplog):
    """Chunks run on several host threads at once give every field bit for bit as one chunk
    at a time does (each guess takes the same steps whichever chunk runs it), for the block
    step solver and for dense LU steps (which call LAPACK, so they run one chunk at a time
    whatever threads asks for, and say so: concurrent batched LAPACK calls can deadlock)."""
    m = jaxmb.models.seed_task4()
    q0s = np.column_stack([rng.uniform(-10, 10, 2000), rng.uniform(-np.pi, np.pi, 2000)])
    q0s[3] = [np.nan, 0.5]
    s = jaxmb.models.slider_crank()
    q1s = s.q0 + 0.3 * rng.normal(size=(700, s.q0.size))
    A = rng.normal(size=(6, 6)) + 6 * np.eye(6)

    def dense(q, t):
        return jnp.asarray(A) @ q + 0.1 * jnp.sin(q) - 1.0

    def inverse(q, t):  # a C that calls LAPACK itself
        M = jnp.array([[2.0 + q[1] ** 2, 0.0], [0.0, 1.0]])
        return jnp.linalg.solve(M, q) - jnp.array([0.25, 0.5])

    cases = [(m.constraints, q0s, m.params, "auto"), (s.constraints, q1s, s.params, "auto"),
             (dense, rng.normal(size=(300, 6)), None, "lu"),
             (inverse, rng.normal(size=(300, 2)), None, "auto")]
    for (cons, q, params, solver), concurrent in zip(cases, (True, True, False, False),
                                                     strict=True):
        one = jaxmb.solve_batch(cons, q, 0.0, params, chunk_size=64, threads=1,
                                linear_solver=solver)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="jaxmb"):
            many = jaxmb.solve_batch(cons, q, 0.0, params, chunk_size=64, threads=3,
                                     linear_solver=solver)
        alone = [r for r in caplog.records if "one at a time" in r.getMessage()]
        assert bool(alone) != concurrent, [r.getMessage() for r in alone]
        for a, b in zip(one, many, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert np.mean(np.asarray(many.status) == Status.CONVERGED) > 0.9
        if q is q0s:
            assert int(many.status[3]) == Status.NONFINITE


_OPTIONS_SCRIPT = r"""
import json, logging, os
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import jaxmb
refused = []  # the options jaxmb's own probe finds this compiler refusing (it logs each)
handler = logging.Handler()
handler.emit = lambda record: refused.append(record.getMessage())
logging.getLogger("jaxmb").addHandler(handler)
logging.getLogger("jaxmb").setLevel(logging.INFO)
m = jaxmb.models.pendulum()
times = np.linspace(0.0, 2.0, 21)
out = {}
for disable in ("", "xla_options"):
    os.environ["JAXMB_DISABLE"] = disable
    s = jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, times, m.params, rtol=1e-9, atol=1e-9)
    out[disable] = [np.asarray(s.q).tolist(), int(s.steps), int(s.rejected),
                    np.asarray(s.status).tolist()]
out["refused"] = [r for r in refused if "xla_cpu_use_fusion_emitters" in r]
print(json.dumps(out))
"""


def test_xla_options_change_no_simulation_under_xlas_default_pipeline():
    """simulate's XLA options (XLA:CPU's older loop emitters) against none, in a process with
    XLA's default pipeline (this suite compiles with the older emitters everywhere, where the
    option changes nothing): the compiler takes the option (every supported jaxlib does; one
    that refuses it makes the device do nothing), the same steps and statuses, and q to
    rounding carried along the steps."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_DISABLE_MOST_OPTIMIZATIONS", "JAXMB_DISABLE")}
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if not f.startswith("--xla_cpu_use_fusion_emitters"))
    proc = subprocess.run([sys.executable, "-c", _OPTIONS_SCRIPT], env=env,
                          capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = json.loads(proc.stdout.strip().splitlines()[-1])
    assert runs["refused"] == [], runs["refused"]
    on, off = runs[""], runs["xla_options"]
    assert on[1:] == off[1:]
    np.testing.assert_allclose(np.asarray(on[0]), np.asarray(off[0]), rtol=0, atol=1e-11)


_EXPORT_SCRIPT = r"""
import json, os, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
import jaxmb
jaxmb.enable_compilation_cache(sys.argv[1])
mass_calls = []


def point_on_a_rod(length):
    # the length only as an array closed over by a jit inside C (a constant of the nested
    # jaxpr, which the printed program names only): the programs of two lengths print the same
    rod = np.array([length])
    @jax.jit
    def squared(q):
        return q @ q - jnp.sum(jnp.asarray(rod) ** 2)
    def C(q, t):
        return jnp.stack([squared(q)])
    def M(q):
        mass_calls.append(1)
        return jnp.eye(2)
    return jaxmb.Dynamics(C, M, lambda q, q_dot, t: jnp.array([0.0, -9.81]))


m = jaxmb.models.pendulum()
times = np.linspace(0.0, 1.0, 11)
out = {}
runs = [("pendulum", m.dynamics, m.q0, m.q_dot0, m.params)]
runs += [(f"rod{L}", point_on_a_rod(L), np.array([L, 0.0]), np.zeros(2), None)
         for L in (1.0, 2.0)]
# the first process runs each model with the device off, then on (which exports it)
for disable in (("export", "") if sys.argv[2] == "first" else ("",)):
    os.environ["JAXMB_DISABLE"] = disable
    for name, dyn, q0, q_dot0, params in runs:
        s = jaxmb.simulate(dyn, q0, q_dot0, times, params, rtol=1e-9, atol=1e-9)
        out[name + disable] = [np.asarray(s.q).tolist(), int(s.steps), int(s.rejected),
                               np.asarray(s.status).tolist()]
out["mass_calls"] = len(mass_calls)
kept = os.path.join(sys.argv[1], "jaxmb-export")
out["files"] = sorted(os.listdir(kept)) if os.path.isdir(kept) else []
print(json.dumps(out))
"""


def _export_run(directory, what):
    env = {k: v for k, v in os.environ.items() if k != "JAXMB_DISABLE"}
    proc = subprocess.run([sys.executable, "-c", _EXPORT_SCRIPT, str(directory), what],
                          env=env, capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_export_device_starts_a_new_process_from_disk_with_the_same_results(tmp_path):
    """With the compilation cache on, a simulation's program is exported to disk: a second
    process runs it without tracing it again (the rods' mass matrix function runs only for
    the key's trace of it, once a rod, where a trace of the simulation runs it more), with
    the same steps, statuses and q as with the device off. Two functions that differ only in
    a constant closed over by a jit inside them get programs of their own."""
    first = _export_run(tmp_path, "first")
    second = _export_run(tmp_path, "second")
    assert len(first["files"]) == 3 and second["files"] == first["files"]
    assert second["mass_calls"] == 2 and first["mass_calls"] > 6, (first["mass_calls"],
                                                                   second["mass_calls"])
    for name in ("pendulum", "rod1.0", "rod2.0"):
        runs = [first[name + "export"], first[name], second[name]]
        for r in runs[1:]:
            assert r[1:] == runs[0][1:], name
            np.testing.assert_allclose(np.asarray(r[0]), np.asarray(runs[0][0]), rtol=0,
                                       atol=1e-12)
    # the second rod swings from twice as far out: had it reused the first rod's program
    # (the same text), it would have moved as the first
    assert abs(first["rod2.0"][0][-1][0] - 2 * first["rod1.0"][0][-1][0]) > 1e-3


@jax.custom_jvp
def _square(x):
    return x * x


_square.defjvp(lambda primals, tangents: (primals[0] ** 2, 2.0 * primals[0] * tangents[0]))


@jax.jit
def _radius2(q):
    return _square(q[0]) + _square(q[1])


def test_replay_gives_the_same_simulation(monkeypatch):
    """C's jaxpr replayed (a nested jit and a custom derivative rule in it) against C itself
    while the simulation is traced: the same steps, statuses and q; the programs of the two
    settings are kept apart (the device is part of the kernel's static arguments)."""
    calls = []

    def C(q, t):
        calls.append(1)
        return jnp.stack([_radius2(q) - 1.0])

    dyn = jaxmb.Dynamics(C, lambda q: jnp.eye(2), lambda q, q_dot, t: jnp.array([0.0, -9.81]))
    times = np.linspace(0.0, 1.0, 11)
    counts = []

    def run():
        calls.clear()
        out = jaxmb.simulate(dyn, np.array([1.0, 0.0]), np.zeros(2), times, rtol=1e-9,
                             atol=1e-9)
        counts.append(len(calls))
        return out

    on, off = _both(monkeypatch, "replay", run)
    # replayed, C itself runs for its program alone (once per shape); else at every evaluation
    assert counts[0] < counts[1] / 3, counts
    np.testing.assert_array_equal(np.asarray(on.status), np.asarray(off.status))
    assert (int(on.steps), int(on.rejected)) == (int(off.steps), int(off.rejected))
    np.testing.assert_allclose(np.asarray(on.q), np.asarray(off.q), rtol=0, atol=1e-12)
    assert np.asarray(on.ok).all() and abs(float(on.q[-1, 0])) < 1.0
