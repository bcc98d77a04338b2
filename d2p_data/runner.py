"""Run stages in order, skip the unchanged ones, invalidate what lies downstream of a change.

A stage is skipped when its last status is done/rejected, its options hash and inputs hash
are unchanged and its outputs are the ones it recorded (files by size and, up to
FULL_HASH_BYTES, sha256; folders by their files' names, sizes and modification times): a
flipped byte in a package or a deleted frame reruns the stage. One run owns a scene at a
time (an OS lock on scene.lock_path). The inputs hash of a stage chains the hashes of the
stage before it (and, for the first stage, the sha256 of the source), so a change anywhere
upstream reruns everything after it.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass
from typing import Any

from . import resources, scene_record
from .errors import D2PError, InputError, MissingDependencyError
from .io.fsutil import exclusive_lock, is_disk_full, no_space_error, remove_stale_temps
from .io.hashing import sha256_file, sha256_json
from .log import PACKAGE_LOGGER, FileLogHandler, get_logger
from .options import options_to_dict, result_options
from .scene import SceneDir
from .stages import STAGE_NAMES, STAGES, Stage, stage_by_name
from .stages.base import StageResult
from .state import SceneState, now_iso
from .weights.cache import all_missing

log = get_logger(__name__)


@dataclass
class StageOutcome:
    stage: str
    status: str  # done | rejected | skipped (unchanged, with the earlier status in `previous`)
    stats: dict[str, Any]
    reason: str | None = None
    previous: str | None = None
    seconds: float = 0.0


def options_hash(stage: Stage, opts: Any) -> str:
    doc = {"stage": stage.name, "version": stage.version, "options": result_options(opts)}
    extra = stage.fingerprint(opts) if stage.fingerprint else None
    if extra:
        doc["fingerprint"] = extra
    return sha256_json(doc)


def _chain_hash(entry: dict[str, Any]) -> str:
    return sha256_json({"options": entry["options_hash"], "inputs": entry["inputs_hash"]})


def _source_hash(scene: SceneDir) -> str:
    meta = scene.read_meta()
    return sha256_json({"source": meta["source"].get("sha256")})


FULL_HASH_BYTES = 512 << 20


def outputs_fingerprint(scene: SceneDir, paths: list) -> dict[str, Any]:
    """What a stage's outputs are now, to compare with what it recorded when it finished."""
    out: dict[str, Any] = {}
    for path in paths:
        key = path.relative_to(scene.root).as_posix() if path.is_relative_to(scene.root) else str(path)
        if path.is_file():
            size = path.stat().st_size
            out[key] = {"bytes": size, "sha256": sha256_file(path) if size <= FULL_HASH_BYTES else None}
        elif path.is_dir():
            files = sorted(p for p in path.rglob("*") if p.is_file())
            out[key] = sha256_json(
                [[p.relative_to(path).as_posix(), p.stat().st_size, p.stat().st_mtime_ns] for p in files]
            )
        else:
            out[key] = None
    return out


def outputs_content(scene: SceneDir, paths: list) -> str:
    """sha256 of what a stage's outputs hold (every file's name and bytes, no times): whether a
    forced rerun wrote what was there before. Read only on a forced rerun of an unchanged stage."""
    doc = []
    for path in paths:
        files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path] if path.is_file() else []
        doc.append(
            [
                str(path.relative_to(scene.root)) if path.is_relative_to(scene.root) else str(path),
                [[p.relative_to(path).as_posix() if p != path else "", sha256_file(p)] for p in files],
            ]
        )
    return sha256_json(doc)


def run_stages(
    scene: SceneDir,
    options: dict[str, Any],
    *,
    select: list[str] | None = None,
    force: bool = False,
    from_stage: str | None = None,
) -> list[StageOutcome]:
    """Run the selected stages (default: all available) in pipeline order.

    Args:
        options: stage name -> frozen options instance, for every selected stage.
        select: subset of stage names; earlier stages must already be done.
        force: rerun every selected stage even when unchanged.
        from_stage: rerun this stage and everything after it.
    """
    names = list(STAGE_NAMES)
    selected = select or names
    for name in selected + ([from_stage] if from_stage else []):
        stage_by_name(name)  # raises InputError on an unknown name
    if from_stage and from_stage not in selected:
        raise InputError(f"--from {from_stage} is not among the stages being run: {', '.join(selected)}")
    with exclusive_lock(scene.lock_path, f"scene {scene.name}"):
        return _run_locked(scene, options, names, selected, force, from_stage)


