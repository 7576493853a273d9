"""The ``jaxmb`` command line.

``jaxmb demo`` works through the course assignment (all four tasks) with the library, then solves
its task 4 system from a large batch of random initial guesses. ``jaxmb analyze MODEL``
runs a kinematic analysis over time and writes a CSV and a plot (``jaxmb._cli_analyze``);
``jaxmb simulate MODEL`` integrates the motion of a model with mass
(``jaxmb._cli_simulate``); both can animate models built from :mod:`jaxmb.mechanisms`. The
CLI runs in float64 (it enables ``jax_enable_x64`` for its own process; importing jaxmb never
does).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from ._cli_analyze import add_cache_argument, int_at_least
from ._cli_analyze import add_parser as add_analyze_parser
from ._cli_simulate import add_parser as add_simulate_parser

_DESCRIPTION = """\
jaxmb: exact, batched, differentiable multibody kinematics from one constraint function.

Commands:
  demo     work through the course assignment (Euler angles, Euler parameters, constraint
           derivatives, Newton-Raphson) and solve a batch of 100,000 initial guesses
  analyze  drive a mechanism through time: positions, velocities and accelerations to a
           CSV file, a plot and an animation, with a summary (and the time of any lock)
  simulate integrate the motion of a mechanism with mass (forward dynamics): the motion
           and constraint forces to a CSV file, a plot and an animation, with a summary
           (times reached, constraint drift, energy)
