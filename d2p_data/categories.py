"""Built-in category presets: the D2P protocol's choices per kind of scene.

A category maps stage names to option overrides; scene_manifest.yaml may add categories or
change these, and a scene may override any option on top of its category.
"""

from __future__ import annotations

from typing import Any

CATEGORY_DEFAULTS: dict[str, dict[str, dict[str, Any]]] = {
    # D2P-Statues: SIFT with brute-force matching of every pair.
    "statues": {"sfm": {"feature_backend": "sift", "matching": "exhaustive"}},
    # D2P-Vegetation: ALIKED keypoints + LightGlue matching (SIFT fails on foliage).
    "vegetation": {"sfm": {"feature_backend": "aliked_lightglue", "matching": "exhaustive"}},
}
