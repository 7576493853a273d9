"""``jaxmb simulate``: the CSV against exact motions and published references, the GIF and PNG
files, exit statuses and command-line mistakes.

Every run calls ``jaxmb.cli.main`` in this process (float64 is on already). The command builds
each ready model once per process, so runs of one model with the same number of samples share
their compiled code; the runs here are short (few samples, short spans, small GIFs).
"""

import csv
import sys

import numpy as np
import pytest
from PIL import Image
from scipy.special import ellipk

from jaxmb import cli, models

G, L = 9.81, 1.0
# the default pendulum is released at rest from the horizontal (amplitude pi/2): its period is
# 4 sqrt(L/g) K(m) with m = sin^2(amplitude / 2), and at half a period it is at rest at the
# other horizontal, (x, y) = (-L, 0)
HALF_PERIOD = float(2 * np.sqrt(L / G) * ellipk(np.sin(np.pi / 4) ** 2))
PENDULUM_STEPS = "20"  # all pendulum runs use 21 samples, so they share one compilation
# the ready models of `jaxmb simulate` (docs/cli.md), and those it can animate
READY = ("pendulum", "double-pendulum", "slider-crank-dynamics", "slider-crank-driven",
         "heavy-top", "andrews-squeezer", "bricard", "n-four-bar", "flyball-governor")
ANIMATED = ("pendulum", "double-pendulum", "slider-crank-dynamics", "slider-crank-driven",
            "heavy-top", "bricard", "n-four-bar", "flyball-governor")


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], np.array([[float(v) for v in r] for r in rows[1:]])


def columns(path):
    header, table = read_csv(path)
    return header, {h: table[:, i] for i, h in enumerate(header)}


