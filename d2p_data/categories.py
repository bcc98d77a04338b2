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
    # costs ~0.7 s a pair at 2048 keypoints on a CPU, so each frame is matched with its 3
    # successors and the 3 other frames it shares most mutual nearest neighbours with (loop
    # closure), about 6 pairs a frame instead of every pair (d2p_data/match_pairs.py). Learned
    # keypoints are less precise than SIFT's (median reprojection error ~0.9 px on sfm/lund
    # against ~0.3 px), so the gate drops observations above 2 px rather than COLMAP's 4 px
    # before it judges the 1 px mean (docs/stages.md).
    "vegetation": {"sfm": {"feature_backend": "aliked_lightglue", "matching": "retrieval"},
                   "gate": {"max_observation_error": 2.0}},
}
