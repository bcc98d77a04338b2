"""What a stage is: a name, a version, an options type, outputs, and run(scene, opts)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ..scene import SceneDir


@dataclass
class StageResult:
    """Expected outcomes are values: 'done', or 'rejected' with a reason (the scene fails a rule)."""

    status: Literal["done", "rejected"]
    stats: dict[str, Any] = field(default_factory=dict)
    reason: str | None = None
    # The scene.json sections this stage owns (Stage.record_sections), as they are now: the
    # runner keeps them with the stage's state and composes scene.json (d2p_data/scene_record.py).
    record: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Stage:
    name: str
    version: int
    options_type: type
    run: Callable[[SceneDir, Any], StageResult]
    outputs: Callable[[SceneDir], list[Path]]
    summary: str
    # What else the result depends on besides options and upstream outputs (e.g. the sha256 of
    # the model files a backend loads); mixed into the options hash so a new model reruns.
    fingerprint: Callable[[Any], dict[str, Any]] | None = None
    # Raises MissingDependencyError when a model file these options load is absent: the runner
    # calls it for every stage it may run before the first one starts, so a vegetation scene
    # without its models fails in seconds, not after frames and sfm.
    check_models: Callable[[Any], None] | None = None
    # The scene.json sections this stage's results own (StageResult.record); no other writes them.
    record_sections: tuple[str, ...] = ()
    # The outputs later stages read, when not all of them (sfm's COLMAP database is its own
    # workspace): a forced rerun that writes these again byte for byte leaves later stages standing.
    results: Callable[[SceneDir], list[Path]] | None = None

    def result_paths(self, scene: SceneDir) -> list[Path]:
        return self.results(scene) if self.results else self.outputs(scene)
