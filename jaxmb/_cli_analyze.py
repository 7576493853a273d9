"""``jaxmb analyze``: kinematic analysis of a ready model or a user's model, to CSV, a plot and
an animation.

Kept apart from :mod:`jaxmb.cli`, which registers the subcommand. Runs in float64 (the CLI
enables ``jax_enable_x64`` for its own process). matplotlib is imported only for ``--plot`` and
``--animate``. The loading, parameter, CSV, plot and animation functions here serve ``jaxmb
simulate`` too (:mod:`jaxmb._cli_simulate`).
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import math
import re
import sys
import time
from pathlib import Path

import numpy as np

from ._animate import MAX_FRAMES  # the most frames an animation draws (numpy only: cheap)

DESCRIPTION = """\
Drive a mechanism through time and write its positions, velocities and accelerations.

MODEL is a ready model name (see below) or FILE.py:FUNCTION, a function of no arguments in
your own file that returns a jaxmb.models.Model (constraints, q0, coordinate_names, params).
The times are --steps equal steps from --t-start to --t-end (--steps + 1 samples). At each
time the positions are solved by Newton-Raphson warm-started from the previous time, then the
velocities and accelerations; a time at which the mechanism locks (no position solution, or a
singular constraint Jacobian) is reported in the summary.

The CSV has a header row: t, then for each coordinate NAME the columns NAME, NAME_dot and
NAME_ddot (all coordinates, in the model's order; full float64 precision; nan at times that
locked). The plot (needs matplotlib: pip install 'jaxmb[plot]') shows the chosen coordinates'
position, velocity and acceleration against time; lengths are taken to be in m, angles
(theta..., phi...) in rad, time in s. The animation (--animate FILE.gif, or FILE.mp4 when
ffmpeg is installed) draws the mechanism's bodies through their joint points; it needs a model
built from jaxmb.mechanisms ({animated}).

Ready models: {models}

Examples:
  jaxmb analyze slider-crank --t-end 1 --steps 50 --csv out.csv --plot out.png
  jaxmb analyze four-bar --coords theta2 theta3 --plot four_bar.png
  jaxmb analyze four-bar-built --animate four_bar.gif
  jaxmb analyze slider-crank --param rod=0.15 --csv locked.csv     (rod < crank: it locks)
  jaxmb analyze my_mechanism.py:build --t-end 2 --csv my.csv
