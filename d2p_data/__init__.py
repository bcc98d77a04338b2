"""d2p-data: handheld video -> Depth2Pose benchmark scene.

The Python API (docs/api.md): `ingest_source`, `open_scene`, `run_stages`, `validate_path`,
`build_dataset` (d2p_data/api.py), and `protocol`, the D2P rules every scene meets. The names load
on first use, so `import d2p_data` stays cheap.
"""

# pycolmap's wheel carries its own zlib and exports its symbols: if it is loaded before the
# system zlib, PNG encoding in OpenCV and Pillow later crashes (free(): invalid pointer).
# Loading the system zlib first makes every later library bind to it.
import zlib  # noqa: F401

from ._version import __version__  # noqa: E402
__all__ = ["build_dataset", "ingest_source", "open_scene", "protocol", "run_stages", "validate_path"]


def __getattr__(name: str):
    if name == "protocol":
        from . import protocol

        return protocol
    if name in __all__:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'd2p_data' has no attribute {name!r}")
