"""scene.json, composed in one place: the scene's identity (what ingest recorded: name,
category, source, options, provenance) followed by what each finished stage recorded.

A stage never writes scene.json. It returns its stats and the sections it owns
(StageResult.record: the gate's `gate`, undistort's `cameras`, anonymise's `anonymisation`,
as the stage table declares); the runner keeps both in the stage's state.json entry, and
`write` composes scene.json from the identity and every finished entry, in pipeline order.
So a re-ingest, a rerun of one stage or a stage that is forgotten (an upstream change) can
neither drop a record nor leave a stale one: scene.json is always what state.json says.
"""

from __future__ import annotations

from typing import Any

from .scene import SceneDir
from .stages import STAGES
from .state import SceneState

FINISHED = ("done", "rejected")
STATS = "stats"


def stage_sections() -> dict[str, str]:
    """Each section a stage owns -> that stage (the stage table's record_sections)."""
    return {section: stage.name for stage in STAGES for section in stage.record_sections}


def identity(meta: dict[str, Any]) -> dict[str, Any]:
    """The part of a scene record no stage owns (ingest's)."""
    owned = stage_sections()
    return {k: v for k, v in meta.items() if k != STATS and k not in owned}


def stage_record(entry: dict[str, Any], stage, previous: dict[str, Any]) -> dict[str, Any]:
    """The sections a finished stage's entry gives scene.json. An entry written before stages
    returned their records (no `record` key) keeps what scene.json held for it."""
    if "record" in entry:
        return entry["record"] or {}
    return {k: previous[k] for k in stage.record_sections if k in previous}


def compose(identity_part: dict[str, Any], state: SceneState, previous: dict[str, Any] | None = None) -> dict[str, Any]:
    """scene.json for this identity and these stage entries (previous: the scene.json there now)."""
    previous = previous or {}
    meta = dict(identity_part)
    stats: dict[str, Any] = {}
    for stage in STAGES:
        entry = state.get(stage.name)
        if not entry or entry.get("status") not in FINISHED:
            continue
        stats[stage.name] = {
            "status": entry["status"],
            **(entry.get("stats") or {}),
            **({"reason": entry["reason"]} if entry.get("reason") else {}),
        }
        meta.update(stage_record(entry, stage, previous))
    if stats:
        meta[STATS] = stats
    return meta


def write(scene: SceneDir, state: SceneState, identity_part: dict[str, Any] | None = None) -> dict[str, Any]:
    """(Re)write scene.json from `identity_part` (default: the identity it holds now) and the
    state's finished entries; returns what was written. Leaves the file alone when it would not change."""
    previous = scene.read_meta() if scene.exists() else {}
    meta = compose(identity(previous) if identity_part is None else identity_part, state, previous)
    if meta != previous:
        scene.write_meta(meta)
    return meta
