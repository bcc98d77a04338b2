"""Shared fixtures: real data location, generated videos, and the CLI runner."""

from __future__ import annotations

import os
import zlib  # noqa: F401  (before pycolmap; see d2p_data/__init__.py)
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    return Path(os.environ.get("D2P_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = shared_data_dir()
    if not (root / "SOURCES.md").is_file():
        pytest.skip(f"real test data not found at {root} (set D2P_SHARED_DATA to its folder)")
    return root


@pytest.fixture()
def cli():
    """Invoke d2p-data in-process; returns the typer Result."""
    from typer.testing import CliRunner

    from d2p_data.cli import app

    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(app, [str(a) for a in args], catch_exceptions=False, env={"COLUMNS": "400"})

    return invoke
