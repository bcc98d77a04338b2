"""d2p-data: handheld video -> Depth2Pose benchmark scene.

The Python API (docs/api.md): `ingest_source`, `open_scene`, `run_stages`, `validate_path`,
`build_dataset`, `crosscheck_scene` (d2p_data/api.py), and `protocol`, the D2P rules every scene meets. The names load
on first use, so `import d2p_data` stays cheap.
"""

# pycolmap's wheel carries its own zlib and exports its symbols: if it is loaded before the
# system zlib, PNG encoding in OpenCV and Pillow later crashes (free(): invalid pointer).
# Loading the system zlib first makes every later library bind to it.
import zlib  # noqa: F401

from ._version import __version__ as __version__  # noqa: E402

__all__ = [
    "build_dataset",
    "crosscheck_scene",
    "ingest_source",
    "open_scene",
    "protocol",
    "run_stages",
    "validate_path",
]


def __getattr__(name: str):
    import importlib

    if name == "protocol":
        return importlib.import_module(f"{__name__}.protocol")
    if name in __all__:
        return getattr(importlib.import_module(f"{__name__}.api"), name)
    raise AttributeError(f"module 'd2p_data' has no attribute {name!r}")
