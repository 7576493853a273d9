"""Run by tests/test_sharding.py in a fresh process with 4 forced CPU devices.

Prints one line per check, "ok <name>" or "FAIL <name>: <why>", and exits 1 on any failure.
"""

import os
import sys

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

import jaxmb  # noqa: E402

failures = []


def check(name, cond, why=""):
    print(("ok " if cond else "FAIL ") + name + ("" if cond else f": {why}"), flush=True)
    if not cond:
        failures.append(name)


def same_to_rounding(a, b):
    """The sharded run agrees with the single-device one, to rounding, wherever Newton is
    well conditioned.

    XLA:CPU compiles the same lane arithmetic differently in the sharded program (other
    fusions, so a*b + c may become one fused multiply-add in one of them), and systems solved
    by LAPACK (LU for square n > 4, SVD for m != n) run one matrix per call there (a batched
    call can deadlock), so the last bits of the floats may differ. Where the iteration is
    well conditioned (the guess converges within 12 iterations; at least half of them here),
    statuses and iteration counts must match exactly and the floats to a few ulps. Guesses
    that wander for longer amplify one ulp into another path; for them only the statuses that
    do not depend on the path (NONFINITE at q0, SINGULAR) must match. The last step is a small
    difference of O(|q|) numbers, so it is compared to an ulp of q.
    """
    sa, sb = np.asarray(a.status), np.asarray(b.status)
    ka, kb = np.asarray(a.steps), np.asarray(b.steps)
    tame = (sa == jaxmb.Status.CONVERGED) & (ka <= 12)
    structural = (sa != jaxmb.Status.CONVERGED) & (sa != jaxmb.Status.MAX_STEPS) & (ka == 0)
    exact = np.array_equal(sa[tame | structural], sb[tame | structural]) and \
        np.array_equal(ka[tame | structural], kb[tame | structural])
    close = all(np.allclose(np.asarray(x)[tame], np.asarray(y)[tame], rtol=1e-13, atol=1e-14)
                for x, y in ((a.q, b.q), (a.residual_norm, b.residual_norm)))
    q = np.asarray(a.q)[tame]
    q_scale = np.max(np.abs(q), axis=1) if q.size else np.zeros(0)
    step_diff = np.abs(np.asarray(a.step_norm)[tame] - np.asarray(b.step_norm)[tame])
    steps = bool(np.all(step_diff <= 8 * np.finfo(float).eps * np.maximum(1.0, q_scale)))
    return exact and close and steps and tame.mean() > 0.5


assert len(jax.devices()) == 4, jax.devices()
rng = np.random.default_rng(0)


def wobbly(q, t, p):
    # a system the library has never seen: two coupled transcendental equations
    x, y = q
    return jnp.stack([jnp.sin(x) + p["a"] * y**3 - 0.3 * t, jnp.exp(0.1 * x) - y - p["b"]])


cases = {
    "seed_task4": (  # Newton, then Levenberg-Marquardt; refilling queues on the devices
        jaxmb.models.seed_task4(),
        lambda B: np.column_stack([rng.uniform(-10, 10, B), rng.uniform(-np.pi, np.pi, B)]),
        {},
    ),
    "slider_crank_lu": (  # dense LU: LAPACK one matrix per call on the sharded CPU devices
        jaxmb.models.slider_crank(),
        lambda B: jaxmb.models.slider_crank().q0 + 0.05 * rng.normal(size=(B, 9)),
        {"linear_solver": "lu"},
    ),
    "four_bar_redundant": (  # least-squares steps
        jaxmb.models.four_bar(redundant=True),
        lambda B: jaxmb.models.four_bar().q0 + 0.1 * rng.normal(size=(B, 9)),
        {},
    ),
}

for name, (model, guesses, opts) in cases.items():
    B = 301 if name.startswith("four_bar") else 1003  # does not divide by 4
    q0s = guesses(B)
    q0s[7] = np.nan  # a bad guess in the middle of a shard
    ref = jaxmb.solve_batch(model.constraints, q0s, 0.1, model.params, chunk_size=64, **opts)
    # 4 devices, and for one case 3 devices (which B does not divide) and 4 devices without
    # the refilling queues
    runs = [("all", "")] + ([(jax.devices()[1:4], ""), ("all", "queue")]
                            if name == "seed_task4" else [])
    before = os.environ.get("JAXMB_DISABLE", "")  # (what the suite turned off, if anything)
    for devices, disable in runs:
        os.environ["JAXMB_DISABLE"] = ",".join(x for x in (before, disable) if x)
        got = jaxmb.solve_batch(
            model.constraints, q0s, 0.1, model.params, chunk_size=64, devices=devices, **opts
        )
        os.environ["JAXMB_DISABLE"] = before
        label = (devices if isinstance(devices, str) else f"{len(devices)} devices") + (
            f", {disable} off" if disable else "")
        check(f"{name} {label}: equal to one device (to rounding)", same_to_rounding(ref, got))
        check(f"{name} {label}: shapes unpadded", got.q.shape == (B, q0s.shape[1]))
    check(f"{name}: the NaN guess is NONFINITE", int(ref.status[7]) == jaxmb.Status.NONFINITE)

