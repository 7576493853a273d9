"""The first ``simulate`` of a model in a fresh process (compile and all) and the warm run after.

Each model runs in its own Python process, with JAX's persistent compilation cache off, so the
first call pays the whole trace, lowering and compile; then five warm calls (median). Printed
per model: the first call, XLA's compile time within it (``jax.monitoring``), the warm
median, the accepted steps and the final q (to check that two settings agree).

    python benchmarks/simulate_compile.py
    JAXMB_DISABLE=buffering python benchmarks/simulate_compile.py   # a speed device off
    python benchmarks/simulate_compile.py --cache   # with the compilation cache: two processes
    python benchmarks/simulate_compile.py --lower   # tracing and lowering alone

With ``--cache`` each model runs in two processes in turn that share a new compilation cache
(:func:`jaxmb.enable_compilation_cache`): the first fills it, the second starts from it;
printed per model: both first calls (and the second's XLA compile time, which a cache hit
leaves near zero). With ``--lower`` each model's simulation program is traced and lowered
(``_simulate_jit.lower``, no compile) in three fresh processes; printed: the three times.

float64, 101 output times; the double pendulum over 10 s, the heavy top over 1 s, Andrews'
squeezer (undriven, as the IVP test set has it) over 0.03 s, Bricard's mechanism (35
coordinates, a redundant constraint) over 1 s, and the flyball governor (28 coordinates, the
implicit method) over 0.5 s at rtol = atol = 1e-6. ``--models NAME ...`` picks some.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

# model: (its keyword arguments, time span, simulate's options)
MODELS = {"double_pendulum": ({}, 10.0, {}), "heavy_top": ({}, 1.0, {}),
          "andrews_squeezer": ({"driven": False}, 0.03, {}),
          "bricard": ({}, 1.0, {"redundant": True}),
          "flyball_governor": ({}, 0.5, {"method": "generalized-alpha", "rtol": 1e-6,
                                         "atol": 1e-6})}

_CHILD = r"""
import json, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import jaxmb
compile_s = []
jax.monitoring.register_event_duration_secs_listener(
    lambda e, d, **kw: compile_s.append(d) if e.endswith("backend_compile_duration") else None)
name, T = sys.argv[1], float(sys.argv[3])
kwargs, opts = json.loads(sys.argv[2]), json.loads(sys.argv[4])
if len(sys.argv) > 5:
    jaxmb.enable_compilation_cache(sys.argv[5])
m = getattr(jaxmb.models, name)(**kwargs)
times = np.linspace(0.0, T, 101)
def run():
    t0 = time.perf_counter()
    r = jax.block_until_ready(jaxmb.simulate(m.dynamics, m.q0, m.q_dot0, times, m.params,
                                             **opts))
    return time.perf_counter() - t0, r
first, r = run()
xla = sum(compile_s)
warm = sorted(run()[0] for _ in range(5))[2]
print(json.dumps(dict(first=first, xla=xla, warm=warm, steps=int(r.steps),
                      q_end=[float(x) for x in np.asarray(r.q[-1])[:3]])))
"""


_LOWER_CHILD = r"""
import json, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import jaxmb
from jaxmb import dynamics as D
name, T = sys.argv[1], float(sys.argv[3])
kwargs, opts = json.loads(sys.argv[2]), json.loads(sys.argv[4])
m = getattr(jaxmb.models, name)(**kwargs)
times = np.linspace(0.0, T, 101)
dyn = D._as_dynamics(m.dynamics)
# what simulate does first (the structure of C_q, read once per function), then the program
jaxmb.solvers.structure(dyn.constraints, np.asarray(m.q0), 0.0, m.params)
mode = D._mode(opts.get("redundant", False), D.method_of(opts.get("method", "dopri5")),
               unrolled=False)
t0 = time.perf_counter()
D._simulate_jit.lower(dyn, mode, np.asarray(m.q0), np.asarray(m.q_dot0), times, m.params,
                      opts.get("rtol", 1e-8), opts.get("atol", 1e-10), 100_000)
print(json.dumps(dict(lower=time.perf_counter() - t0)))
"""


def _child(name, env, cache=None, child=_CHILD):
    kwargs, T, opts = MODELS[name]
    out = subprocess.run([sys.executable, "-c", child, name, json.dumps(kwargs), repr(T),
                          json.dumps(opts)] + ([cache] if cache else []),
                         env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", choices=list(MODELS), default=list(MODELS))
    parser.add_argument("--cache", action="store_true",
                        help="two processes sharing a new compilation cache")
    parser.add_argument("--lower", action="store_true",
                        help="tracing and lowering alone, three fresh processes")
    args = parser.parse_args()
    env = dict(os.environ, JAXMB_NO_CACHE="1")
    env.pop("JAXMB_CACHE_DIR", None)
    print(f"JAXMB_DISABLE={os.environ.get('JAXMB_DISABLE', '')!r}")
    if args.lower:
        print("| model | trace and lower, three processes |")
        print("| --- | --- |")
        for name in args.models:
            runs = [_child(name, env, child=_LOWER_CHILD)["lower"] for _ in range(3)]
            print(f"| {name} | {', '.join(f'{x:.2f} s' for x in runs)} |", flush=True)
        return
    if args.cache:
        print("| model | first process: first call | second process: first call | its XLA "
              "compile | steps |")
        print("| --- | --: | --: | --: | --: |")
        for name in args.models:
            with tempfile.TemporaryDirectory() as cache:
                a, b = _child(name, env, cache), _child(name, env, cache)
            assert a["steps"] == b["steps"] and a["q_end"] == b["q_end"], (a, b)
            print(f"| {name} | {a['first']:.2f} s | {b['first']:.2f} s | {b['xla']:.2f} s "
                  f"| {b['steps']} |", flush=True)
        return
    print("| model | first call | XLA compile | warm | steps | q(T)[:3] |")
    print("| --- | --: | --: | --: | --: | --- |")
    for name in args.models:
        r = _child(name, env)
        q = ", ".join(f"{x:.12g}" for x in r["q_end"])
        print(f"| {name} | {r['first']:.2f} s | {r['xla']:.2f} s | {1e3 * r['warm']:.1f} ms "
              f"| {r['steps']} | {q} |", flush=True)


if __name__ == "__main__":
    main()
