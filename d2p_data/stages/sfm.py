"""sfm: frames -> COLMAP model (features, matching, mapping); the largest model is kept.

Reads: frames_dir, frames_index_path. Writes: colmap_dir (database_path, sfm_models_dir,
sfm_model_dir, sfm_summary_path, match_pairs_path).

One shared camera with a radial distortion model per scene (the D2P capture protocol: a
video has one fixed focal length); image folders shot with several cameras use
camera_mode per_image. A model that registers too few of the frames rejects the scene with
the reason for each missing frame, instead of passing off a few images as the scene.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..backends import features
from ..errors import InputError
from ..io import colmap
from ..io.fsutil import atomic_dir, atomic_write_json
from ..log import get_logger, progress_bar
from ..scene import SceneDir
from .base import StageResult

log = get_logger(__name__)
VERSION = 2


@dataclass(frozen=True, kw_only=True)
class SfmOptions:
    feature_backend: str = "sift"
    """Feature backend: sift (COLMAP SIFT + brute-force matching) or aliked_lightglue."""
    camera_model: Literal["SIMPLE_RADIAL", "RADIAL"] = "RADIAL"
    """COLMAP camera model with radial distortion."""
    camera_mode: Literal["single", "per_image"] = "single"
    """single: one shared camera per scene (videos); per_image: a camera per image (photo collections)."""
    max_image_size: int = 1600
    """Longest image side used for feature extraction."""
    max_num_features: int = 8192
    """Most SIFT keypoints per image."""
    aliked_model: Literal["aliked-n16rot", "aliked-n32"] = "aliked-n16rot"
    """aliked_lightglue: the ALIKED model (n16rot: rotation-robust, the one LightGlue was trained for; n32 is weaker with LightGlue)."""
    aliked_max_image_size: int = 1024
    """aliked_lightglue: longest image side given to ALIKED (the image is resized, keypoints scaled back)."""
    aliked_max_keypoints: int = 2048
    """aliked_lightglue: most keypoints per image (LightGlue's cost grows with its square)."""
    aliked_min_score: float = 0.2
    """aliked_lightglue: keypoint detection score threshold."""
    lightglue_min_score: float = 0.1
    """aliked_lightglue: a LightGlue match is kept when its score is above this."""
    lightglue_adaptive: bool = True
    """aliked_lightglue: LightGlue's early stopping and point pruning (2-3x faster on a CPU); false runs all layers."""
    onnx_device: Literal["cpu", "cuda"] = "cpu"
    """aliked_lightglue: onnxruntime device; cuda uses the CUDA provider when onnxruntime has it, else the CPU."""
    matching: Literal["auto", "exhaustive", "sequential"] = "auto"
    """exhaustive: every pair; sequential: neighbours in time; auto: exhaustive up to exhaustive_max_images."""
    exhaustive_max_images: int = 150
    """With matching auto, scenes with more frames than this use sequential matching."""
    sequential_overlap: int = 10
    """Sequential matching: each frame is matched with this many following frames."""
    loop_closure_stride: int = 0
    """Sequential matching: also match every frame with every k-th frame of the scene (0: off)."""
    mapper: Literal["incremental", "global"] = "incremental"
    """COLMAP incremental mapper, or the global mapper (GLOMAP)."""
    global_fallback: bool = True
    """When the incremental mapper registers too few frames, also run the global mapper and keep the larger model."""
    min_triangulation_angle: float = 3.0
    """Reject a model whose median triangulation angle (deg) is smaller: too little parallax for reliable poses."""
    max_homography_pairs: float = 0.9
    """Reject a scene in which more than this fraction of verified pairs is explained by a homography (a pan)."""
    min_registered_fraction: float = 0.8
    """Reject the scene when the largest model registers fewer than this fraction of the frames."""
    min_registered_images: int = 5
    """Reject the scene when the largest model registers fewer images than this."""
    num_threads: int = -1
    """Threads for feature extraction and matching (-1: all cores)."""
    mapper_threads: int = 1
    """Threads of the mapper. 1 makes the model the same run after run (COLMAP's multi-threaded bundle adjustment is not deterministic); -1 is faster on large scenes."""
    seed: int = 0
    """Random seed of COLMAP's RANSAC and mapper."""

    def __post_init__(self) -> None:
        if not 0 < self.min_registered_fraction <= 1:
            raise ValueError("min_registered_fraction must be in (0, 1]")
        if self.sequential_overlap < 1 or self.loop_closure_stride < 0 or self.max_image_size < 64:
            raise ValueError("sequential_overlap >= 1, loop_closure_stride >= 0, max_image_size >= 64")
        if self.aliked_max_image_size < 64 or self.aliked_max_keypoints < 2:
            raise ValueError("aliked_max_image_size >= 64 and aliked_max_keypoints >= 2")
        if not 0 <= self.aliked_min_score < 1 or not 0 <= self.lightglue_min_score < 1:
            raise ValueError("aliked_min_score and lightglue_min_score must be in [0, 1)")

    def learned(self) -> features.LearnedSettings:
        return features.LearnedSettings(
            extractor=self.aliked_model, max_image_size=self.aliked_max_image_size,
            max_keypoints=self.aliked_max_keypoints, min_score=self.aliked_min_score,
            matcher_min_score=self.lightglue_min_score, adaptive=self.lightglue_adaptive,
            device=self.onnx_device, threads=self.num_threads)


def fingerprint(opts: SfmOptions) -> dict:
    """The model files the backend would load (their sha256): a new model reruns the stage."""
    return features.get(opts.feature_backend).fingerprint(opts.learned())


def outputs(scene: SceneDir) -> list[Path]:
    return [scene.sfm_model_dir, scene.sfm_summary_path, scene.database_path]


def frame_names(scene: SceneDir) -> list[str]:
    if not scene.frames_index_path.is_file():
        raise InputError("no frames index", path=scene.frames_index_path, hint="run the frames stage first")
    index = json.loads(scene.frames_index_path.read_text(encoding="utf-8"))
    return [record["name"] for record in index["kept"]]


def sequential_pairs(names: list[str], overlap: int, loop_stride: int) -> list[tuple[str, str]]:
    """Pairs of frames close in time, plus (optionally) every frame with every k-th frame."""
    pairs: set[tuple[int, int]] = set()
    n = len(names)
    for i in range(n):
        for j in range(i + 1, min(n, i + overlap + 1)):
            pairs.add((i, j))
        if loop_stride:
            for j in range(0, n, loop_stride):
                if j != i:
                    pairs.add((min(i, j), max(i, j)))
    return [(names[i], names[j]) for i, j in sorted(pairs)]


def matching_mode(num_images: int, opts: SfmOptions) -> str:
    if opts.matching != "auto":
        return opts.matching
    return "exhaustive" if num_images <= opts.exhaustive_max_images else "sequential"


def run(scene: SceneDir, opts: SfmOptions) -> StageResult:
    backend = features.get(opts.feature_backend)
    names = frame_names(scene)
    mode = matching_mode(len(names), opts)
    with atomic_dir(scene.colmap_dir) as work, colmap.colmap_log(scene.stage_log_path("sfm")):
        database = work / scene.database_path.name
        job = features.FeatureJob(
            database=database, image_dir=scene.frames_dir, names=names, camera_model=opts.camera_model,
            single_camera=opts.camera_mode == "single", max_image_size=opts.max_image_size,
            max_num_features=opts.max_num_features, num_threads=opts.num_threads, learned=opts.learned(),
            matched_pairs_path=work / scene.matched_pairs_path.name,
            features_h5=work / scene.features_h5_path.name, matches_h5=work / scene.matches_h5_path.name)
        backend.check(job)
        log.info("sfm: %s features on %d frames", backend.name, len(names))
        feature_stats = backend.extract(job)
        pairs_path = None
        if mode == "sequential":
            pairs = sequential_pairs(names, opts.sequential_overlap, opts.loop_closure_stride)
            pairs_path = work / scene.match_pairs_path.name
            pairs_path.write_text("".join(f"{a} {b}\n" for a, b in pairs), encoding="utf-8")
            log.info("sfm: sequential matching of %d pairs", len(pairs))
        else:
            log.info("sfm: exhaustive matching of %d pairs", len(names) * (len(names) - 1) // 2)
        feature_stats.update(backend.match(job, pairs_path))
        models = _map(database, scene.frames_dir, work / scene.sfm_models_dir.name, len(names), opts.mapper, opts)
        summary = _summarise(database, models, names, mode, opts.mapper, opts)
        if summary["too_few_registered"] and opts.mapper == "incremental" and opts.global_fallback:
            log.info("sfm: incremental mapper registered %d/%d frames; trying the global mapper",
                     summary["registered"], summary["total"])
            fallback = _map(database, scene.frames_dir, work / scene.sfm_fallback_models_dir.name, len(names), "global", opts)
            if fallback and (not models or fallback[0].num_reg_images() > models[0].num_reg_images()):
                models = fallback
                summary = _summarise(database, models, names, mode, "global (fallback)", opts)
        summary["features"] = feature_stats
        atomic_write_json(work / scene.sfm_summary_path.name, summary)
        if summary["model_index"] is not None:
            colmap.write_model(models[summary["model_index"]], work / scene.sfm_model_dir.name)
        else:
            (work / scene.sfm_model_dir.name).mkdir()
    stats = {k: summary[k] for k in ("registered", "total", "num_models", "matching", "mapper",
                                     "mean_reprojection_error", "median_triangulation_angle_deg")}
    log.info("sfm: registered %d/%d frames in the largest of %d models", summary["registered"],
             summary["total"], summary["num_models"])
    if summary["rejected"]:
        return StageResult("rejected", stats, summary["rejected"])
    return StageResult("done", stats)


def _map(database: Path, image_dir: Path, out: Path, total: int, mapper: str, opts: SfmOptions) -> list:
    out.mkdir(parents=True, exist_ok=True)
    if mapper == "global":
        found = colmap.map_global(database, image_dir, out, num_threads=opts.mapper_threads, seed=opts.seed)
    else:
        with progress_bar(desc="sfm mapping", total=total, unit="image") as bar:
            found = colmap.map_incremental(database, image_dir, out, num_threads=opts.mapper_threads,
                                           seed=opts.seed, on_image=lambda: bar.update(1))
    return sorted(found.values(), key=lambda r: r.num_reg_images(), reverse=True)


def _summarise(database: Path, models: list, names: list[str], mode: str, mapper: str, opts: SfmOptions) -> dict:
    total = len(names)
    best = models[0] if models else None
    registered = {best.image(i).name for i in best.reg_image_ids()} if best else set()
    in_other = {}
    for k, model in enumerate(models[1:], start=1):
        for i in model.reg_image_ids():
            in_other.setdefault(model.image(i).name, k)
    reasons = {}
    for stat in colmap.database_image_stats(database):
        if stat.name in registered:
            continue
        if stat.name in in_other:
            reasons[stat.name] = f"registered only in smaller model {in_other[stat.name]}"
        elif stat.num_keypoints == 0:
            reasons[stat.name] = "no keypoints"
        elif stat.num_verified_pairs == 0:
            reasons[stat.name] = f"no geometrically verified pair ({stat.num_keypoints} keypoints)"
        else:
            reasons[stat.name] = (f"not registered by the mapper ({stat.num_verified_pairs} verified pairs, "
                                  f"best {stat.max_inliers} inliers)")
    count = len(registered)
    rejected = None
    too_few = False
    homography_fraction = colmap.homography_pair_fraction(database)
    angles = colmap.triangulation_angles(best) if best is not None else None
    median_angle = float(np.median(angles)) if angles is not None and angles.size else 0.0
    if best is None:
        rejected = (f"COLMAP reconstructed no model from {total} frames (no initial image pair with "
                    "enough parallax and inlier matches; a video that only pans or rotates in place "
                    "cannot be reconstructed)")
    else:
        needed = max(opts.min_registered_images, math.ceil(opts.min_registered_fraction * total - 1e-9))
        if count < needed:
            too_few = True
            rejected = (f"largest model registers only {count}/{total} frames, {needed} needed "
                        f"(min_registered_fraction {opts.min_registered_fraction:g}, "
                        f"min_registered_images {opts.min_registered_images})")
    if best is None:
        too_few = True
    if rejected is None and homography_fraction > opts.max_homography_pairs:
        rejected = (f"{homography_fraction:.0%} of the verified image pairs are explained by a homography: "
                    "the camera only pans or films a plane, so the poses have no parallax to rest on")
    if rejected is None and median_angle < opts.min_triangulation_angle:
        rejected = (f"median triangulation angle {median_angle:.2f} deg < {opts.min_triangulation_angle:g} deg: "
                    "too little parallax (move the camera around the object, do not only turn it)")
    return {
        "pycolmap": colmap.version(), "feature_backend": opts.feature_backend, "matching": mode,
        "mapper": mapper, "camera_mode": opts.camera_mode, "camera_model": opts.camera_model,
        "total": total, "registered": count, "num_models": len(models),
        "model_sizes": [m.num_reg_images() for m in models],
        "model_index": 0 if best is not None else None,
        "mean_reprojection_error": round(float(best.compute_mean_reprojection_error()), 4) if best else None,
        "median_triangulation_angle_deg": round(median_angle, 3),
        "homography_pair_fraction": round(homography_fraction, 4),
        "unregistered": reasons, "rejected": rejected, "too_few_registered": too_few,
    }
