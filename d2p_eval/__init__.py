"""d2p_eval: score depth maps on D2P scenes by the relative poses they help estimate.

Reads scenes in the D2P layout (undistorted images, PINHOLE model, pairs), gets
correspondences, reads depth at the keypoints, estimates the relative pose with the
depth-aware RePoseD estimators (d2p_eval.solvers, d2p_eval.estimators) and the 5-point
baseline, and reports mAA@10 (d2p_eval.metrics) in tables and plots (d2p_eval.report).
Entry point: `d2p-eval run`; guide: docs/eval.md."""

from .geometry import pose_error_deg, relative_pose, rotation_error_deg, translation_angle_deg
from .metrics import maa_steps, pose_auc

__all__ = ["maa_steps", "pose_auc", "pose_error_deg", "relative_pose", "rotation_error_deg",
           "translation_angle_deg"]
