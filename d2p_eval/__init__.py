"""d2p_eval: score depth maps on D2P scenes by the relative poses they help estimate.

Reads scenes in the D2P layout (undistorted images, PINHOLE model, pairs), gets
correspondences, reads depth at the keypoints, estimates the relative pose with the
depth-aware RePoseD estimators (d2p_eval.solvers, d2p_eval.estimators) and the 5-point
baseline, and reports mAA@10 (d2p_eval.metrics) in tables and plots (d2p_eval.report).
Entry point: `d2p-eval run`; guide: docs/eval.md.

The Python API (docs/api.md): `load_scene` (a scene's cameras, reference poses and pairs, for
any scene in the D2P layout), `find_scene_dirs`, `evaluate` with `RunOptions` and
`DepthMethod` (what `d2p-eval run` does), `evaluate_depth_function` (a depth model as a
callable, scored without writing its maps yourself), the metrics (`pose_auc`, `maa_steps`) and the pose
errors."""

from .geometry import pose_error_deg, pose_errors_deg, relative_pose, rotation_error_deg, translation_angle_deg
from .metrics import maa_steps, pose_auc

__all__ = [
    "DepthMethod",
    "EvalScene",
    "RunOptions",
    "evaluate",
    "evaluate_depth_function",
    "find_scene_dirs",
    "load_scene",
    "maa_steps",
    "pose_auc",
    "pose_error_deg",
    "pose_errors_deg",
    "relative_pose",
    "rotation_error_deg",
    "translation_angle_deg",
]

_LAZY = {
    "DepthMethod": ("depth", "DepthMethod"),
    "EvalScene": ("dataset", "EvalScene"),
    "find_scene_dirs": ("dataset", "find_scene_dirs"),
    "load_scene": ("dataset", "load_scene"),
    "RunOptions": ("evaluate", "RunOptions"),
    "evaluate": ("evaluate", "run"),
    "evaluate_depth_function": ("evaluate", "evaluate_depth_function"),
}


def __getattr__(name: str):
    """The scene and run API, loaded on first use (it imports pycolmap)."""
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(f"{__name__}.{module}"), attr)
    raise AttributeError(f"module 'd2p_eval' has no attribute {name!r}")
