"""The d2p-data command line (entry point `d2p-data = d2p_data.cli:main`); docs/cli.md."""

from .main import app, main

__all__ = ["app", "main"]
