"""The pipeline's stages, in order. Each stage module exposes Options, VERSION, run, outputs."""

from __future__ import annotations

from ..errors import InputError
from . import anonymise, frames, gate, package, pairs, sfm, undistort
from .base import Stage, StageResult

STAGES: tuple[Stage, ...] = (
    Stage(
        "frames",
        frames.VERSION,
        frames.FramesOptions,
        frames.run,
        frames.outputs,
        "sample sharp frames at a fixed rate",
    ),
    Stage(
        "sfm",
        sfm.VERSION,
        sfm.SfmOptions,
        sfm.run,
        sfm.outputs,
        "COLMAP features, matching and mapping; keep the largest model",
        sfm.fingerprint,
        sfm.check_models,
        results=sfm.results,
    ),
    Stage(
        "gate",
        gate.VERSION,
        gate.GateOptions,
        gate.run,
        gate.outputs,
        "reprojection-error gate: remove bad images and re-adjust until < 1 px",
        record_sections=("gate",),
    ),
    Stage(
        "undistort",
        undistort.VERSION,
        undistort.UndistortOptions,
        undistort.run,
        undistort.outputs,
        "undistorted PINHOLE images and model",
        record_sections=("cameras",),
    ),
    Stage(
        "anonymise",
        anonymise.VERSION,
        anonymise.AnonymiseOptions,
        anonymise.run,
        anonymise.outputs,
        "mask people (faces and whole persons) in every published image, keep statues",
        check_models=anonymise.check_models,
        record_sections=("anonymisation",),
    ),
    Stage(
        "pairs",
        pairs.VERSION,
        pairs.PairsOptions,
        pairs.run,
        pairs.outputs,
        "image pairs with >= 10% visual overlap, sampled as the D2P reference does",
    ),
    Stage(
        "package",
        package.VERSION,
        package.PackageOptions,
        package.run,
        package.outputs,
        "deterministic tarball with a sha256 manifest, validated before it is kept",
    ),
)


def stage_by_name(name: str) -> Stage:
    for stage in STAGES:
        if stage.name == name:
            return stage
    raise InputError(f"unknown stage {name!r}", hint="stages: " + ", ".join(STAGE_NAMES))


STAGE_NAMES = tuple(stage.name for stage in STAGES)

__all__ = ["STAGES", "STAGE_NAMES", "Stage", "StageResult", "stage_by_name"]