def _run_locked(
    scene: SceneDir, options: dict[str, Any], names: list[str], selected: list[str], force: bool, from_stage: str | None
) -> list[StageOutcome]:
    first = names.index(selected[0])
    state = SceneState.load(scene)
    scene_record.write(scene, state)  # what state.json says, should a run have stopped between the two
    remove_stale_temps(scene.root)
    for stage in STAGES:
        for out in stage.outputs(scene):
            remove_stale_temps(out.parent)

    if first == 0:
        inputs_hash = _source_hash(scene)
    else:
        upstream = STAGES[first - 1]
        entry = state.get(upstream.name)
        if not entry or entry.get("status") != "done":
            raise InputError(
                f"stage '{upstream.name}' has not completed for this scene",
                path=scene.root,
                hint=f"run 'd2p-data {upstream.name} {scene.root}' (or 'ingest') first",
            )
        inputs_hash = _chain_hash(entry)

    # the selected stages from the first one on, up to the first that is not selected
    stages = list(itertools.takewhile(lambda s: s.name in selected, STAGES[first:]))
    # once per stage: a fingerprint may hash model files
    hashes = {stage.name: options_hash(stage, options[stage.name]) for stage in stages}
    _check_models(state, options, stages, hashes, force or bool(from_stage))
    outcomes: list[StageOutcome] = []
    forcing = force
    for stage in stages:
        if stage.name == from_stage:
            forcing = True
        opts = options[stage.name]
        ohash = hashes[stage.name]
        entry = state.get(stage.name)
        unchanged = (
            entry is not None
            and entry.get("status") in ("done", "rejected")
            and entry.get("options_hash") == ohash
            and entry.get("inputs_hash") == inputs_hash
            and all(p.exists() for p in stage.outputs(scene))
            and entry.get("outputs") == outputs_fingerprint(scene, stage.outputs(scene))
        )
        if (
            entry is not None
            and not unchanged
            and entry.get("options_hash") == ohash
            and entry.get("inputs_hash") == inputs_hash
            and entry.get("status") in ("done", "rejected")
        ):
            log.info("%s: its outputs changed since it ran; running it again", stage.name)
        if unchanged and not forcing:
            log.info("%s: unchanged, skipped (%s)", stage.name, entry["status"])
            outcomes.append(
                StageOutcome(stage.name, "skipped", entry.get("stats", {}), entry.get("reason"), entry["status"])
            )
        else:
            # Whatever ran downstream was computed from the old output of this stage; a forced
            # rerun that writes the same bytes again leaves it standing (downstream kept).
            later = names[names.index(stage.name) + 1 :]
            kept = {n: state.get(n) for n in later if state.get(n)} if unchanged else {}
            before = outputs_content(scene, stage.result_paths(scene)) if kept else None
            _forget(scene, state, [stage.name, *later])
            result, seconds = _run_one(scene, state, stage, opts, ohash, inputs_hash)
            if before is not None and outputs_content(scene, stage.result_paths(scene)) == before:
                _keep_standing(scene, state, stage.name, kept)
            entry = state.get(stage.name) or {}
            outcomes.append(StageOutcome(stage.name, result.status, result.stats, result.reason, seconds=seconds))
            forcing = True  # everything after a rerun stage reruns too
        if entry.get("status") != "done":
            break
        inputs_hash = _chain_hash(entry)
    return outcomes


def _check_models(
    state: SceneState, options: dict[str, Any], stages: list[Stage], hashes: dict[str, str], rerun_all: bool
) -> None:
    """Every model the stages about to run will load is present, before the first one starts.
    A stage already done with these options is not asked (a finished scene reruns nothing)."""
    missing: list[MissingDependencyError] = []
    for stage in stages:
        entry = state.get(stage.name) or {}
        settled = entry.get("status") in ("done", "rejected") and entry.get("options_hash") == hashes[stage.name]
        if stage.check_models is None or (settled and not rerun_all):
            continue
        try:
            stage.check_models(options[stage.name])
        except MissingDependencyError as exc:
            missing.append(exc)
    if missing:
        raise all_missing(missing)


