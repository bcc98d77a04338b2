"""The focal search: the last mapping attempt, for a camera whose focal length the images did
not give the mapper (issue 46).

Found on a rendered 16-view ring at f = 2.4 x the width (a phone's telephoto around an object):
the incremental mapper registered 5 of 16, also from focal starts of 1.2, 2.2 and 3.0 x the
width held through mapping, also given the true intrinsics; the global mapper registered 16 of
16 at 0.36 px with a model the images do not determine (its ring folded). Given the true
intrinsics, the global mapper built it: its pairs had been verified through the camera (an
essential matrix, COLMAP's CALIBRATED), where without a focal prior COLMAP verifies by a
fundamental matrix (UNCALIBRATED) and leaves the focal length to the mapper. So each candidate
focal length is a copy of the database with its pairs verified again through a camera of that
focal length, mapped by the global mapper with the intrinsics held; the candidate that registers
the most frames, then at the lowest reprojection error, is kept, and the attempt's model is
adjusted once more with the intrinsics free (stages/sfm/mapping.py) before the gate judges it
like any other attempt. On that ring the error over candidates held fell from 1.03 px at
0.9 x the long side and 0.74 px at 2 x to 0.44 px at 2.38 x (the truth: 2.4 x).

The candidates are a grid of the long side times 2^(k/2) (GRID_EXPONENTS: 0.5 x, an ultra-wide,
to 4 x, a 5x telephoto), then two halvings of the step around the best (REFINE_STEPS): eleven
global mappings of the held camera, each about as long as one global mapping of the scene.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ...io import colmap
from ...log import get_logger, progress_bar

log = get_logger(__name__)

GRID_EXPONENTS = tuple(range(-2, 5))  # focal = long side x 2^(k/2)
REFINE_STEPS = (2**0.25, 2**0.125)  # the grid's step halved twice around the best
MAX_CANDIDATES = len(GRID_EXPONENTS) + 2 * len(REFINE_STEPS)


@dataclass(frozen=True)
class Candidate:
    focal_px: float
    registered: int
    mean_reprojection_error: float | None

    def key(self) -> tuple:
        """Larger is better: registered frames, then the lower error."""
        error = self.mean_reprojection_error
        return (self.registered, -(error if error is not None else math.inf))

    def record(self) -> dict:
        error = self.mean_reprojection_error
        return {
            "focal_px": round(self.focal_px, 2),
            "registered": self.registered,
            "mean_reprojection_error": None if error is None else round(error, 4),
        }


def search(evaluate: Callable[[float], Candidate], long_side: int) -> tuple[Candidate, list[Candidate]]:
    """(the best candidate, every candidate in the order tried): the grid, then each refining
    step on both sides of the best so far; the first of the best on a tie."""
    tried: dict[float, Candidate] = {}

    def run(focal: float) -> None:
        focal = round(focal, 3)
        if focal not in tried:
            tried[focal] = evaluate(focal)

    def best() -> Candidate:
        out = None
        for candidate in tried.values():
            if out is None or candidate.key() > out.key():
                out = candidate
        return out

    for k in GRID_EXPONENTS:
        run(long_side * 2 ** (k / 2))
    for step in REFINE_STEPS:
        centre = best().focal_px
        run(centre / step)
        run(centre * step)
    return best(), list(tried.values())


def map_with_focal_search(
    database: Path, image_dir: Path, out: Path, *, camera_model: str, long_side: int, seed: int
) -> tuple[list, list[Candidate]]:
    """The models of the best candidate (largest first) and every candidate. Each candidate's
    database copy and maps live in `out`/search while it is mapped, and are removed after."""
    # the best candidate so far (search()'s rule: the first of the best) and its models: one
    # scene's models in memory, not eleven; at the end it is search()'s best
    kept: list = [None, []]
    scratch = out / "search"
    with progress_bar(desc="sfm focal search", total=MAX_CANDIDATES, unit="focal") as bar:

        def evaluate(focal: float) -> Candidate:
            scratch.mkdir()  # made here (the last candidate's was removed): only it is removed below
            try:
                copy = scratch / "database.db"
                colmap.calibrated_copy(database, copy, camera_model, focal)
                found = colmap.map_global(copy, image_dir, scratch / "models", seed=seed, refine_intrinsics=False)
            finally:
                shutil.rmtree(scratch, ignore_errors=True)
            ranked = sorted(found.values(), key=lambda r: r.num_reg_images(), reverse=True)
            best = ranked[0] if ranked else None
            candidate = Candidate(
                focal,
                best.num_reg_images() if best else 0,
                float(best.compute_mean_reprojection_error()) if best else None,
            )
            log.info(
                "sfm: focal search: %.0f px registers %d frames at %s px",
                focal,
                candidate.registered,
                "-" if candidate.mean_reprojection_error is None else f"{candidate.mean_reprojection_error:.3f}",
            )
            if kept[0] is None or candidate.key() > kept[0].key():
                kept[:] = [candidate, ranked]
            bar.update(1)
            return candidate

        _, tried = search(evaluate, long_side)
    return kept[1], tried