"""


def _ready_models():
    from . import models

    return {
        "slider-crank": models.slider_crank,
        "slider-crank-built": models.slider_crank_built,
        "four-bar": models.four_bar,
        "four-bar-crossed": lambda: models.four_bar(mode="crossed"),
        "four-bar-built": models.four_bar_built,
        "closed-chain": models.closed_chain,
        "spatial-slider-crank": models.spatial_slider_crank,
        "seed-task4": models.seed_task4,
    }


READY_NAMES = ("slider-crank", "slider-crank-built", "four-bar", "four-bar-crossed",
               "four-bar-built", "closed-chain", "spatial-slider-crank", "seed-task4")
# the ready models built from jaxmb.mechanisms, which --animate can draw
ANIMATED_NAMES = ("slider-crank-built", "four-bar-built", "spatial-slider-crank")


class CliError(Exception):
    """A mistake on the command line: printed as one message, exit status 2."""


def add_parser(sub):
    p = sub.add_parser(
        "analyze", help="kinematic analysis over time: CSV, plot, animation and a summary",
        description=DESCRIPTION.format(models=", ".join(READY_NAMES),
                                       animated=", ".join(ANIMATED_NAMES)),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", metavar="MODEL",
                   help="a ready model name or FILE.py:FUNCTION returning a Model")
    p.add_argument("--t-start", type=float, default=0.0, metavar="T0",
                   help="first time, s (default 0)")
    p.add_argument("--t-end", type=float, default=None, metavar="T",
                   help="last time, s (default: one crank turn, 2 pi / omega, for models "
                        "with an 'omega' parameter; otherwise 1)")
    p.add_argument("--steps", type=_steps, default=100, metavar="N",
                   help="number of time steps (default 100; N + 1 samples)")
    p.add_argument("--csv", metavar="FILE", help="write the trajectories to this CSV file")
    p.add_argument("--plot", metavar="FILE.png", help="plot the chosen coordinates to this PNG")
    p.add_argument("--coords", nargs="+", metavar="NAME",
                   help="coordinates to plot and list in the summary (default: those that "
                        "move, at most 8)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="override a scalar model parameter, e.g. --param rod=0.3 "
                        "(repeatable; q0 then serves as the initial guess)")
    add_animation_arguments(p)
    add_cache_argument(p)
    p.set_defaults(func=run)
    return p


def add_cache_argument(p):
    """--no-cache, shared by every subcommand."""
    p.add_argument("--no-cache", action="store_true",
                   help="do not keep compiled programs on disk (by default they are kept in "
                        "$JAXMB_CACHE_DIR or ~/.cache/jaxmb, so the next run starts faster; "
                        "JAXMB_NO_CACHE=1 does the same as this flag)")


def add_animation_arguments(p):
    """--animate and --fps, shared with ``jaxmb simulate``."""
    p.add_argument("--animate", metavar="FILE.gif",
                   help="write an animation of the mechanism to this .gif file (or .mp4, "
                        "with ffmpeg installed); needs a model built from jaxmb.mechanisms")
    p.add_argument("--fps", type=float_above(0.0), default=25.0, metavar="F",
                   help="frames per second of the animation (default 25); at most "
                        f"{MAX_FRAMES} frames are drawn, evenly spaced over the samples")


def int_at_least(lowest: int):
    """An argparse type: a whole number >= ``lowest``, with a readable error otherwise."""

    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < lowest:
            raise argparse.ArgumentTypeError(f"expected a number >= {lowest}, got {value}")
        return value

    return parse


def float_above(lowest: float):
    """An argparse type: a finite number > ``lowest``, with a readable error otherwise."""

    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (math.isfinite(value) and value > lowest):
            raise argparse.ArgumentTypeError(f"expected a finite number > {lowest:g}, got "
                                             f"{text}")
        return value

    return parse


_steps = int_at_least(1)


# --------------------------------------------------------------------------------------------
# loading a model


def load_model(spec: str):
    """A Model from a ready name or ``FILE.py:FUNCTION``; returns ``(model, label)``."""
    ready = _ready_models()
    key = spec.strip().lower().replace("_", "-")
    if key in ready:
        return ready[key](), key
    if ":" not in spec and not spec.endswith(".py"):
        raise CliError(f"unknown model {spec!r}: use one of {', '.join(READY_NAMES)}, or "
                       f"FILE.py:FUNCTION for a function in your own file that returns a "
                       f"jaxmb.models.Model")
    path_text, _, func_name = spec.rpartition(":") if ":" in spec else (spec, "", "")
    if not func_name:
        raise CliError(f"{spec!r}: name the function too, as FILE.py:FUNCTION")
    path = Path(path_text).expanduser()
    if not path.is_file():
        raise CliError(f"model file {str(path)!r} not found")
    name = "_jaxmb_user_model_" + re.sub(r"\W", "_", path.stem)
    module_spec = importlib.util.spec_from_file_location(name, path)
    if module_spec is None or module_spec.loader is None:
        raise CliError(f"cannot import {str(path)!r} as a Python file")
    module = importlib.util.module_from_spec(module_spec)
    sys.path.insert(0, str(path.resolve().parent))
    try:
        module_spec.loader.exec_module(module)
    except Exception as err:
        raise CliError(f"importing {str(path)!r} failed: {type(err).__name__}: {err}") from err
    finally:
        sys.path.pop(0)
    fn = getattr(module, func_name, None)
    if not callable(fn):
        found = sorted(k for k, v in vars(module).items()
                       if callable(v) and not k.startswith("_")
                       and getattr(v, "__module__", None) == name)
        raise CliError(f"{str(path)!r} has no function {func_name!r} (it defines: "
                       f"{', '.join(found) or 'no public functions'})")
    try:
        model = fn()
    except Exception as err:
        raise CliError(f"{func_name}() raised {type(err).__name__}: {err}") from err
    for attr in ("constraints", "q0", "coordinate_names"):
        if not hasattr(model, attr):
            raise CliError(f"{func_name}() must return a jaxmb.models.Model (with constraints, "
                           f"q0, coordinate_names, params), got {type(model).__name__}")
    return model, f"{path.name}:{func_name}"


def _override(params, assignments):
    if not assignments:
        return params
    if not isinstance(params, dict):
        raise CliError("--param needs a model whose params are a dict; this one has "
                       f"{type(params).__name__}")
    params = dict(params)
    for a in assignments:
        key, sep, text = a.partition("=")
        key = key.strip()
        if not sep or not key:
            raise CliError(f"--param expects NAME=VALUE, got {a!r}")
        if key not in params:
            raise CliError(f"--param {key}: the model has no parameter {key!r} (it has "
                           f"{', '.join(map(str, params))})")
        if np.ndim(params[key]) != 0:
            raise CliError(f"--param {key}: only scalar parameters can be set; {key} has shape "
                           f"{np.shape(params[key])}")
        try:
            params[key] = float(text)
        except ValueError:
            raise CliError(f"--param {key}: expected a number, got {text!r}") from None
    return params


def _default_t_end(params):
    omega = params.get("omega") if isinstance(params, dict) else None
    if omega is not None and np.ndim(omega) == 0 and float(omega) != 0:
        return 2 * math.pi / abs(float(omega)), "one crank turn, 2 pi / omega"
    return 1.0, "default"


# --------------------------------------------------------------------------------------------
# output


def csv_header(names):
    header = ["t"]
    for n in names:
        header += [n, f"{n}_dot", f"{n}_ddot"]
    return header


def write_csv(path, names, times, q, q_dot, q_ddot, extra=None):
    """Write the trajectories: t, then NAME, NAME_dot, NAME_ddot for each coordinate, then
    the columns of ``extra`` (a dict: header -> values per time), in its order."""
    n = len(names)
    extra = extra or {}
    table = np.empty((len(times), 1 + 3 * n + len(extra)))
    table[:, 0] = times
    table[:, 1:1 + 3 * n:3], table[:, 2:2 + 3 * n:3], table[:, 3:3 + 3 * n:3] = q, q_dot, q_ddot
    for k, values in enumerate(extra.values()):
        table[:, 1 + 3 * n + k] = values
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(csv_header(names) + list(extra))
        for row in table:
            w.writerow([repr(float(v)) if np.isfinite(v) else "nan" for v in row])


def unit_kind(name: str) -> str:
    """``"angle"``, ``"euler"`` (Euler parameter) or ``"length"``, guessed from the name."""
    low = name.lower()
    if re.match(r"^(theta|phi|psi|alpha|beta|gamma|angle)", low):
        return "angle"
    if re.match(r"^e[0-3](_|$|\d)", low):
        return "euler"
    return "length"


_UNITS = {
    "length": ("position [m]", "velocity [m/s]", "acceleration [m/s²]"),
    "angle": ("angle [rad]", "angular velocity [rad/s]", "angular acceleration [rad/s²]"),
    "euler": ("Euler parameter [-]", "rate [1/s]", "second derivative [1/s²]"),
}
_TITLES = {"length": "lengths", "angle": "angles", "euler": "Euler parameters"}


def plot(path, names, times, q, q_dot, q_ddot, chosen, locked=None, lock_time=None,
         title="", locked_label="locked", lock_label="first lock"):
    """Three rows (position, velocity, acceleration) against time, one column per unit kind.

    Stretches of locked times are shaded (from the last good sample before to the first good
    one after), and ``lock_time``, the first locked time, is marked with a dashed line;
    ``locked_label`` and ``lock_label`` name them in the legend.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise CliError("--plot needs matplotlib, which is not installed: pip install "
                       "'jaxmb[plot]' (or pip install matplotlib)") from None
    index = [names.index(c) for c in chosen]
    kinds = []
    for i in index:
        k = unit_kind(names[i])
        if k not in kinds:
            kinds.append(k)
    spans = _locked_spans(times, locked)
    fig = Figure(figsize=(5.2 * len(kinds) + 1.0, 8.0), layout="constrained")
    FigureCanvasAgg(fig)  # Agg renders the PNG; no pyplot, no global backend change
    axes = fig.subplots(3, len(kinds), sharex=True, squeeze=False)
    for col, kind in enumerate(kinds):
        cols = [i for i in index if unit_kind(names[i]) == kind]
        for row, data in enumerate((q, q_dot, q_ddot)):
            ax = axes[row, col]
            for i in cols:
                suffix = ("", "_dot", "_ddot")[row]
                ax.plot(times, data[:, i], label=names[i] + suffix, lw=1.4)
            ax.set_ylabel(_UNITS[kind][row])
            ax.grid(True, alpha=0.3)
            if lock_time is not None and np.isfinite(lock_time):
                ax.axvline(lock_time, color="red", ls="--", lw=1.0,
                           label=f"{lock_label}, t = {lock_time:.4g} s" if row == 0 else None)
            for k, (a, b) in enumerate(spans):
                ax.axvspan(a, b, color="red", alpha=0.08, lw=0,
                           label=locked_label if row == 0 and k == 0 else None)
            if row == 0:
                ax.set_title(_TITLES[kind])
            ax.legend(loc="best", fontsize="small")
        axes[2, col].set_xlabel("time t [s]")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)


