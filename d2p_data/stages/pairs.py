"""pairs: image pairs with at least 10% visual overlap, sampled as the D2P reference does.

Reads: sparse_dir. Writes: pairs_path (and pairs_json_path with each pair's overlap).

The rule and the sampling are the protocol's (d2p_data/protocol.py, from the reference
code); this stage applies them to the published model with the scene's options, which may be
stricter than the protocol but not looser.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import protocol
from ..io import colmap, pair_lists
from ..io.fsutil import atomic_write_json
from ..log import get_logger, progress
from ..options import check_bounds
from ..scene import SceneDir
from .base import StageResult

log = get_logger(__name__)
VERSION = 2


@dataclass(frozen=True, kw_only=True)
class PairsOptions:
    max_pairs: int = protocol.MAX_PAIRS
    """Most pairs per scene (the D2P benchmark uses 250); 0 keeps every valid pair."""
    min_overlap: float = protocol.MIN_OVERLAP
    """Least visual overlap: bounding-box area of co-visible points over image area, the smaller of the two images (at least the protocol's 0.1)."""
    min_covisible: int = protocol.MIN_COVISIBLE
    """Least number of 3D points seen in both images (at least the protocol's 20)."""
    seed: int = protocol.PAIR_SEED
    """Seed of the weighted sampling (the reference's default)."""

    def __post_init__(self) -> None:
        check_bounds(self, {"seed": (0, 2**32 - 1), "max_pairs": (0, 1 << 24)})  # numpy's RandomState seeds
        if self.max_pairs < 0:
            raise ValueError("max_pairs must be >= 0")
        protocol.check_pair_rule(self.min_overlap, self.min_covisible)

    def select(self, obs: protocol.Observations, on_track_length=None) -> protocol.Selection:
        return protocol.select_pairs(obs, max_pairs=self.max_pairs, min_overlap=self.min_overlap,
                                     min_covisible=self.min_covisible, seed=self.seed,
                                     on_track_length=on_track_length)


def outputs(scene: SceneDir) -> list[Path]:
    return [scene.pairs_path, scene.pairs_json_path]


def run(scene: SceneDir, opts: PairsOptions) -> StageResult:
    recon = colmap.read_model(scene.sparse_dir)
    obs = colmap.observations(recon)
    sel = opts.select(obs, lambda lengths: progress(lengths, desc="pairs", unit="track length"))
    records = [{"image1": obs.names[a], "image2": obs.names[b], "covisible": int(c), "overlap": round(float(o), 6)}
               for a, b, c, o in zip(sel.image1, sel.image2, sel.covisible, sel.overlap)]
    pair_lists.write_pairs(scene.pairs_path, [(r["image1"], r["image2"]) for r in records])
    atomic_write_json(scene.pairs_json_path, {"options": {"max_pairs": opts.max_pairs,
                      "min_overlap": opts.min_overlap, "min_covisible": opts.min_covisible, "seed": opts.seed},
                      "valid_pairs": sel.num_valid, "pairs": records})
    stats = {"images": len(obs.names), "valid_pairs": sel.num_valid, "pairs": len(records),
             "median_overlap": round(float(np.median(sel.overlap)), 4) if len(records) else 0.0}
    log.info("pairs: %d valid pairs, kept %d", stats["valid_pairs"], stats["pairs"])
    if not records:
        return StageResult("rejected", stats, f"no image pair has {opts.min_overlap:.0%} overlap and "
                           f"{opts.min_covisible} co-visible points")
    return StageResult("done", stats)
