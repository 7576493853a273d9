"""``jaxmb analyze``: the CSV against closed forms, the plot and animation files, user models,
errors.

Most runs call ``jaxmb.cli.main`` in this process (float64 is on already); one runs the
installed command in a subprocess, as a user would, to check it enables float64 itself.
"""

import csv
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmb import cli, models

CRANK, ROD, OMEGA = 0.2, 0.5, 2.0


def slider_crank_exact(t):
    th = OMEGA * t
    ax, ay = CRANK * jnp.cos(th), CRANK * jnp.sin(th)
    x3 = ax + jnp.sqrt(ROD**2 - ay**2)
    th2 = jnp.arctan2(-ay, x3 - ax)
    zero = jnp.zeros_like(t)
    return jnp.stack([ax / 2, ay / 2, th, (ax + x3) / 2, ay / 2, th2, x3, zero, zero], -1)


def exact_rates(times):
    def vel(t):
        return jax.jvp(slider_crank_exact, (t,), (jnp.ones_like(t),))

    def acc(t):
        (q, v), (_, a) = jax.jvp(vel, (t,), (jnp.ones_like(t),))
        return q, v, a

    return [np.asarray(x) for x in jax.vmap(acc)(jnp.asarray(times))]


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], np.array([[float(v) for v in r] for r in rows[1:]])


def check_slider_crank_csv(path, t_end, steps):
    header, table = read_csv(path)
    names = models.slider_crank().coordinate_names
    expected = ["t"] + [c for n in names for c in (n, f"{n}_dot", f"{n}_ddot")]
    assert header == expected
    assert table.shape == (steps + 1, 1 + 3 * len(names))
    times = table[:, 0]
    np.testing.assert_allclose(times, np.linspace(0.0, t_end, steps + 1), rtol=0, atol=1e-15)
    q, v, a = exact_rates(times)
    col = {h: i for i, h in enumerate(header)}
    for k, n in enumerate(names):
        np.testing.assert_allclose(table[:, col[n]], q[:, k], atol=1e-9, err_msg=n)
        np.testing.assert_allclose(table[:, col[n + "_dot"]], v[:, k], atol=1e-9, err_msg=n)
        np.testing.assert_allclose(table[:, col[n + "_ddot"]], a[:, k], atol=1e-9, err_msg=n)


