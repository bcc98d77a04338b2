"""d2p-data: handheld video -> Depth2Pose benchmark scene."""

__version__ = "0.1.0"