def test_pendulum_half_period_energy_and_tension(tmp_path, capsys):
    out, png, gif = tmp_path / "p.csv", tmp_path / "p.png", tmp_path / "p.gif"
    rc = cli.main(["simulate", "pendulum", "--t-end", repr(HALF_PERIOD), "--steps",
                   PENDULUM_STEPS, "--rtol", "1e-10", "--atol", "1e-12", "--csv", str(out),
                   "--plot", str(png), "--animate", str(gif), "--fps", "10"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "21 of 21 times reached" in text and "energy T + V" in text
    assert f"wrote {gif}: 21 frames at 10 frames/s" in text
    header, c = columns(out)
    assert header == ["t", "x_bob", "x_bob_dot", "x_bob_ddot", "y_bob", "y_bob_dot",
                      "y_bob_ddot", "theta_bob", "theta_bob_dot", "theta_bob_ddot", "lam_0",
                      "lam_1", "drift"]
    np.testing.assert_allclose(c["t"], np.linspace(0, HALF_PERIOD, 21), rtol=0, atol=1e-15)
    x, y, xd, yd = c["x_bob"], c["y_bob"], c["x_bob_dot"], c["y_bob_dot"]
    # the exact, nonlinear motion at half a period; rtol 1e-10 per step leaves a global
    # error of some 1e-10 (2.8e-11 when this was written), so 1e-8 has room to spare
    np.testing.assert_allclose([x[-1], y[-1], xd[-1], yd[-1]], [-L, 0, 0, 0], atol=1e-8)
    assert np.all(y[1:-1] < -1e-3)  # it swings below the pivot all the way
    # on the circle (the projection after every step) and energy conserved: E(0) = 0
    np.testing.assert_allclose(np.hypot(x, y), L, rtol=0, atol=1e-13)
    assert np.max(c["drift"]) < 1e-13
    energy = 0.5 * (xd**2 + yd**2) + G * y  # m = 1
    assert np.max(np.abs(energy)) < 1e-8
    # the multipliers are the link's pull on the bob (C = pivot - bob, force -C_q^T lam =
    # lam): tension m (v^2 / L + g cos phi) = 3 m g cos phi along the link, cos phi = -y / L
    tension = 3 * G * (-y / L)
    np.testing.assert_allclose(c["lam_0"], tension * (-x / L), atol=1e-7)
    np.testing.assert_allclose(c["lam_1"], tension * (-y / L), atol=1e-7)
    # the accelerations: tangential g sin phi and centripetal v^2 / L
    np.testing.assert_allclose(c["y_bob_ddot"], -G + tension * (-y / L), atol=1e-7)

    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 21 and im.size == (480, 480)


def test_a_run_that_stops_early_exits_1(tmp_path, capsys):
    out = tmp_path / "m0.csv"
    # a massless bob: the saddle-point system is singular, so no time can be reached
    rc = cli.main(["simulate", "pendulum", "--steps", PENDULUM_STEPS, "--param", "m=0",
                   "--csv", str(out)])
    captured = capsys.readouterr()
    assert rc == 1
    assert "0 of 21 times reached" in captured.out and "SINGULAR" in captured.out
    assert "the run stopped before t = 0" in captured.err
    _, c = columns(out)
    assert np.all(np.isnan(c["x_bob"])) and np.all(np.isnan(c["lam_0"]))
    np.testing.assert_allclose(c["t"], np.linspace(0, 2, 21))


def test_andrews_squeezer_against_the_reference(tmp_path, capsys):
    out = tmp_path / "a.csv"
    assert cli.main(["simulate", "andrews-squeezer", "--steps", "10", "--csv", str(out)]) == 0
    text = capsys.readouterr().out
    assert "0 .. 0.03 s (default)" in text and "11 of 11 times reached" in text
    assert "42 in all" in text  # the long parameter list is cut short
    header, table = read_csv(out)
    names = models.andrews_squeezer(driven=False).coordinate_names
    t_ref, q_ref, v_ref = models.andrews_squeezer_reference()
    assert header[1:4] == ["beta", "beta_dot", "beta_ddot"]
    assert header[-7:] == [f"lam_{k}" for k in range(6)] + ["drift"]
    assert table[-1, 0] == t_ref
    q = table[-1, [header.index(n) for n in names]]
    q_dot = table[-1, [header.index(n + "_dot") for n in names]]
    # the test set's reference (PSIDE at 1e-14); the defaults rtol 1e-8, atol 1e-10 reach it
    # to 1.5e-9 in the positions and 2e-7 in the velocities (which reach 1400 rad/s)
    np.testing.assert_allclose(q, q_ref, rtol=1e-7)
    np.testing.assert_allclose(q_dot, v_ref, rtol=1e-5)


def test_heavy_top_precesses_steadily_and_animates_in_3d(tmp_path, capsys):
    out, gif = tmp_path / "top.csv", tmp_path / "top.gif"
    rc = cli.main(["simulate", "heavy-top", "--t-end", "0.2", "--steps", "12", "--csv",
                   str(out), "--animate", str(gif)])
    assert rc == 0
    assert "13 of 13 times reached" in capsys.readouterr().out
    _, c = columns(out)
    # the model starts in steady precession (tilt 0.3, spin 60 rad/s): the centre of mass,
    # 0.05 m up the axis, stays at the height l cos(tilt) and turns about z at the rate Omega
    l, tilt = 0.05, 0.3
    omega = models.heavy_top_precession(1.0, l, 4e-3, 8e-3, tilt, 60.0, G)
    x, y, z = c["x_top"], c["y_top"], c["z_top"]
    np.testing.assert_allclose(z, l * np.cos(tilt), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.sqrt(x**2 + y**2 + z**2), l, rtol=0, atol=1e-14)
    azimuth = np.unwrap(np.arctan2(y, x))
    np.testing.assert_allclose(azimuth - azimuth[0], omega * c["t"], rtol=0, atol=1e-8)
    p = np.stack([c[f"e{k}_top"] for k in range(4)], -1)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 1.0, atol=1e-14)
    with Image.open(gif) as im:
        assert im.n_frames == 13


def test_ready_models_with_mass_and_their_mechanisms():
    """The models behind the command's ready names: each with dynamics and an initial
    velocity, a mechanism for those it animates."""
    ready = {"pendulum": models.pendulum(), "double-pendulum": models.double_pendulum(),
             "slider-crank-dynamics": models.slider_crank_dynamics(driven=False),
             "slider-crank-driven": models.slider_crank_dynamics(driven=True),
             "heavy-top": models.heavy_top(),
             "andrews-squeezer": models.andrews_squeezer(driven=False),
             "bricard": models.bricard(), "n-four-bar": models.n_four_bar(),
             "flyball-governor": models.flyball_governor()}
    assert set(ready) == set(READY)
    for name, model in ready.items():
        assert model.dynamics is not None and model.q_dot0 is not None, name
        assert (model.mechanism is not None) == (name in ANIMATED), name
    free = ready["slider-crank-dynamics"]
    assert free.params["torque"] == 0 and free.q_dot0[2] == pytest.approx(2.0)  # turning
    assert free.constraints(free.q0, 0.0, free.params).shape == (8,)  # no driver


NO_MASS = '''
from jaxmb.mechanisms import Mechanism, param, planar


def link():
    mech = Mechanism("planar")
    body = mech.add_body("link", x=0.5)
    mech.add(planar.revolute(mech.ground, body, (0.0, 0.0), (-param("L") / 2, 0.0)))
    return mech.to_model(params={"L": 1.0})


def swing():
    mech = Mechanism("planar", gravity=(0.0, -9.81))
    body = mech.add_body("link", x=0.5, mass=2.0, inertia=1 / 6)
    mech.add(planar.revolute(mech.ground, body, (0.0, 0.0), (-0.5, 0.0)))
    return mech.to_model()
'''


def test_user_models_from_a_file(tmp_path, capsys):
    src = tmp_path / "mine.py"
    src.write_text(NO_MASS)
    assert cli.main(["simulate", f"{src}:link"]) == 2
    assert "mine.py:link has no dynamics" in capsys.readouterr().err
    out = tmp_path / "swing.csv"
    assert cli.main(["simulate", f"{src}:swing", "--steps", "4", "--t-end", "0.5", "--csv",
                     str(out), "--animate", str(tmp_path / "swing.gif")]) == 0
    assert "mine.py:swing" in capsys.readouterr().out
    header, table = read_csv(out)
    for name in ("x_link_dot", "y_link_dot", "theta_link_dot"):  # q_dot0 = 0
        assert table[0, header.index(name)] == 0.0
    assert (tmp_path / "swing.gif").exists()


@pytest.mark.parametrize("argv, message", [
    (["simulate", "no-such-model"], "unknown model 'no-such-model': use one of pendulum"),
    (["simulate", "slider-crank"], "'slider-crank' is a kinematic model without mass"),
    (["simulate", "andrews-squeezer", "--animate", "a.gif"],
     "animations need a model built from jaxmb.mechanisms"),
    (["simulate", "pendulum", "--param", "length=2"], "no parameter 'length' (it has L, m, g)"),
    (["simulate", "pendulum", "--param", "L"], "--param expects NAME=VALUE, got 'L'"),
    (["simulate", "pendulum", "--param", "L=long"], "expected a number, got 'long'"),
    (["simulate", "pendulum", "--coords", "phi"], "unknown coordinate(s) phi"),
    (["simulate", "pendulum", "--t-start", "1", "--t-end", "0.5"], "must be finite and run"),
    (["simulate", "pendulum", "--plot", "p.svg"], "ending in .png"),
    (["simulate", "pendulum", "--animate", "p.avi"], "ending in .gif or .mp4"),
    (["simulate", "missing.py:f"], "not found"),
])
def test_command_line_mistakes(argv, message, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err
    if "animations need" in message:
        assert "andrews-squeezer has hand-written constraints" in err
        assert "pendulum, double-pendulum, slider-crank-dynamics, slider-crank-driven, " \
               "heavy-top" in err


@pytest.mark.parametrize("argv", [
    ["simulate", "pendulum", "--steps", "0"],
    ["simulate", "pendulum", "--fps", "0"],
    ["simulate", "pendulum", "--rtol", "-1"],
    ["simulate", "pendulum", "--atol", "-1e-9"],
    ["simulate"],
])
def test_argument_errors_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    assert "usage: jaxmb simulate" in capsys.readouterr().err


def test_mp4_without_ffmpeg_suggests_a_gif(tmp_path, capsys, monkeypatch):
    import matplotlib.animation

    monkeypatch.setattr(matplotlib.animation.writers, "is_available", lambda name: False)
    assert cli.main(["simulate", "pendulum", "--animate", str(tmp_path / "p.mp4")]) == 2
    err = capsys.readouterr().err
    assert "needs ffmpeg" in err and "ending in .gif" in err


def test_missing_matplotlib_gives_a_clear_message(tmp_path, capsys, monkeypatch):
    for mod in list(sys.modules):
        if mod == "matplotlib" or mod.startswith("matplotlib."):
            monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    assert cli.main(["simulate", "pendulum", "--animate", str(tmp_path / "p.gif")]) == 2
    assert "--animate needs matplotlib" in capsys.readouterr().err


def test_help_lists_the_ready_models(capsys):
    with pytest.raises(SystemExit):
        cli.main(["simulate", "--help"])
    text = capsys.readouterr().out
    for name in READY:
        assert name in text
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    assert "simulate" in capsys.readouterr().out


def test_method_option_runs_the_implicit_integrator(capsys):
    assert cli.main(["simulate", "pendulum", "--steps", PENDULUM_STEPS, "--t-end", "1",
                     "--method", "generalized-alpha", "--rtol", "1e-6", "--atol", "1e-6"]) == 0
    out = capsys.readouterr().out
    assert "method: generalized-alpha" in out and "21 of 21 times reached" in out
    with pytest.raises(SystemExit):
        cli.main(["simulate", "pendulum", "--method", "rk4"])
    assert "invalid choice: 'rk4'" in capsys.readouterr().err
    # the implicit method takes independent constraints only: a clear error, not a traceback
    assert cli.main(["simulate", "pendulum", "--steps", PENDULUM_STEPS, "--redundant",
                     "--method", "generalized-alpha"]) == 2
    assert "needs independent constraints" in capsys.readouterr().err