Run 'jaxmb COMMAND --help' for the options of a command.
"""

_DEMO_DESCRIPTION = """\
Work through the four tasks of the course assignment with the library, printing each result
beside the report's value (corrections: see docs/seed.md), then solve the task 4 system
from a batch of random initial guesses and report how many converged, the distinct solutions
they reached, and the time taken (compile time apart). Needs no arguments and no downloads.
"""


def _fmt(v, digits=6):
    v = np.asarray(v, dtype=np.float64)
    return np.array2string(v, precision=digits, suppress_small=True, floatmode="fixed",
                           sign=" ", max_line_width=100)


def _indent(text, pad="    "):
    return "\n".join(pad + line for line in str(text).splitlines())


def _heading(title):
    print()
    print(title)
    print("-" * len(title))


def _task1(rot):
    _heading("Task 1: Z-X-Z rotation matrix for phi = theta = psi = 45 deg")
    angles = np.deg2rad([45.0, 45.0, 45.0])
    A = np.asarray(rot.euler_to_matrix(angles, seq="ZXZ"))
    print("  intrinsic Z-X-Z (A = A1 A2 A3, each rotation about the current axis):")
    print("  jaxmb.rotations.euler_to_matrix([pi/4, pi/4, pi/4], seq='ZXZ') =")
    print(_indent(_fmt(A), "    "))
    seed = np.array([[0.1464, -0.8536, 0.5], [0.8536, -0.1464, -0.5], [0.5, 0.5, 0.7071]])
    err = np.max(np.abs(A - seed))
    print(f"  report (4 decimals): max difference {err:.1e}  -> "
          f"{'agrees' if err < 5e-5 else 'DISAGREES'} to the printed digits")


def _task2(rot):
    _heading("Task 2: rotation of pi/6 about y0")
    p = np.asarray(rot.axis_angle_to_euler_parameters(np.array([0.0, 1.0, 0.0]), np.pi / 6))
    A = np.asarray(rot.euler_parameters_to_matrix(p))
    angles = np.asarray(rot.matrix_to_euler(A, seq="ZXZ"))
    p_back = np.asarray(rot.matrix_to_euler_parameters(A))
    print("  Z-X-Z Euler angles, matrix_to_euler(A, seq='ZXZ'):")
    print(f"    {_fmt(angles)}  rad")
    print(f"    = [pi/2, pi/6, -pi/2] (report: [pi/2, pi/6, -pi/2], correct); max difference "
          f"{np.max(np.abs(angles - [np.pi / 2, np.pi / 6, -np.pi / 2])):.1e}")
    print("  Euler parameters p = [e0, e1, e2, e3] (scalar first),")
    print("  axis_angle_to_euler_parameters([0, 1, 0], pi/6):")
    print(f"    {_fmt(p)}")
    print(f"  from the matrix, matrix_to_euler_parameters(A): {_fmt(p_back)}")
    print("  the report prints [0.965, 0, 0.25, 0], and its eq. (10) writes e3 with cos: both")
    print("  are wrong (see docs/seed.md). Correct: [cos(pi/12), 0, sin(pi/12), 0] "
          f"= [{np.cos(np.pi / 12):.5f}, 0, {np.sin(np.pi / 12):.5f}, 0]")


def _task3(jnp):
    from . import models

    _heading("Task 3: total derivatives C_dot and C_ddot of the system of eq. 11")
    m = models.seed_task3()
    cons = m.constraints
    q = np.array([1.2, 0.7, 2.5, 0.3, 0.4, 0.5])
    q_dot = np.array([0.5, -0.3, 0.8, 1.1, -0.6, 0.9])
    q_ddot = np.array([-0.2, 0.4, 0.1, 0.3, 0.7, -0.5])
    t = 0.8
    print("  state (q = [x, y, z, phi1, phi2, phi3]; the domain is x >= 0, z > 0):")
    print(f"    q      = {_fmt(q, 2)}")
    print(f"    q_dot  = {_fmt(q_dot, 2)}")
    print(f"    q_ddot = {_fmt(q_ddot, 2)}")
    print(f"    t      = {t}")
    c_dot = np.asarray(cons.C_dot(jnp.asarray(q), jnp.asarray(q_dot), t))
    c_ddot = np.asarray(cons.C_ddot(jnp.asarray(q), jnp.asarray(q_dot), jnp.asarray(q_ddot), t))
    ref_dot, ref_ddot = models.seed_task3_closed_form(q, q_dot, q_ddot, t)
    for label, ours, ref in (("C_dot ", c_dot, ref_dot), ("C_ddot", c_ddot, ref_ddot)):
        print(f"  {label}   jaxmb (autodiff)      report closed form        difference")
        for i in range(3):
            print(f"    row {i + 1}  {ours[i]: .15e}  {ref[i]: .15e}  {ours[i] - ref[i]: .1e}")
    print("  C_ddot row 2 uses the corrected closed form: the report's row 2 has a stray")
    print("  parenthesis (see docs/seed.md). Rows 1 and 3, and all of C_dot, are as printed.")


def _task4(jaxmb):
    _heading("Task 4: Newton-Raphson for the r-phi system (eqs. 15-16), c = 3, h = 4")
    m = jaxmb.models.seed_task4()
    sol = jaxmb.solve(m.constraints, m.q0, params=m.params)
    r, phi = np.asarray(sol.q)
    print("  from r = 4, phi = pi/4:")
    print(f"    r   = {r:.6f}")
    print(f"    phi = {phi:.6f} rad   (atan(4/3) = {np.arctan(4 / 3):.6f})")
    print(f"    status {jaxmb.Status(int(sol.status)).name}, {int(sol.steps)} steps, "
          f"max|C| = {float(sol.residual_norm):.1e}")
    print("  report: r = 5 m, phi = 0.9273 rad (correct)")


def _batched(jaxmb, batch, seed):
    _heading(f"Batched: the task 4 system from {batch:,} random initial guesses")
    m = jaxmb.models.seed_task4()
    rng = np.random.default_rng(seed)
    q0s = np.column_stack([rng.uniform(-10.0, 10.0, batch), rng.uniform(-np.pi, np.pi, batch)])
    print(f"  guesses: r ~ U(-10, 10), phi ~ U(-pi, pi), numpy seed {seed}")

    def run():
        s = jaxmb.solve_batch(m.constraints, q0s, params=m.params)
        s.q.block_until_ready()
        return s

    t0 = time.perf_counter()
    run()
    first = time.perf_counter() - t0
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        sols = run()
        times.append(time.perf_counter() - t0)
    wall = min(times)
    status = np.asarray(sols.status)
    n_ok = int(np.sum(status == jaxmb.Status.CONVERGED))
    print(f"  converged: {n_ok:,} of {batch:,} ({100.0 * n_ok / batch:.2f} %)")
    for s in jaxmb.Status:
        c = int(np.sum(status == s))
        if s is not jaxmb.Status.CONVERGED and c:
            print(f"    {s.name}: {c:,}")
    iters = np.asarray(sols.steps)[status == jaxmb.Status.CONVERGED]
    if iters.size:
        print(f"  steps of converged guesses: median {int(np.median(iters))}, "
              f"max {int(iters.max())}")
    configs, counts = jaxmb.unique_solutions(sols, atol=1e-6, angles=[1])
    print(f"  distinct solutions (phi compared modulo 2 pi, atol 1e-6): {len(counts)}")
    print("          r          phi   guesses")
    for (r, phi), c in zip(configs[:12], counts[:12], strict=True):
        print(f"    {r: 9.6f}  {phi: 9.6f}  {c:8,}")
    if len(counts) > 12:
        print(f"    ... and {len(counts) - 12} more, reached by {int(counts[12:].sum()):,} guesses")
    print("    (exact: r = +-5, phi = atan(4/3) = 0.927295 or atan(4/3) - pi = -2.214297)")
    print(f"  first call (compile + run): {first:.2f} s;  compile about {first - wall:.2f} s")
    print(f"  solve (best of 3, compiled): {wall:.3f} s  ->  {batch / wall:,.0f} solves/s")


def _demo(args):
    import jax
    import jax.numpy as jnp

    import jaxmb
    from jaxmb import rotations as rot

    print("jaxmb demo: the course assignment, computed by the library")
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, float64")
    _task1(rot)
    _task2(rot)
    _task3(jnp)
    _task4(jaxmb)
    if args.batch > 0:
        _batched(jaxmb, args.batch, args.seed)
    return 0


_positive_int = int_at_least(0)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxmb", description=_DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    demo = sub.add_parser("demo", help="work through the course assignment and a batched solve",
                          description=_DEMO_DESCRIPTION,
                          formatter_class=argparse.RawDescriptionHelpFormatter)
    demo.add_argument("--batch", type=_positive_int, default=100_000,
                      help="number of random initial guesses for the batched job "
                           "(default 100000; 0 skips it)")
    demo.add_argument("--seed", type=int, default=0,
                      help="NumPy seed of the random guesses (default 0)")
    add_cache_argument(demo)
    demo.set_defaults(func=_demo)
    add_analyze_parser(sub)
    add_simulate_parser(sub)
    return parser


def _version():
    from . import __version__

    return f"jaxmb {__version__}"


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    import jax

    # The command computes in float64, and keeps compiled programs on disk so that the next
    # run skips their compilation: for its own process only (importing jaxmb touches
    # neither setting).
    jax.config.update("jax_enable_x64", True)
    if not args.no_cache and os.environ.get("JAXMB_NO_CACHE", "").strip() in ("", "0"):
        from ._compile import enable_compilation_cache

        enable_compilation_cache()
    try:
        return args.func(args)
    except BrokenPipeError:  # output piped into `head` and the like: stop quietly
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - Python flushes it at exit
        return 0


if __name__ == "__main__":
    sys.exit(main())
