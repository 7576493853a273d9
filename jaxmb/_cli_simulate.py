"""``jaxmb simulate``: forward dynamics of a ready model with mass or a user's model, to CSV,
a plot and an animation.

Kept apart from :mod:`jaxmb.cli`, which registers the subcommand; it shares the model loading,
parameter, CSV, plot and animation functions of :mod:`jaxmb._cli_analyze`. Runs in float64 (the
CLI enables ``jax_enable_x64`` for its own process). matplotlib is imported only for
``--plot`` and ``--animate``.
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
import time

import numpy as np

from ._cli_analyze import (
    READY_NAMES,
    CliError,
    _default_coords,
    _override,
    _range,
    add_animation_arguments,
    add_cache_argument,
    check_outputs,
    float_above,
    int_at_least,
    load_model,
    model_coordinates,
    plot,
    write_animation,
    write_csv,
)

DESCRIPTION = """\
Integrate the equations of motion of a mechanism with mass and write its motion.

MODEL is a ready model name (see below) or FILE.py:FUNCTION, a function of no arguments in
your own file that returns a jaxmb.models.Model with dynamics (mech.to_model(...) of a
jaxmb.mechanisms.Mechanism whose bodies have mass, or a Model built with a jaxmb.Dynamics and
q_dot0). The initial state (the model's q0 and q_dot0) is first made consistent with the
constraints at --t-start (jaxmb.consistent_initial_state); the motion is then integrated by
Dormand-Prince 5(4), or the implicit generalized-alpha method (--method; stiff models take it
by default), with error control (--rtol, --atol), the state projected back onto the
constraints after every step, and reported at --steps equal steps from --t-start to --t-end
(--steps + 1 samples). The summary gives the times reached, the steps taken, the constraint
drift, the change of the energy T + V (models built from jaxmb.mechanisms) and the range of
the chosen coordinates.

The CSV has a header row: t; for each coordinate NAME the columns NAME, NAME_dot and
NAME_ddot (all coordinates, in the model's order); lam_0 .. lam_(m-1), the Lagrange
multipliers (the constraint forces are -C_q^T lam); and drift, max|C| at that time. Full
float64 precision; nan at times the run did not reach. The plot (needs matplotlib: pip
install 'jaxmb[plot]') shows the chosen coordinates' position, velocity and acceleration
against time. The animation (--animate FILE.gif, or FILE.mp4 when ffmpeg is installed) draws
the bodies through their joint points; it needs a model built from jaxmb.mechanisms
({animated}).

The exit status is 0 when every time was reached, 1 when the run stopped early (the summary
says why) or the initial state could not be assembled, 2 for a mistake on the command line.

Ready models: {models}

Examples:
  jaxmb simulate pendulum --t-end 4 --csv pendulum.csv --plot pendulum.png
  jaxmb simulate double-pendulum --t-end 10 --steps 500 --animate double_pendulum.gif
  jaxmb simulate heavy-top --t-end 1 --animate top.gif
  jaxmb simulate andrews-squeezer --csv andrews.csv      (to t = 0.03 s, the test set's end)
  jaxmb simulate bricard --plot bricard.png              (IFToMM A04: 10 s, redundant joints)
  jaxmb simulate n-four-bar                              (IFToMM A02, through its singular
                                                          configurations: --redundant itself)
  jaxmb simulate flyball-governor --plot governor.png   (IFToMM A05: stiff; the implicit
                                                          generalized-alpha method itself)
  jaxmb simulate pendulum --param L=2 --coords theta_bob --plot long.png
  jaxmb simulate my_mechanism.py:build --t-end 5 --csv my.csv
"""


def _ready_builders():
    from . import models

    return {
        "pendulum": models.pendulum,
        "double-pendulum": models.double_pendulum,
        "slider-crank-dynamics": lambda: models.slider_crank_dynamics(driven=False),
        "slider-crank-driven": lambda: models.slider_crank_dynamics(driven=True),
        "heavy-top": models.heavy_top,
        "andrews-squeezer": lambda: models.andrews_squeezer(driven=False),
        "bricard": models.bricard,
        "n-four-bar": models.n_four_bar,
        "flyball-governor": models.flyball_governor,
    }


READY_NAMES_DYNAMIC = ("pendulum", "double-pendulum", "slider-crank-dynamics",
                       "slider-crank-driven", "heavy-top", "andrews-squeezer", "bricard",
                       "n-four-bar", "flyball-governor")
# the ready models with mass built from jaxmb.mechanisms, which --animate can draw
ANIMATED_NAMES = ("pendulum", "double-pendulum", "slider-crank-dynamics",
                  "slider-crank-driven", "heavy-top", "bricard", "n-four-bar",
                  "flyball-governor")
# --t-end when not given: the span of the model's reference problem, else DEFAULT_T_END
_T_END = {"andrews-squeezer": 0.03, "bricard": 10.0, "n-four-bar": 10.0,
          "flyball-governor": 10.0}
# the ready models that go through singular configurations: the redundant solve by default
_REDUNDANT = ("n-four-bar",)
# the stiff ready models: the implicit method by default (--method overrides it)
_STIFF = ("flyball-governor",)
DEFAULT_T_END = 2.0


def _nonnegative(text):
    """An argparse type: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return value


@functools.cache
def _ready(name):
    """The ready model ``name``, built once per process: repeated runs in one process (tests,
    notebooks) reuse its compiled functions."""
    return _ready_builders()[name]()


def add_parser(sub):
    p = sub.add_parser(
        "simulate", help="forward dynamics over time: CSV, plot, animation and a summary",
        description=DESCRIPTION.format(models=", ".join(READY_NAMES_DYNAMIC),
                                       animated=", ".join(ANIMATED_NAMES)),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", metavar="MODEL",
                   help="a ready model name or FILE.py:FUNCTION returning a Model with dynamics")
    p.add_argument("--t-start", type=float, default=0.0, metavar="T0",
                   help="first time, s (default 0): the initial state is taken there")
    p.add_argument("--t-end", type=float, default=None, metavar="T",
                   help=f"last time, s (default {DEFAULT_T_END:g}; 0.03 for andrews-squeezer, "
                        f"10 for bricard and n-four-bar, the spans of their benchmark problems)")
    p.add_argument("--steps", type=int_at_least(1), default=100, metavar="N",
                   help="number of output steps (default 100; N + 1 samples); the integrator "
                        "chooses its own steps between them")
    p.add_argument("--rtol", type=float_above(0.0), default=1e-8,
                   help="relative error tolerance per step (default 1e-8)")
    p.add_argument("--atol", type=_nonnegative, default=1e-10,
                   help="absolute error tolerance per step (default 1e-10)")
    p.add_argument("--max-steps", type=int_at_least(1), default=100_000, metavar="N",
                   help="most integration steps before giving up (default 100000)")
    p.add_argument("--method", choices=("dopri5", "generalized-alpha"), default=None,
                   help="the integrator: dopri5 (explicit, the default) or generalized-alpha "
                        "(implicit, for stiff models; the default of flyball-governor)")
    p.add_argument("--redundant", action="store_true",
                   help="solve for redundant constraints or through singular configurations "
                        "(augmented Lagrangian accelerations, minimum-norm multipliers); "
                        "taken anyway where C_q has dependent rows at the start, and for "
                        "n-four-bar")
    p.add_argument("--csv", metavar="FILE", help="write the motion to this CSV file")
    p.add_argument("--plot", metavar="FILE.png", help="plot the chosen coordinates to this PNG")
    p.add_argument("--coords", nargs="+", metavar="NAME",
                   help="coordinates to plot and list in the summary (default: those that "
                        "move, at most 8)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="override a scalar model parameter, e.g. --param L=2 (repeatable)")
    add_animation_arguments(p)
    add_cache_argument(p)
    p.set_defaults(func=run)
    return p


# --------------------------------------------------------------------------------------------
# loading a model with mass


def load_dynamic_model(spec: str):
    """A Model with dynamics from a ready name or ``FILE.py:FUNCTION``; ``(model, label)``."""
    key = spec.strip().lower().replace("_", "-")
    if key in READY_NAMES_DYNAMIC:
        return _ready(key), key
    if key in READY_NAMES:
        raise CliError(f"{key!r} is a kinematic model without mass, so it has no dynamics to "
                       f"simulate (run 'jaxmb analyze {key}' for its kinematics); models with "
                       f"mass: {', '.join(READY_NAMES_DYNAMIC)}")
    if ":" not in spec and not spec.endswith(".py"):
        raise CliError(f"unknown model {spec!r}: use one of {', '.join(READY_NAMES_DYNAMIC)}, "
                       f"or FILE.py:FUNCTION for a function in your own file that returns a "
                       f"jaxmb.models.Model with dynamics")
    model, label = load_model(spec)
    if getattr(model, "dynamics", None) is None:
        raise CliError(f"the model from {label} has no dynamics (its 'dynamics' is None): give "
                       f"its bodies mass (Mechanism.add_body(..., mass=..., inertia=...)) and "
                       f"return mech.to_model(...), or build the Model with a jaxmb.Dynamics")
    from .dynamics import Dynamics

    if not isinstance(model.dynamics, Dynamics):
        raise CliError(f"the model from {label} has dynamics of type "
                       f"{type(model.dynamics).__name__}; expected a jaxmb.Dynamics")
    return model, label


# --------------------------------------------------------------------------------------------
# the command


def run(args) -> int:
    try:
        return _run(args)
    except CliError as err:
        print(f"jaxmb simulate: error: {err}", file=sys.stderr)
        return 2


def _run(args) -> int:
    # float64 is switched on by jaxmb.cli.main for the whole command
    import jax

    import jaxmb

    model, label = load_dynamic_model(args.model)
    names, q0 = model_coordinates(model)
    q_dot0 = np.zeros_like(q0) if model.q_dot0 is None else np.asarray(model.q_dot0,
                                                                          dtype=np.float64)
    if q_dot0.shape != q0.shape:
        raise CliError(f"the model's q_dot0 has shape {q_dot0.shape}, q0 {q0.shape}")
    params = _override(model.params, args.param)
    t_end = args.t_end if args.t_end is not None else _T_END.get(label, DEFAULT_T_END)
    why = "--t-end" if args.t_end is not None else "default"
    if not (math.isfinite(t_end) and math.isfinite(args.t_start)) or t_end <= args.t_start:
        raise CliError(f"the time span must be finite and run forward (--t-end after "
                       f"--t-start), got {args.t_start} .. {t_end}")
    chosen = args.coords
    check_outputs(args, names, model, label, ANIMATED_NAMES)
    times = np.linspace(args.t_start, t_end, args.steps + 1)
    dyn = model.dynamics

    print(f"jaxmb simulate: {label}" + (f" ({model.description})"
                                        if getattr(model, "description", "") else ""))
    if isinstance(params, dict) and params:
        _print_params(params)
    print(f"  times: {args.t_start:g} .. {t_end:.6g} s ({why}), {args.steps} steps, "
          f"{len(times)} samples, dt = {(t_end - args.t_start) / args.steps:.6g} s; "
          f"rtol {args.rtol:g}, atol {args.atol:g}")
    m = int(jax.eval_shape(lambda x: dyn.constraints(x, times[0], params), q0).shape[0])
    print(f"  {len(names)} coordinates, {m} constraint equations")

    t0 = time.perf_counter()
    q_init, q_dot_init, status = jaxmb.consistent_initial_state(dyn, q0, q_dot0, times[0], params)
    status = jaxmb.DynamicsStatus(int(status))
    if status != jaxmb.DynamicsStatus.OK:
        print(f"jaxmb simulate: the initial state could not be made consistent at t = "
              f"{times[0]:g}: {status.name}: {status.message}", file=sys.stderr)
        return 1
    q_init, q_dot_init = np.asarray(q_init), np.asarray(q_dot_init)
    moved_q, moved_v = np.max(np.abs(q_init - q0)), np.max(np.abs(q_dot_init - q_dot0))
    print(f"  initial state on the constraints: q moved by {moved_q:.2e}, q_dot by "
          f"{moved_v:.2e} (largest component)")

    # dependent rows of C_q at the start (Bricard's mechanism): the redundant solve
    extra = int(jaxmb.degrees_of_freedom(dyn.constraints, q_init, times[0], params).redundant)
    if extra > 0:
        print(f"  redundant constraints: {extra} dependent row(s) of C_q at the start; "
              f"simulating with redundant=True (minimum-norm multipliers)")
    elif args.redundant or label in _REDUNDANT:
        why = "--redundant" if args.redundant else "its singular configurations"
        print(f"  {why}: the augmented Lagrangian solve (redundant=True)")
    redundant = extra > 0 or args.redundant or label in _REDUNDANT
    # (a bool: the rank read above covers what C_q's structure shows, so simulate need not
    # read it again)
    method = args.method or ("generalized-alpha" if label in _STIFF else "dopri5")
    if method == "generalized-alpha" and redundant:
        raise CliError("--method generalized-alpha needs independent constraints, and this run "
                       "takes the redundant solve (redundant constraints, --redundant, or a "
                       "model that goes through singular configurations): use --method "
                       "dopri5")
    if method != "dopri5":
        print(f"  method: {method}" + ("" if args.method else " (a stiff model)"))
    res = jaxmb.simulate(dyn, q_init, q_dot_init, times, params, method=method,
                         rtol=args.rtol, atol=args.atol, max_steps=args.max_steps,
                         redundant=bool(redundant))
    res.q.block_until_ready()
    wall = time.perf_counter() - t0
    q, q_dot, q_ddot, lam = (np.asarray(a) for a in (res.q, res.q_dot, res.q_ddot, res.lam))
    # the times the run reached (where it went through a singular configuration too: the
    # summary lists those)
    ok = np.asarray(res.reached)
    print("  " + res.summary().replace("\n", "\n  "))
    print(f"  simulation (compile + run): {wall:.2f} s")
    mech = getattr(model, "mechanism", None)
    if mech is not None and ok.any():
        _print_energy(mech, times, q, q_dot, params, ok)

    if not chosen:
        chosen = _default_coords(names, q)
    print(f"  {'coordinate':<14} {'position (min .. max)':>26} {'velocity':>26} "
          f"{'acceleration':>26}")
    for c in chosen:
        i = names.index(c)
        print(f"  {c:<14} {_range(q[:, i]):>26} {_range(q_dot[:, i]):>26} "
              f"{_range(q_ddot[:, i]):>26}")

    if args.csv:
        extra = {f"lam_{k}": lam[:, k] for k in range(lam.shape[1])}
        extra["drift"] = np.asarray(res.drift)
        write_csv(args.csv, names, times, q, q_dot, q_ddot, extra)
        lams = f"lam_0 .. lam_{m - 1}, " if m else ""
        print(f"  wrote {args.csv}: {len(times)} rows, {1 + 3 * len(names) + len(extra)} "
              f"columns (t, NAME, NAME_dot, NAME_ddot per coordinate, {lams}drift)")
    stop_time = float(times[np.argmin(ok)]) if not ok.all() else None
    if args.plot:
        plot(args.plot, names, times, q, q_dot, q_ddot, chosen, ~ok, stop_time, title=label,
             locked_label="not reached", lock_label="stopped")
        print(f"  wrote {args.plot}: {', '.join(chosen)}")
    if args.animate:
        write_animation(args.animate, model, times, q, params, args.fps, label)
    if not ok.all():
        print(f"jaxmb simulate: the run stopped before t = {stop_time:.6g} (see the summary "
              f"above)", file=sys.stderr)
        return 1
    return 0


def _print_params(params, width=88):
    """The scalar parameters on one line, cut short (with their count) when they are many."""
    items = [f"{k}={v:g}" for k, v in params.items() if np.ndim(v) == 0]
    if not items:
        return
    line = ", ".join(items)
    if len(line) > width:
        shown = []
        for it in items:
            if len(", ".join([*shown, it])) > width - 30:
                break
            shown.append(it)
        line = f"{', '.join(shown)}, ... ({len(items)} in all; set one with --param NAME=VALUE)"
    print(f"  params: {line}")


def _print_energy(mech, times, q, q_dot, params, ok):
    """T + V at the first and last time reached, and its largest deviation over the run."""
    import jax
    import jax.numpy as jnp

    def energy(qk, vk):
        T, V = mech.energy(qk, vk, params)
        return jnp.stack([T, V])

    TV = np.asarray(jax.jit(jax.vmap(energy))(jnp.asarray(q[ok]), jnp.asarray(q_dot[ok])))
    E = TV.sum(axis=1)
    t_ok = times[ok]
    notes = []
    if any("driver" in e for j in mech.joints for e in j.equation_names):
        notes.append("a driver does work on the mechanism")
    if any(f.potential is None for f in mech.force_elements):
        notes.append("applied forces may do work")
    scale = float(np.max(np.abs(TV[:, 0])))
    dev = float(np.max(np.abs(E - E[0])))
    rel = f" ({dev / scale:.1e} of the largest kinetic energy)" if scale > 0 and not notes else ""
    print(f"  energy T + V: {E[0]:.10g} at t = {t_ok[0]:g}, {E[-1]:.10g} at t = {t_ok[-1]:g} "
          f"(change {E[-1] - E[0]:.2e})")
    print(f"    largest |E - E(t0)| over the run: {dev:.2e}{rel}")
    if notes:
        print(f"    (not conserved in general: {'; '.join(notes)})")
