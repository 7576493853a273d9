"""The package as it was at a git revision, for the scripts that compare two versions."""

from __future__ import annotations

import os
import subprocess

HERE = os.path.dirname(os.path.abspath(__file__))


def extract_revision(rev: str, where: str) -> str:
    """Write ``jaxmb/`` as it was at ``rev`` below the directory ``where`` (``git archive``)
    and return ``where``, the directory to import it from."""
    root = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=HERE, check=True,
                          capture_output=True, text=True).stdout.strip()
    archive = subprocess.run(["git", "archive", rev, "jaxmb"], cwd=root, check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", where], input=archive, check=True)
    return where
