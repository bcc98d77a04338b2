"""Per-scene stage state (state.json): status, version, option and input hashes, stats."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

from .errors import InputError
from .io.fsutil import atomic_write_json
from .scene import SceneDir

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
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise InputError(
                f"state file is corrupt ({exc})", path=path, hint="delete it to rerun every stage"
            ) from None
        if data.get("schema") != SCHEMA:
            raise InputError(f"unsupported state schema {data.get('schema')!r}", path=path)
        return cls(scene, dict(data.get("stages", {})))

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
