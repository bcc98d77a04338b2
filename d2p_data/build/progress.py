"""A dataset build's progress as a user plans with it: a line per scene, an ETA per category."""

from __future__ import annotations

from pathlib import Path

from ..log import format_duration, get_logger, progress_bar
from ..manifest import SceneSpec
from ..scene import SceneDir
from ..state import SceneState, stage_costs
from .scene import SceneOutcome

log = get_logger("d2p_data.build")


def estimate_remaining(finished: list[tuple[str, float]], pending: list[str], parallel: int) -> float | None:
    """Seconds the pending scenes (given by category) may still take: each at the mean time of
    the finished scenes of its category, or of all finished scenes where its category has none
    yet, `parallel` scenes at a time. None before a scene has finished."""
    if not finished:
        return None
    overall = sum(s for _, s in finished) / len(finished)
    by_category: dict[str, list[float]] = {}
    for category, seconds in finished:
        by_category.setdefault(category, []).append(seconds)
    means = {c: sum(v) / len(v) for c, v in by_category.items()}
    return sum(means.get(c, overall) for c in pending) / max(1, min(parallel, len(pending) or 1))


class BuildProgress:
    """A dataset build's progress: a line per scene when it starts and ends (with its time per
    stage, from its state.json) and a bar over scenes whose ETA comes from the finished scenes'
    times, per category (a statue scene and a vegetation scene do not cost the same)."""

    def __init__(self, specs: list[SceneSpec], out: Path, *, parallel: int = 1, desc: str = "build"):
        self.pending = {(s.category, s.name) for s in specs}
        self.total, self.out, self.parallel, self.desc = len(specs), Path(out), parallel, desc
        self.finished_times: list[tuple[str, float]] = []
        self.started_count = 0
        self.bar = None

    def __enter__(self) -> BuildProgress:
        self.bar = progress_bar(desc=self.desc, total=self.total, unit="scene")
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()

    def started(self, spec: SceneSpec) -> None:
        self.started_count += 1  # scenes run side by side: counted as they start, not as others end
        log.info("build: %s/%s started (%d of %d)", spec.category, spec.name, self.started_count, self.total)

    def finished(self, outcome: SceneOutcome) -> None:
        self.pending.discard((outcome.category, outcome.scene))
        if outcome.status != "failed" or outcome.seconds > 0:
            self.finished_times.append((outcome.category, outcome.seconds))
        eta = estimate_remaining(self.finished_times, [c for c, _ in sorted(self.pending)], self.parallel)
        left = f"; about {format_duration(eta)} left" if eta is not None and self.pending else ""
        log.info(
            "build: %s/%s %s in %s (%s)%s",
            outcome.category,
            outcome.scene,
            outcome.status,
            format_duration(outcome.seconds),
            self._stage_line(outcome),
            left,
        )
        self.bar.update(1)
        if eta is not None:
            self.bar.set_postfix_str(f"ETA {format_duration(eta)}" if self.pending else "")

    def _stage_line(self, outcome: SceneOutcome) -> str:

        try:
            costs = stage_costs(SceneState.load(SceneDir.create(self.out, outcome.category, outcome.scene)))
        except Exception:  # noqa: BLE001 - a progress line never fails a build
            return outcome.detail
        return ", ".join(f"{stage} {format_duration(cost.seconds)}" for stage, cost in costs.items()) or outcome.detail
