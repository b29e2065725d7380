"""The type checker is part of the test run: mypy, configured in pyproject.toml ``[tool.mypy]``, finds no
error in the checked packages (``nusc_flowgt`` strict, ``cli`` strict; ``flowdet`` is not checked yet).

mypy keeps its cache in ``.mypy_cache/`` at the repository root (git-ignored), so a run after a small
change re-checks only the changed modules and what depends on them.
"""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The packages mypy checks (folders of the checkout; ``cli`` installs as ``nusc_flowgt_cli``).
CHECKED = ("nusc_flowgt", "cli")


def test_mypy_finds_no_errors() -> None:
    api = pytest.importorskip("mypy.api", reason="mypy is in the test extra: pip install -e .[test]")
    args = ["--config-file", str(ROOT / "pyproject.toml"), "--cache-dir", str(ROOT / ".mypy_cache"),
            "--no-color-output", *(str(ROOT / p) for p in CHECKED)]
    stdout, stderr, status = api.run(args)
    report = (stdout + stderr).strip()
    assert status == 0, f"mypy found type errors (exit status {status}):\n{report}"
