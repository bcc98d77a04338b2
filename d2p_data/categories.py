"""Built-in category presets: the D2P protocol's choices per kind of scene.

A category maps stage names to option overrides; scene_manifest.yaml may add categories or
change these, and a scene may override any option on top of its category.
"""

from __future__ import annotations

from typing import Any

CATEGORY_DEFAULTS: dict[str, dict[str, dict[str, Any]]] = {
    # D2P-Statues: SIFT with COLMAP's brute-force matcher. Pairs: each frame with its next 10
    # and the 5 others that share the most mutual nearest neighbours (the loop check), a third
    # of every pair at 80 frames (1013 of 3160). Adopted because on every real scene of
    # ../shared/data, the orbit demo and the 80-frame statue of benchmarks/dataset.py it
    # registers the same frames as matching every pair, with relative rotations within
    # 0.005-0.037 deg median and 0.10 deg max of it (benchmarks/statue_matching.py; the rule:
    # 0.05 and 0.2 deg); scenes of up to 11 frames still match every pair. `matching:
    # exhaustive` is one option away (--set sfm.matching=exhaustive).
    "statues": {
        "sfm": {
            "feature_backend": "sift",
            "matching": "retrieval",
            "retrieval_neighbours": 10,
            "retrieval_candidates": 5,
        }
    },
    # D2P-Vegetation: ALIKED keypoints + LightGlue matching (SIFT fails on foliage). LightGlue
    # costs ~0.7 s a pair at 2048 keypoints on a CPU, so each frame is matched with its 3
    # successors and the 3 other frames it shares most mutual nearest neighbours with (loop
    # closure), about 6 pairs a frame instead of every pair (d2p_data/stages/sfm/pair_selection.py). Learned
    # keypoints are less precise than SIFT's (median reprojection error ~0.9 px on sfm/lund
    # against ~0.3 px), so the gate drops observations above 2 px rather than COLMAP's 4 px
    # before it judges the 1 px mean (docs/stages.md).
    "vegetation": {
        "sfm": {"feature_backend": "aliked_lightglue", "matching": "retrieval"},
        "gate": {"max_observation_error": 2.0},
    },
}
