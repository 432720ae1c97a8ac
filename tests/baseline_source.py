"""A module as it was at an earlier revision, read from git: the oracle of a rewrite (the Python code
that a compiled kernel replaced), on this tree's other modules. Skips the test where the revision
is not in the checkout (a shallow clone)."""
from __future__ import annotations

import subprocess
import types
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def baseline_source(rev: str, path: str) -> str:
    """The text of ``path`` (relative to the repository) at revision ``rev``."""
    try:
        return subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:{path}"], check=True,
                              capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip(f"revision {rev} not in this checkout (a shallow clone)")


def baseline_module(rev: str, path: str, name: str) -> types.ModuleType:
    """``path`` at ``rev`` executed as a new module ``name`` (its imports are this tree's modules)."""
    module = types.ModuleType(name)
    exec(compile(baseline_source(rev, path), f"{rev}:{path}", "exec"), module.__dict__)
    return module