def _run_one(
    scene: SceneDir, state: SceneState, stage: Stage, opts: Any, ohash: str, inputs_hash: str
) -> tuple[StageResult, float]:
    scene.logs_dir.mkdir(parents=True, exist_ok=True)
    handler = FileLogHandler(scene.stage_log_path(stage.name))
    handler.setLevel(logging.DEBUG)
    pkg_logger = logging.getLogger(PACKAGE_LOGGER)
    pkg_logger.addHandler(handler)
    if pkg_logger.level == logging.NOTSET or pkg_logger.level > logging.DEBUG:
        pkg_logger.setLevel(logging.DEBUG)
    base = {
        "version": stage.version,
        "options_hash": ohash,
        "inputs_hash": inputs_hash,
        "options": options_to_dict(opts),
        "started": now_iso(),
    }
    state.set(stage.name, {**base, "status": "running"})
    log.debug("%s: running with %s", stage.name, options_to_dict(opts))
    measured = resources.reset_peak()
    start = time.perf_counter()
    try:
        result = stage.run(scene, opts)
        unowned = sorted(set(result.record) - set(stage.record_sections))
        if unowned:
            raise RuntimeError(f"stage {stage.name} returned scene.json sections it does not own: {unowned}")
    except BaseException as exc:
        error = no_space_error(exc, scene.root) if is_disk_full(exc) else exc
        reason = error.one_line() if isinstance(error, D2PError) else f"{type(exc).__name__}: {exc}"
        state.set(stage.name, {**base, "status": "failed", "reason": reason, "finished": now_iso()})
        log.debug("%s failed", stage.name, exc_info=True)
        if error is not exc:
            raise error from None
        raise
    finally:
        pkg_logger.removeHandler(handler)
        handler.close()
    seconds = time.perf_counter() - start
    peak = resources.peak_rss_mb() if measured else None
    state.set(
        stage.name,
        {
            **base,
            "status": result.status,
            "stats": result.stats,
            "reason": result.reason,
            "record": result.record,
            "finished": now_iso(),
            "seconds": round(seconds, 6),
            **({"peak_rss_mb": round(peak, 1)} if peak is not None else {}),
            "outputs": outputs_fingerprint(scene, stage.outputs(scene)),
        },
    )
    _refresh_rewritten_outputs(scene, state, stage)
    # a crash before this line leaves scene.json one stage behind state.json; the next run's
    # first write (run_stages) composes it again
    scene_record.write(scene, state)
    return result, seconds


def _refresh_rewritten_outputs(scene: SceneDir, state: SceneState, stage: Stage) -> None:
    """A stage may rewrite an earlier stage's output on purpose (anonymise masks the images
    undistort wrote): what is there now is what the earlier stage's entry must expect."""
    written = set(stage.outputs(scene))
    for earlier in STAGES[: STAGE_NAMES.index(stage.name)]:
        entry = state.get(earlier.name)
        shared = [p for p in earlier.outputs(scene) if p in written]
        if entry and shared and "outputs" in entry:
            entry["outputs"] = {**entry["outputs"], **outputs_fingerprint(scene, shared)}
            state.set(earlier.name, entry)


def _keep_standing(scene: SceneDir, state: SceneState, rerun: str, kept: dict[str, dict]) -> None:
    """A forced rerun wrote what was there: the later stages' entries hold again, in order, as
    long as their own outputs are still the ones they recorded (an output they share with the
    rerun stage, anonymise's masked images, was just found to hold the same bytes)."""
    rewritten = set(stage_by_name(rerun).outputs(scene))
    for stage in STAGES[STAGE_NAMES.index(rerun) + 1 :]:
        entry = kept.get(stage.name)
        if entry is None or "outputs" not in entry:
            break
        shared = [p for p in stage.outputs(scene) if p in rewritten]
        entry = {**entry, "outputs": {**entry["outputs"], **outputs_fingerprint(scene, shared)}}
        if entry["outputs"] != outputs_fingerprint(scene, stage.outputs(scene)):
            break
        state.set(stage.name, entry)
    log.info("%s: rerun wrote the same outputs; what ran after it still holds", rerun)
    scene_record.write(scene, state)


def _forget(scene: SceneDir, state: SceneState, stages: list[str]) -> None:
    """These stages' results no longer hold (one of them reruns): their state entries go, and
    with them what scene.json records for them, so no view shows a stale one as done."""
    state.drop(stages)
    scene_record.write(scene, state)
