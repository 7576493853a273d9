"""Every script in examples/ runs as written (small sizes) and prints what it promises.

The scripts start together as subprocesses (each is a fresh Python with its own compiles), and
each test waits for its own, so the file takes about as long as the slowest few.
"""

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

# script -> (extra arguments, strings its output must contain)
RUNS = {
    "seed_tasks.py": ([], ["task 1", "r = 5.000000, phi = 0.927295", "CONVERGED"]),
    "slider_crank_analysis.py": (["--steps", "40", "--out", "slider_crank.png"],
                                 ["41 of 41 position solves converged", "wrote slider_crank.png"]),
    "four_bar_assembly_modes.py": (["--guesses", "300", "--steps", "40"],
                                   ["2 distinct configurations", "open", "crossed",
                                    "No trajectory locks"]),
    "link_length_gradient.py": (["--steps", "40"], ["max |autodiff - closed form|", "d/d rod"]),
    "spatial_slider_crank.py": (["--steps", "30"], ["31 of 31 position solves converged",
                                                    "crank angular velocity"]),
}


def test_every_example_is_covered():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(RUNS)


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    out = tmp_path_factory.mktemp("examples")
    procs = {name: subprocess.Popen([sys.executable, str(EXAMPLES / name), *args], cwd=out,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name, (args, _) in RUNS.items()}
    yield out, procs
    for p in procs.values():
        if p.poll() is None:
            p.kill()


@pytest.mark.parametrize("name", sorted(RUNS))
def test_example_runs(name, launched):
    out, procs = launched
    stdout, stderr = procs[name].communicate(timeout=600)
    assert procs[name].returncode == 0, stderr[-3000:]
    for text in RUNS[name][1]:
        assert text in stdout, (text, stdout[-3000:])
    if name == "slider_crank_analysis.py":
        assert (out / "slider_crank.png").read_bytes()[:4] == b"\x89PNG"