# an input that is already sharded keeps its sharding
model = jaxmb.models.seed_task4()
mesh = jax.make_mesh((4,), ("guesses",))
q0s = np.column_stack([rng.uniform(-10, 10, 4096), rng.uniform(-np.pi, np.pi, 4096)])
sharded = jax.device_put(q0s, NamedSharding(mesh, P("guesses", None)))
got = jaxmb.solve_batch(model.constraints, sharded, params=model.params, chunk_size=64)
ref = jaxmb.solve_batch(model.constraints, q0s, params=model.params, chunk_size=64)
check(
    "sharded input: q keeps its sharding", got.q.sharding == sharded.sharding, str(got.q.sharding)
)
check(
    "sharded input: status sharded over the same devices",
    got.status.sharding.device_set == sharded.sharding.device_set,
)
check("sharded input: equal to one device (to rounding)", same_to_rounding(ref, got))

try:
    jaxmb.solve_batch(model.constraints, q0s, params=model.params, devices="some")
    check("bad devices raise", False, "no error")
except ValueError as err:
    check("bad devices raise", "devices must be" in str(err), str(err))

def same_kin(a, b):
    """Statuses, lock indices exactly; floats (NaN where locked) to a few ulps."""
    ints = all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in
               ((a.status, b.status), (a.lock_index, b.lock_index), (a.locked, b.locked)))
    return ints and all(np.allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-12,
                                    equal_nan=True) for x, y in
                        ((a.q, b.q), (a.q_dot, b.q_dot), (a.q_ddot, b.q_ddot)))


# a parameter batch that locks in one row: a short rod stops the slider-crank
sc = jaxmb.models.slider_crank()
pset = {k: jnp.asarray([v] * 5) for k, v in sc.params.items()}
pset["rod"] = jnp.asarray([0.5, 0.15, 0.4, 0.3, 0.45])  # B = 5: uneven over 4 devices
t_sc = np.linspace(0.0, 1.5, 16)
ref = jaxmb.kinematic_analysis_batch(sc.constraints, np.tile(sc.q0, (5, 1)), t_sc, pset,
                                     batch_params=True)
got = jaxmb.kinematic_analysis_batch(sc.constraints, np.tile(sc.q0, (5, 1)), t_sc, pset,
                                     batch_params=True, devices="all")
check("kinematic parameter batch: equal to one device", same_kin(ref, got))
check("kinematic parameter batch: unpadded", got.q.shape == (5, 16, 9))
check("kinematic parameter batch: the short rod locks, the others do not",
      bool(np.asarray(ref.locked[1]).any()) and not bool(np.asarray(ref.locked[0]).any()))

# dynamics: a batch of pendulum trajectories over the devices, one parameter set per row,
# against the single-device batch
pm = jaxmb.models.pendulum(angle=1.0)
lengths = np.array([0.6, 0.9, np.nan, 1.3, 1.7])  # B = 5, uneven; one NaN set
rows = {k: np.full(5, v) for k, v in pm.params.items()} | {"L": lengths}
starts = pm.q0[None] * np.stack([lengths, lengths, np.ones(5)], axis=1)
t_dyn = np.linspace(0.0, 1.0, 6)
ref = jaxmb.simulate_batch(pm.dynamics, starts, np.zeros((5, 3)), t_dyn, rows,
                           batch_params=True)
got = jaxmb.simulate_batch(pm.dynamics, starts, np.zeros((5, 3)), t_dyn, rows,
                           batch_params=True, devices="all")
check("simulate batch over devices: statuses equal",
      np.array_equal(np.asarray(ref.status), np.asarray(got.status)))
check("simulate batch over devices: the NaN set fails alone",
      int(got.status[2, 0]) == jaxmb.DynamicsStatus.NONFINITE
      and (np.delete(np.asarray(got.status), 2, axis=0) == 0).all())
check("simulate batch over devices: equal to one device",
      np.allclose(np.asarray(ref.q), np.asarray(got.q), rtol=0, atol=1e-12, equal_nan=True))

sys.exit(1 if failures else 0)
