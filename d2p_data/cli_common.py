"""What both command lines share: global flags anywhere on the line, and --json output."""

from __future__ import annotations

import json
import math
import sys
from typing import Any

# Flags of the top-level callback that users also type after the subcommand
# (`d2p-data ingest video.mp4 -v`); click only reads them before it.
GLOBAL_FLAGS = ("-v", "-vv", "-vvv", "--verbose", "-q", "--quiet")


def hoist_global_flags(argv: list[str]) -> list[str]:
    """Move the global flags found after the subcommand to the front (up to a `--`)."""
    cut = argv.index("--") if "--" in argv else len(argv)
    flags = [a for a in argv[:cut] if a in GLOBAL_FLAGS]
    rest = [a for a in argv[:cut] if a not in GLOBAL_FLAGS]
    return flags + rest + argv[cut:]


def run(app) -> None:
    app(args=hoist_global_flags(sys.argv[1:]))


def _plain(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item"):  # numpy scalars
        return _plain(value.item())
    if hasattr(value, "__fspath__"):
        return str(value)
    return value


def json_text(document: Any) -> str:
    """One JSON document (NaN as null, paths as strings), for stdout; logs stay on stderr."""
    return json.dumps(_plain(document), indent=2, sort_keys=False)
