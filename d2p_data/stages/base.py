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
