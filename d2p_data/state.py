"""Per-scene stage state (state.json): status, version, option and input hashes, stats."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

from .errors import InputError
from .io.fsutil import atomic_write_json
from .scene import SceneDir, read_json_file

SCHEMA = 1


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


@dataclass
class SceneState:
    scene: SceneDir
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)

    @classmethod
    def load(cls, scene: SceneDir) -> SceneState:
        path = scene.state_path
        if not path.is_file():
            return cls(scene)
        hint = "delete it to rerun every stage"
        data = read_json_file(path, "state file", hint=hint)
        if not isinstance(data, dict):
            raise InputError("state file is not a mapping", path=path, hint=hint)
        if data.get("schema") != SCHEMA:
            raise InputError(f"unsupported state schema {data.get('schema')!r}", path=path, hint=hint)
        stages = data.get("stages", {})
        if not isinstance(stages, dict) or not all(
            isinstance(k, str) and isinstance(v, dict) for k, v in stages.items()
        ):
            raise InputError("state file's stages are not a mapping of stage records", path=path, hint=hint)
        return cls(scene, dict(stages))

    def save(self) -> None:
        atomic_write_json(self.scene.state_path, {"schema": SCHEMA, "stages": self.stages})

    def get(self, stage: str) -> dict[str, Any] | None:
        return self.stages.get(stage)

    def set(self, stage: str, entry: dict[str, Any]) -> None:
        self.stages[stage] = entry
        self.save()

    def drop(self, names: list[str]) -> None:
        changed = False
        for name in names:
            changed |= self.stages.pop(name, None) is not None
        if changed:
            self.save()


@dataclass(frozen=True)
class StageCost:
    """What a stage's last run took: wall seconds, and the process's peak memory while it ran, where measured."""

    seconds: float
    peak_rss_mb: float | None


def stage_costs(state: SceneState) -> dict[str, StageCost]:
    """The recorded cost of each stage that ran to an end (done or rejected), in stage order;
    stages skipped as unchanged keep the cost of the run that made their outputs."""
    costs = {}
    for name, entry in state.stages.items():
        seconds = entry.get("seconds")
        if entry.get("status") in ("done", "rejected") and isinstance(seconds, (int, float)):
            peak = entry.get("peak_rss_mb")
            costs[name] = StageCost(float(seconds), float(peak) if isinstance(peak, (int, float)) else None)
    return costs
