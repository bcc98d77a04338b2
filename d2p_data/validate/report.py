"""What validate returns: one report per scene, tarball or folder, one check per rule."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class Check:
    name: str
    passed: bool
    detail: str


@dataclass
class SceneReport:
    path: str
    kind: str  # the form: tarball | scene folder | unpacked package | unknown folder (scene.folder_form)
    checks: list[Check] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return bool(self.checks) and all(c.passed for c in self.checks)

    def add(self, name: str, passed: bool, detail: str) -> None:
        self.checks.append(Check(name, bool(passed), detail))

    def as_dict(self) -> dict:
        return {"path": self.path, "kind": self.kind, "passed": self.passed, "checks": [asdict(c) for c in self.checks]}