@pytest.fixture(scope="module", autouse=True)
def installed_command(tmp_path_factory):
    """The command as a user runs it, in a subprocess started before the in-process tests so
    that it runs beside them; test_installed_command_writes_float64_csv collects it."""
    out = tmp_path_factory.mktemp("cli") / "run.csv"
    proc = subprocess.Popen([sys.executable, "-m", "jaxmb", "analyze", "slider-crank",
                             "--t-end", "0.5", "--steps", "10", "--csv", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    yield proc, out
    if proc.poll() is None:
        proc.kill()


def test_csv_and_plot_of_the_slider_crank(tmp_path, capsys):
    out, png = tmp_path / "out.csv", tmp_path / "out.png"
    # 200 steps over 1 s: the time grid of tests/test_kinematics.py, so the sweep compiled
    # there is reused when both files run in one pytest process
    rc = cli.main(["analyze", "slider-crank", "--t-end", "1", "--steps", "200",
                   "--csv", str(out), "--plot", str(png), "--coords", "x3", "theta2"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "201 of 201 position solves converged" in text and "No lock" in text
    assert f"wrote {out}" in text and f"wrote {png}: x3, theta2" in text
    check_slider_crank_csv(out, 1.0, 200)
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    import matplotlib.image

    h, w = matplotlib.image.imread(png).shape[:2]
    assert w > 600 and h > 600


USER_MODEL = '''
import jax.numpy as jnp
import numpy as np
from jaxmb.mechanisms import Mechanism, param, planar


def pendulum():
    """A link of length L pinned at the origin, turning at 3 rad/s."""
    mech = Mechanism("planar", name_format="{coord}")
    link = mech.add_body("link", x=0.5)
    mech.add(planar.revolute(mech.ground, link, (0.0, 0.0), (-param("L") / 2, 0.0)),
             planar.angle_driver(link, lambda t: 3.0 * t))
    return mech.to_model(params={"L": 1.0})


def not_a_model():
    return 42
'''


def test_user_model_from_a_file(tmp_path, capsys):
    src = tmp_path / "my_mech.py"
    src.write_text(USER_MODEL)
    out = tmp_path / "p.csv"
    rc = cli.main(["analyze", f"{src}:pendulum", "--t-end", "2", "--steps", "20",
                   "--csv", str(out)])
    assert rc == 0, capsys.readouterr().err
    header, table = read_csv(out)
    assert header == ["t", "x", "x_dot", "x_ddot", "y", "y_dot", "y_ddot",
                      "theta", "theta_dot", "theta_ddot"]
    t = table[:, 0]
    np.testing.assert_allclose(table[:, 1], 0.5 * np.cos(3 * t), atol=1e-12)
    np.testing.assert_allclose(table[:, 5], 1.5 * np.cos(3 * t), atol=1e-12)   # y_dot
    np.testing.assert_allclose(table[:, 3], -4.5 * np.cos(3 * t), atol=1e-11)  # x_ddot
    assert "my_mech.py:pendulum" in capsys.readouterr().out

    assert cli.main(["analyze", f"{src}:not_a_model"]) == 2
    assert "must return a jaxmb.models.Model" in capsys.readouterr().err
    assert cli.main(["analyze", f"{src}:nothing"]) == 2
    assert "has no function 'nothing' (it defines: not_a_model, pendulum)" in \
        capsys.readouterr().err


def test_a_lock_is_reported(tmp_path, capsys):
    out = tmp_path / "lock.csv"
    rc = cli.main(["analyze", "slider-crank", "--param", "rod=0.15", "--t-end", "1",
                   "--steps", "200", "--csv", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    t_lock = np.arcsin(0.15 / CRANK) / OMEGA  # 0.424
    first = int(np.ceil(t_lock / 0.005))
    assert f"LOCK at t = {first * 0.005:.6g} (time index {first} of 201)" in text
    _, table = read_csv(out)
    assert np.all(np.isnan(table[first, 1:])) and np.all(np.isfinite(table[:first]))


def test_spatial_model_by_name(tmp_path, capsys):
    out = tmp_path / "s.csv"
    # 120 steps over a turn: the grid of tests/test_mechanisms.py (its compiled sweep reused)
    assert cli.main(["analyze", "spatial-slider-crank", "--steps", "120", "--csv", str(out)]) == 0
    header, table = read_csv(out)
    assert header[1:4] == ["x_crank", "x_crank_dot", "x_crank_ddot"] and len(header) == 64
    text = capsys.readouterr().out
    assert "one crank turn" in text and "121 of 121 position solves converged" in text
    t = table[:, 0]
    i = header.index("x_slider")
    th = OMEGA * t
    x = 0.1 * np.cos(th) + np.sqrt(0.3**2 - 0.1**2 - (0.1 * np.sin(th)) ** 2)
    np.testing.assert_allclose(table[:, i], x, atol=1e-12)


@pytest.mark.parametrize("argv, message", [
    (["analyze", "no-such-model"], "unknown model 'no-such-model'"),
    (["analyze", "slider-crank", "--coords", "x9"], "unknown coordinate(s) x9"),
    (["analyze", "slider-crank", "--param", "length=2"], "no parameter 'length'"),
    (["analyze", "slider-crank", "--param", "rod"], "expects NAME=VALUE"),
    (["analyze", "slider-crank", "--plot", "out.pdf"], "ending in .png"),
    (["analyze", "missing.py:f"], "not found"),
    (["analyze", "slider-crank", "--animate", "a.gif"],
     "animations need a model built from jaxmb.mechanisms (its joints give the points to "
     "draw); slider-crank has hand-written constraints. Ready models that have one: "
     "slider-crank-built, four-bar-built, spatial-slider-crank"),
    (["analyze", "four-bar-built", "--animate", "a.avi"], "ending in .gif or .mp4"),
])
def test_command_line_mistakes(argv, message, capsys):
    assert cli.main(argv) == 2
    assert message in capsys.readouterr().err


def test_animation_of_a_mechanism_that_locks(tmp_path, capsys):
    from PIL import Image

    gif = tmp_path / "lock.gif"
    # rod < crank: the mechanism locks at t = 0.424 and stays locked until t = 1.15; the
    # frames of the locked times are drawn without bodies, so every time keeps its frame
    rc = cli.main(["analyze", "slider-crank-built", "--param", "rod=0.15", "--t-end", "1.5",
                   "--steps", "15", "--animate", str(gif), "--fps", "5"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "LOCK at t = 0.5" in text and f"wrote {gif}: 16 frames at 5 frames/s" in text
    with Image.open(gif) as im:
        assert im.n_frames == 16 and im.info["duration"] == 200  # ms per frame at 5 fps
        frames = []
        for k in (0, 6):  # t = 0 (assembled) and t = 0.6 (locked)
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB"), dtype=np.int16))
    # the locked frame lacks the bodies: fewer coloured (non-grey) pixels
    coloured = [int(np.sum(np.ptp(f, axis=2) > 60)) for f in frames]
    assert coloured[1] < coloured[0] - 500


def test_ready_models_that_animate_have_their_mechanism():
    """The models behind the command's ready names (docs/cli.md): the ones it animates are
    built from jaxmb.mechanisms, with the same coordinates and equations."""
    built = [models.slider_crank_built(), models.four_bar_built(),
             models.spatial_slider_crank()]
    plain = [models.slider_crank(), models.four_bar(), models.four_bar(mode="crossed"),
             models.closed_chain(), models.seed_task4()]
    for model in plain:
        assert model.mechanism is None
    for model in built:
        assert model.mechanism.coordinate_names == tuple(model.coordinate_names)
        np.testing.assert_allclose(model.mechanism(model.q0, 0.0, model.params),
                                   model.constraints(model.q0, 0.0, model.params), atol=1e-14)


def test_missing_matplotlib_gives_a_clear_message(tmp_path, capsys, monkeypatch):
    for mod in list(sys.modules):
        if mod == "matplotlib" or mod.startswith("matplotlib."):
            monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    out = tmp_path / "a.csv"
    rc = cli.main(["analyze", "slider-crank", "--t-end", "1", "--steps", "50", "--csv",
                   str(out), "--plot", str(tmp_path / "a.png")])
    assert rc == 2
    assert "--plot needs matplotlib" in capsys.readouterr().err
    assert out.exists() and not (tmp_path / "a.png").exists()  # the CSV is written first


def test_help_lists_the_ready_models(capsys):
    with pytest.raises(SystemExit):
        cli.main(["analyze", "--help"])
    text = capsys.readouterr().out
    for name in ("slider-crank", "four-bar", "closed-chain", "spatial-slider-crank"):
        assert name in text


def test_installed_command_writes_float64_csv(installed_command):
    proc, out = installed_command
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    check_slider_crank_csv(out, 0.5, 10)  # 1e-9 holds only if the command enabled float64
