"""Built-in category presets: the D2P protocol's choices per kind of scene.

A category maps stage names to option overrides; scene_manifest.yaml may add categories or
change these, and a scene may override any option on top of its category.
"""

from __future__ import annotations

from typing import Any

CATEGORY_DEFAULTS: dict[str, dict[str, dict[str, Any]]] = {
    # D2P-Statues: SIFT with brute-force matching of every pair.
    "statues": {"sfm": {"feature_backend": "sift", "matching": "exhaustive"}},
    # D2P-Vegetation: ALIKED keypoints + LightGlue matching (SIFT fails on foliage). LightGlue
    # costs ~1 s a pair on a CPU, so videos longer than 30 frames match each frame with its 10
    # successors instead of every pair. Learned keypoints are less precise than SIFT's (median
    # reprojection error ~0.9 px on sfm/lund against ~0.3 px), so the gate drops observations
    # above 2 px rather than COLMAP's 4 px before it judges the 1 px mean (docs/stages.md).
    "vegetation": {"sfm": {"feature_backend": "aliked_lightglue", "matching": "auto", "exhaustive_max_images": 30,
                           "sequential_overlap": 10},
                   "gate": {"max_observation_error": 2.0}},
}
