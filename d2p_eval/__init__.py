"""d2p_eval: score depth maps on D2P scenes by the relative poses they help estimate.

This version holds the pose-error and mAA definitions; the estimators and the `run`
command are the evaluator work still to come."""

from .geometry import pose_error_deg, relative_pose, rotation_error_deg, translation_angle_deg
from .metrics import maa_steps, pose_auc

__all__ = ["maa_steps", "pose_auc", "pose_error_deg", "relative_pose", "rotation_error_deg",
           "translation_angle_deg"]
