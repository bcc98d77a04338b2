"""One style for the code base: `ruff check` and `ruff format --check` pass (pyproject.toml's
[tool.ruff]; ruff is pinned in the test extra, as a newer one formats differently)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from support import REPO


@pytest.mark.parametrize("command", [["check", "--output-format", "concise"], ["format", "--check"]])
def test_ruff_passes(command):
    done = subprocess.run([sys.executable, "-m", "ruff", *command, "."], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, (done.stdout + done.stderr)[-4000:]
