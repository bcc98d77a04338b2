"""mAA of pose errors, under the two names the field uses for two different numbers.

* `pose_auc` — the continuous area under the recall-vs-error curve up to a threshold,
  what the D2P paper reports as mAA@10 (the reference code's `pose_mAA_10`).
* `maa_steps` — the Image Matching Challenge style mean of the accuracies at thresholds
  1, 2, ..., max_deg (the reference computes it too but does not report it).

They differ by several points on the same errors: never compare one with the other.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def pose_auc(errors: Sequence[float], threshold: float = 10.0) -> float:
    """Continuous AUC in percent: sorted errors, recall k/n, (0, 0) prepended, the curve cut at
    the threshold (last recall carried to it), trapezoid integral divided by the threshold."""
    e = np.sort(np.nan_to_num(np.asarray(errors, dtype=np.float64), nan=180.0))
    if e.size == 0:
        return 0.0
    recall = np.arange(1, e.size + 1) / e.size
    e = np.r_[0.0, e]
    recall = np.r_[0.0, recall]
    last = int(np.searchsorted(e, threshold, side="right"))
    x = np.r_[e[:last], threshold]
    y = np.r_[recall[:last], recall[last - 1]]
    return float(np.trapezoid(y, x) / threshold * 100.0)


def maa_steps(errors: Sequence[float], max_deg: int = 10) -> float:
    """IMC-style mAA in percent: mean over T = 1..max_deg of the fraction of errors below T."""
    e = np.nan_to_num(np.asarray(errors, dtype=np.float64), nan=180.0)
    if e.size == 0:
        return 0.0
    thresholds = np.arange(1, max_deg + 1, dtype=np.float64)
    return float(np.mean([(e < t).mean() for t in thresholds]) * 100.0)