def _locked_spans(times, locked):
    """(start, end) time intervals of consecutive locked samples, each widened to the
    neighbouring samples, between which the lock sets in or ends."""
    if locked is None or not np.any(locked):
        return []
    spans, k, N = [], 0, len(times)
    while k < N:
        if locked[k]:
            j = k
            while j + 1 < N and locked[j + 1]:
                j += 1
            spans.append((times[max(k - 1, 0)], times[min(j + 1, N - 1)]))
            k = j + 1
        else:
            k += 1
    return spans


def check_animation(path, model, label, animated_names):
    """Stop early, as a CliError, when ``--animate path`` cannot be written for ``model``:
    a model without a mechanism, a file type other than .gif/.mp4, a missing writer."""
    if not path:
        return
    from ._animate import AnimationError, check_path

    if getattr(model, "mechanism", None) is None:
        raise CliError(f"animations need a model built from jaxmb.mechanisms (its joints give "
                       f"the points to draw); {label} has hand-written constraints. Ready "
                       f"models that have one: {', '.join(animated_names)}; in your own file, "
                       f"return mech.to_model(...) of a jaxmb.mechanisms.Mechanism")
    try:
        check_path(path)
    except AnimationError as err:
        raise CliError(str(err)) from None


def write_animation(path, model, times, q, params, fps, title):
    """Write ``--animate path`` (checked first by :func:`check_animation`) and report it."""
    from ._animate import AnimationError, animate

    try:
        frames = animate(model.mechanism, times, q, params, path, fps=fps, title=title,
                         max_frames=MAX_FRAMES)
    except AnimationError as err:
        raise CliError(str(err)) from None
    print(f"  wrote {path}: {frames} frames at {fps:g} frames/s")


