"""The dependency floors are stated once and kept consistent: pyproject.toml's lower bounds are
the versions .ci/floors.txt pins (CI runs the suite a second time with them), and README.md
names them."""

import pathlib
import re
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _floors_in_pyproject():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    floors = {}
    for dep in deps:
        m = re.fullmatch(r"([A-Za-z0-9_.-]+)\s*>=\s*([0-9.]+)", dep.split(";")[0].strip())
        assert m, f"every runtime dependency has a floor (>=): {dep!r}"
        floors[m.group(1).lower()] = m.group(2)
    return floors


def _pins():
    pins = {}
    for line in (ROOT / ".ci" / "floors.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, version = line.split("==")
            pins[name.strip().lower()] = version.strip()
    return pins


def _same_release(floor, pin):
    """0.8 and 0.8.0 name the same release."""
    def parts(v):
        p = [int(x) for x in v.split(".")]
        while p and p[-1] == 0:
            p.pop()
        return p

    return parts(floor) == parts(pin)


def test_ci_pins_every_floor_of_pyproject():
    floors, pins = _floors_in_pyproject(), _pins()
    assert set(floors) == set(pins) == {"jax", "jaxlib", "numpy", "scipy"}
    for name, floor in floors.items():
        assert _same_release(floor, pins[name]), (name, floor, pins[name])


def test_readme_states_the_floors():
    text = (ROOT / "README.md").read_text()
    for name, version in _pins().items():
        assert f"{name} {version}" in text, f"README.md should name {name} {version}"
