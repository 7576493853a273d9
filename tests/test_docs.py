"""The documentation runs as written, and the API reference covers the public API.

Every ```python block of README.md and of each page under docs/ is executed, the blocks of a
page in order in one namespace (a page reads like one script), with float64 on, matplotlib's
Agg backend and a temporary working directory. Blocks that are not meant to run use other
fences (```bash, ```text).
"""

from __future__ import annotations

import inspect
import pathlib
import re
import textwrap

import jax
import numpy as np
import pytest

import jaxmb
from jaxmb import rotations

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
_BLOCK = re.compile(r"^```python[^\n]*\n(.*?)^```", re.S | re.M)
_DIRECTIVE = re.compile(r"^:::\s*([\w.]+)", re.M)


def python_blocks(path: pathlib.Path) -> list[str]:
    return _BLOCK.findall(path.read_text(encoding="utf-8"))


PAGES = [p for p in [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))] if python_blocks(p)]


@pytest.mark.parametrize("path", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_page_examples_run(path, tmp_path, monkeypatch):
    blocks = python_blocks(path)
    import matplotlib

    matplotlib.use("Agg")
    jax.config.update("jax_enable_x64", True)
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__docs__"}
    for i, code in enumerate(blocks):
        try:
            exec(compile(code, f"{path.name}[block {i + 1}]", "exec"), namespace)
        except Exception as e:
            raise AssertionError(f"{path.relative_to(ROOT)}, python block {i + 1} failed: "
                                 f"{type(e).__name__}: {e}\n---\n{code}") from e


def _public_names():
    names = [f"jaxmb.{n}" for n in jaxmb.__all__]
    names += [f"jaxmb.rotations.{n}" for n in rotations.__all__]
    return names


def _object(full):
    """The object a public name points to (``jaxmb.x.y`` read attribute by attribute)."""
    obj = jaxmb
    for part in full.split(".")[1:]:
        obj = getattr(obj, part)
    return obj


def test_public_names_have_docstrings():
    missing = []
    for full in _public_names():
        module, _, name = full.rpartition(".")
        obj = getattr(jaxmb if module == "jaxmb" else rotations, name)
        if not (inspect.getdoc(obj) or "").strip():
            missing.append(full)
    assert not missing, f"public names without a docstring: {missing}"


def test_api_pages_cover_public_names():
    targets = set()
    for page in (DOCS / "api").glob("*.md"):
        targets.update(_DIRECTIVE.findall(page.read_text(encoding="utf-8")))
    # a name is covered by its own directive or by a directive of the module that holds it
    uncovered = [full for full in _public_names()
                 if full not in targets and full.rpartition(".")[0] not in targets - {"jaxmb"}]
    assert not uncovered, f"public names in no ':::' directive of docs/api/: {uncovered}"


def test_nav_lists_every_page():
    nav = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
    pages = [str(p.relative_to(DOCS)) for p in DOCS.rglob("*.md") if "_ext" not in p.parts]
    unlisted = [p for p in pages if p not in nav]
    assert not unlisted, f"pages missing from mkdocs.yml's nav: {unlisted}"


def _docstring_examples():
    """(name, code) of each ``Example::`` block in the docstrings of the public names: the
    indented lines after it."""
    found = []
    names = _public_names() + [f"jaxmb.mechanisms.{n}" for n in jaxmb.mechanisms.__all__] + \
        [f"jaxmb.models.{n}" for n in jaxmb.models.__all__]
    for full in names:
        doc = inspect.getdoc(_object(full)) or ""
        blocks = re.findall(r"Example[^\n]*::\n\n((?:(?: {4}.*)?\n)+)", doc + "\n")
        # every example is found: none in a form the pattern misses
        assert len(blocks) == len(re.findall(r"^Example[^\n]*::$", doc, re.M)), full
        found += [(full, textwrap.dedent(block)) for block in blocks]
    return found


EXAMPLES = _docstring_examples()


def test_docstring_examples_run():
    """Every docstring example runs as written (one namespace per example)."""
    names = {full for full, _ in EXAMPLES}
    for full in ("jaxmb.solve", "jaxmb.solve_batch", "jaxmb.kinematic_analysis",
                 "jaxmb.simulate", "jaxmb.forward_accelerations", "jaxmb.inverse_dynamics",
                 "jaxmb.consistent_initial_state", "jaxmb.degrees_of_freedom",
                 "jaxmb.mechanisms.Mechanism"):
        assert full in names, full
    jax.config.update("jax_enable_x64", True)
    for full, code in EXAMPLES:
        namespace = {"jax": jax, "jnp": jax.numpy, "np": np, "jaxmb": jaxmb, "rot": rotations}
        try:
            exec(compile(code, f"{full} docstring", "exec"), namespace)
        except Exception as e:
            raise AssertionError(f"the example of {full} failed: {type(e).__name__}: {e}"
                                 f"\n---\n{code}") from e