MAX_DEFAULT_COORDS = 8


def _default_coords(names, q):
    moving = []
    for i, n in enumerate(names):
        v = q[:, i][np.isfinite(q[:, i])]
        if v.size and v.max() - v.min() > 1e-9 * max(1.0, np.abs(v).max()):
            moving.append(n)
    return (moving or list(names))[:MAX_DEFAULT_COORDS]


def _range(v):
    v = v[np.isfinite(v)]
    return f"{v.min():>11.5g} ..{v.max():>11.5g}" if v.size else f"{'(none)':>24}"


def model_coordinates(model):
    """(coordinate names, q0 as float64) of a model, checked against each other."""
    names = [str(n) for n in model.coordinate_names]
    q0 = np.asarray(model.q0, dtype=np.float64)
    if q0.shape != (len(names),):
        raise CliError(f"the model's q0 has shape {q0.shape} but it names {len(names)} "
                       f"coordinates")
    return names, q0


def check_outputs(args, names, model, label, animated_names):
    """The output options that ``analyze`` and ``simulate`` share: --coords, --plot and
    --animate, checked before anything runs."""
    if args.coords:
        unknown = [c for c in args.coords if c not in names]
        if unknown:
            raise CliError(f"--coords: unknown coordinate(s) {', '.join(unknown)}; the model "
                           f"has {', '.join(names)}")
    if args.plot and not args.plot.lower().endswith(".png"):
        raise CliError(f"--plot writes a PNG: give a file name ending in .png, got "
                       f"{args.plot!r}")
    check_animation(args.animate, model, label, animated_names)


