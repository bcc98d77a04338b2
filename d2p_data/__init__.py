"""d2p-data: handheld video -> Depth2Pose benchmark scene."""

# pycolmap's wheel carries its own zlib and exports its symbols: if it is loaded before the
# system zlib, PNG encoding in OpenCV and Pillow later crashes (free(): invalid pointer).
# Loading the system zlib first makes every later library bind to it.
import zlib  # noqa: F401

__version__ = "0.1.0"