# --------------------------------------------------------------------------------------------
# the command


def run(args) -> int:
    try:
        return _run(args)
    except CliError as err:
        print(f"jaxmb analyze: error: {err}", file=sys.stderr)
        return 2


def _run(args) -> int:
    # float64 is switched on by jaxmb.cli.main for the whole command
    import jax

    import jaxmb

    model, label = load_model(args.model)
    names, q0 = model_coordinates(model)
    params = _override(model.params, args.param)
    if args.t_end is None:
        t_end, why = _default_t_end(params)
    else:
        t_end, why = args.t_end, "--t-end"
    if not (math.isfinite(t_end) and math.isfinite(args.t_start)) or t_end == args.t_start:
        raise CliError(f"the time span must be finite and nonzero, got {args.t_start} .. "
                       f"{t_end}")
    chosen = args.coords
    check_outputs(args, names, model, label, ANIMATED_NAMES)
    times = np.linspace(args.t_start, t_end, args.steps + 1)

    print(f"jaxmb analyze: {label}" + (f" ({model.description})"
                                       if getattr(model, "description", "") else ""))
    if isinstance(params, dict) and params:
        shown = ", ".join(f"{k}={v:g}" for k, v in params.items() if np.ndim(v) == 0)
        if shown:
            print(f"  params: {shown}")
    print(f"  times: {args.t_start:g} .. {t_end:.6g} s ({why}), {args.steps} steps, "
          f"{len(times)} samples, dt = {(t_end - args.t_start) / args.steps:.6g} s")

    cons = model.constraints
    t0 = time.perf_counter()
    res = jaxmb.kinematic_analysis(cons, q0, times, params)
    res.q.block_until_ready()
    wall = time.perf_counter() - t0
    q, q_dot, q_ddot = (np.asarray(a) for a in (res.q, res.q_dot, res.q_ddot))
    m = int(jax.eval_shape(lambda x: cons(x, times[0], params), q0).shape[0])
    first_ok = np.flatnonzero(np.asarray(res.ok))
    dof_text = ""
    if first_ok.size:
        k = int(first_ok[0])
        dof = jaxmb.degrees_of_freedom(cons, q[k], times[k], params)
        dof_text = (f", {dof.dof} degrees of freedom left by the equations at t = "
                    f"{times[k]:g}" + (f" ({dof.redundant} redundant)" if dof.redundant else ""))
    print(f"  {len(names)} coordinates, {m} equations{dof_text}")
    print("  " + res.summary().replace("\n", "\n  "))
    print(f"  analysis (compile + run): {wall:.2f} s")

    if not chosen:
        chosen = _default_coords(names, q)
    print(f"  {'coordinate':<14} {'position (min .. max)':>26} {'velocity':>26} "
          f"{'acceleration':>26}")
    for c in chosen:
        i = names.index(c)
        print(f"  {c:<14} {_range(q[:, i]):>26} {_range(q_dot[:, i]):>26} "
              f"{_range(q_ddot[:, i]):>26}")

    if args.csv:
        write_csv(args.csv, names, times, q, q_dot, q_ddot)
        print(f"  wrote {args.csv}: {len(times)} rows, {1 + 3 * len(names)} columns "
              f"(t, then NAME, NAME_dot, NAME_ddot per coordinate)")
    if args.plot:
        lock_time = float(res.lock_time) if int(res.lock_index) >= 0 else None
        plot(args.plot, names, times, q, q_dot, q_ddot, chosen, np.asarray(res.locked),
             lock_time, title=label)
        print(f"  wrote {args.plot}: {', '.join(chosen)}")
    if args.animate:
        write_animation(args.animate, model, times, q, params, args.fps, label)
    return 0
