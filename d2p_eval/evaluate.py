"""`d2p-eval run`: every scene, pair, depth method and estimator; cached, resumable, parallel."""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from d2p_data._version import __version__
from d2p_data.errors import InputError
from d2p_data.io.hashing import sha256_text
from d2p_data.io.reference_layout import read_matches_h5
from d2p_data.pose_uncertainty import reference_sigma_deg
from d2p_data.protocol import redraw
from d2p_data.ray_executor import map_on_ray
from d2p_data.readable import plural

from . import depth as depthmod
from .dataset import EvalScene, find_scene_dirs, load_scene, relative_gt
from .depth_model import callable_depth_method
from .estimators import DEFAULT_ESTIMATORS, EstimatorSettings, PairInput, catalogue, make_estimator, normalised
from .geometry import pose_errors_deg
from .matches import check_matcher, compute_matches, find_matches_file
from .output_dir import claim_output_dir
from .report import scene_metrics, write_reports

log = logging.getLogger(__name__)
CACHE_VERSION = 2  # 2: each record keyed by the content of its pair's inputs


@dataclass(frozen=True)
class RunOptions:
    estimators: tuple[str, ...] = DEFAULT_ESTIMATORS
    settings: EstimatorSettings = field(default_factory=EstimatorSettings)
    matcher: str = "sift"
    matches: Path | None = None
    jobs: int = 1
    max_pairs: int = 0  # a longer list is drawn down to this as the reference does (0: the whole list)
    first: int = 0  # then only the first N pairs of the list (the reference's --first; 0: all)
    executor: str = "local"  # local: this process (jobs > 1: a process pool); ray: chunks of pairs as Ray tasks
    max_gt_sigma: float = 0.0  # score only pairs whose reference sigmas are both at most this (deg; 0: all)
    skip_incomplete: bool = False  # a scene missing an input is left out with a warning instead of stopping the run

    def cache_key(self) -> str:
        """What every result depends on besides its pair's inputs: settings and code version."""

        text = json.dumps(
            {
                "v": CACHE_VERSION,
                "version": __version__,
                "settings": asdict(self.settings),
                "matcher": "file" if self.matches else self.matcher,
            },
            sort_keys=True,
        )
        return sha256_text(text)[:16]


def input_key(base: str, pair: PairInput) -> str:
    """A result's cache key: the run's settings (base) and the content of everything the pair's
    estimate is computed from: the matches, the depths at them, the intrinsics, the image
    sizes and the reference pose. Other depth maps, edited maps, other matches or another model
    give another key, whatever the folders are called."""
    h = hashlib.sha256(base.encode())
    for array in (pair.kp1, pair.kp2, pair.d1, pair.d2, pair.K1, pair.K2, pair.R_gt, pair.t_gt):
        h.update(b"-" if array is None else np.ascontiguousarray(array, np.float64).tobytes())
    h.update(json.dumps([list(pair.size1), list(pair.size2)]).encode())
    return h.hexdigest()[:24]


@dataclass
class PairTask:
    scene: str
    category: str
    method: str
    image1: str
    image2: str
    pair: PairInput
    estimators: tuple[str, ...]
    focal_gt: float
    key: str = ""  # input_key of the pair
    invalid_depth: float = 0.0  # share of the matches dropped for a depth that is NaN, infinite or <= 0


def run_pair_task(task: PairTask, settings: EstimatorSettings) -> list[dict]:
    """Every estimator on one pair -> one record each (an estimator that raises scores 180 deg)."""
    records = []
    for name in task.estimators:
        record = {
            "scene": task.scene,
            "category": task.category,
            "depth": task.method,
            "estimator": name,
            "image1": task.image1,
            "image2": task.image2,
            "num_matches": len(task.pair.kp1),
            "invalid_depth": round(task.invalid_depth, 4),
            "focal_gt_px": round(task.focal_gt, 3),
            "_key": task.key,
        }
        try:
            # a degenerate pair overflows or divides by zero inside a solver: its estimate is then
            # not finite and scores as failed (180 deg) below; numpy's warnings say nothing more
            with np.errstate(all="ignore"):
                est = make_estimator(name, settings)(task.pair)
            r, te, pose = pose_errors_deg(est.R, est.t, task.pair.R_gt, task.pair.t_gt)
            record.update(
                num_input=est.num_input,
                num_inliers=est.num_inliers,
                rot_err_deg=r,
                t_err_deg=te,
                pose_err_deg=pose,
                runtime_s=est.runtime_s,
                scale=est.scale,
                shift1=est.shift1,
                shift2=est.shift2,
                focal_px=est.focal,
                error="",
            )
        except Exception as exc:  # the reference counts a failing estimator as 180 deg; keep the reason
            record.update(
                num_input=len(task.pair.kp1),
                num_inliers=0,
                rot_err_deg=180.0,
                t_err_deg=180.0,
                pose_err_deg=180.0,
                runtime_s=float("nan"),
                scale=float("nan"),
                shift1=float("nan"),
                shift2=float("nan"),
                focal_px=float("nan"),
                error=f"{type(exc).__name__}: {exc}",
            )
        records.append(record)
    return records


def _run_chunk(tasks: list[PairTask], settings: EstimatorSettings) -> list[dict]:
    out = []
    for task in tasks:
        out.extend(run_pair_task(task, settings))
    return out


class ResultCache:
    """One JSON-lines file per scene and depth method; a line per (pair, estimator) record,
    with the input_key it was computed under. A record is reused only under the same key: other
    settings, depths, matches or reference poses recompute it."""

    def __init__(self, path: Path):
        self.path = path
        self.records: dict[tuple[str, str, str, str], dict] = {}  # (image1, image2, estimator, key)
        if path.is_file():
            for line in path.read_text(encoding="utf-8").splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by an interrupted run
                if "_key" in rec:
                    self.records[(rec["image1"], rec["image2"], rec["estimator"], rec["_key"])] = rec

    def has(self, a: str, b: str, estimator: str, key: str) -> bool:
        return (a, b, estimator, key) in self.records

    def add(self, records: Iterable[dict]) -> None:
        """Records as run_pair_task makes them, each with the input_key of its task."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as fh:
            for rec in records:
                self.records[(rec["image1"], rec["image2"], rec["estimator"], rec["_key"])] = rec
                fh.write(json.dumps(rec, allow_nan=True) + "\n")


def _scene_matches(scene: EvalScene, opts: RunOptions, out: Path) -> dict[tuple[str, str], np.ndarray]:

    if opts.matches is not None:
        return read_matches_h5(find_matches_file(opts.matches, scene.name), scene.pairs, scene.image_sizes())
    return compute_matches(scene, opts.matcher, out / "matches")


def _pair_input(
    scene: EvalScene, a: str, b: str, m: np.ndarray, method: depthmod.DepthMethod, depth_cache: dict
) -> tuple[PairInput, float]:
    """The estimators' input for one pair, and the share of its matches dropped because a
    depth at them is NaN, infinite or <= 0."""
    ia, ib = scene.images[a], scene.images[b]
    R, t = relative_gt(scene, a, b)
    kp1, kp2 = m[:, :2], m[:, 2:4]
    if method.name == depthmod.NONE:
        d1 = d2 = None
    elif method.name == depthmod.GT:
        d1, d2 = depthmod.triangulated(normalised(kp1, ia.K), normalised(kp2, ib.K), R, t)
    else:
        for name, img in ((a, ia), (b, ib)):
            if name not in depth_cache:
                depth_cache[name] = method.load(scene.name, name, img.size)
        d1 = depthmod.sample(depth_cache[a], kp1, ia.size)
        d2 = depthmod.sample(depth_cache[b], kp2, ib.size)
    dropped = 0.0
    if d1 is not None:
        keep = depthmod.usable(d1, d2)
        dropped = 1.0 - float(keep.mean()) if len(keep) else 0.0
        kp1, kp2, d1, d2 = kp1[keep], kp2[keep], d1[keep], d2[keep]
    return PairInput(kp1, kp2, d1, d2, ia.K, ib.K, ia.size, ib.size, R, t), dropped


def validate_estimators(names: Iterable[str]) -> tuple[str, ...]:
    specs = catalogue()
    names = tuple(names)
    unknown = [n for n in names if n not in specs]
    if unknown:
        raise InputError(f"unknown estimator(s) {', '.join(unknown)}", hint=f"choose from {', '.join(specs)}")
    return names


# A method whose depth is unusable at more than this share of a scene's matches gets a warning.
INVALID_DEPTH_WARNING = 0.25


def run(
    dataset: Path,
    methods: list[depthmod.DepthMethod],
    out: Path,
    opts: RunOptions,
    progress=None,
    stats: dict | None = None,
    depth_models: list | None = None,
) -> list[dict]:
    """Evaluate and return every record for the requested scenes, methods and estimators;
    `stats` (when given) receives how many records were computed and how many reused.
    depth_models: callables (scenes, out) -> DepthMethod, run once the pairs are drawn, whose
    maps join `methods` (a depth model's, depth_model.py)."""

    specs = catalogue()
    estimators = validate_estimators(opts.estimators)
    if opts.matches is None:
        check_matcher(opts.matcher)
    scenes = [load_scene(p, dataset) for p in find_scene_dirs(dataset)]
    key = opts.cache_key()
    results: list[dict] = []
    counts = {"computed": 0, "reused": 0}
    for scene in scenes:
        scene.pairs = redraw(scene.pairs, opts.max_pairs)
        if opts.first:
            scene.pairs = scene.pairs[: opts.first]
        if opts.max_gt_sigma:
            kept = [
                p
                for p in scene.pairs
                if p in scene.sigmas and reference_sigma_deg(*scene.sigmas[p]) <= opts.max_gt_sigma
            ]
            log.info(
                "%s: %d of %d pairs have a reference known within %g deg",
                scene.name,
                len(kept),
                len(scene.pairs),
                opts.max_gt_sigma,
            )
            if not scene.sigmas:
                log.warning(
                    "%s: its pairs carry no reference sigmas (pairs.json); --max-gt-sigma leaves none", scene.name
                )
            scene.pairs = kept
        if stats is not None:
            stats.setdefault("uncertainty", {})[f"{scene.category}/{scene.name}"] = scene.uncertainty()
    if depth_models:
        with_pairs = [scene for scene in scenes if scene.pairs]
        methods = [*methods, *(make(with_pairs, out) for make in depth_models)]
        names = [m.name for m in methods]
        if len(set(names)) != len(names):
            raise InputError(f"two depth methods share a name ({', '.join(names)})", hint="rename a model or folder")
    lacking = preflight([scene for scene in scenes if scene.pairs], methods, opts)
    if lacking and not opts.skip_incomplete:
        raise InputError(
            f"{len(lacking)} scene{'s' if len(lacking) > 1 else ''} lack inputs, nothing was run: "
            + " | ".join(f"{where}: {why}" for where, why in lacking.items()),
            hint="add what is missing, or pass --skip-incomplete to leave those scenes out",
        )
    for where, why in lacking.items():
        log.warning("%s left out (--skip-incomplete): %s", where, why)
    if stats is not None:
        stats["skipped"] = lacking
    claim_output_dir(out)  # before anything is written into it
    for scene in scenes:
        if f"{scene.category}/{scene.name}" in lacking:
            continue
        if not scene.pairs:
            log.warning("%s: no pairs to evaluate", scene.name)
            continue
        matches = _scene_matches(scene, opts, out)
        for method in methods:
            wanted = tuple(e for e in estimators if method.name != depthmod.NONE or not specs[e].needs_depth)
            if not wanted:
                continue
            cache = ResultCache(out / "cache" / scene.category / scene.name / f"{method.name}.jsonl")
            depth_cache: dict = {}
            tasks, key_of, dropped = [], {}, []
            for a, b in scene.pairs:
                pair, invalid = _pair_input(scene, a, b, matches[(a, b)], method, depth_cache)
                key_of[(a, b)] = input_key(key, pair)
                dropped.append((invalid, len(matches[(a, b)])))
                todo = tuple(e for e in wanted if not cache.has(a, b, e, key_of[(a, b)]))
                if todo:
                    focal_gt = 0.25 * float(np.trace(scene.images[a].K[:2, :2]) + np.trace(scene.images[b].K[:2, :2]))
                    tasks.append(
                        PairTask(
                            scene.name, scene.category, method.name, a, b, pair, todo, focal_gt, key_of[(a, b)], invalid
                        )
                    )
            computed = sum(len(t.estimators) for t in tasks)
            counts["computed"] += computed
            counts["reused"] += len(scene.pairs) * len(wanted) - computed
            log.info(
                "%s / %s: %s to run, %d with every result reused (same inputs)",
                scene.name,
                method.name,
                plural(len(tasks), "pair"),
                len(scene.pairs) - len(tasks),
            )
            _warn_invalid_depth(scene.name, method.name, dropped)
            _execute(tasks, opts, cache, progress, f"{scene.name}/{method.name}")
            for a, b in scene.pairs:
                results.extend(cache.records[(a, b, e, key_of[(a, b)])] for e in wanted)
    if stats is not None:
        stats.update(counts)
    return results


def preflight(scenes: list[EvalScene], methods: list[depthmod.DepthMethod], opts: RunOptions) -> dict[str, str]:
    """Every input of every scene checked before the first pair (a depth map for every image of
    its pairs in every depth folder, its matches file when matches are given): scene -> what it
    lacks. Nothing is read but names; all that is missing is said at once."""

    missing: dict[str, list[str]] = {}
    for scene in scenes:
        where = f"{scene.category}/{scene.name}"
        if opts.matches is not None:
            try:
                find_matches_file(opts.matches, scene.name)
            except InputError as exc:
                missing.setdefault(where, []).append(exc.message)
        images = sorted({name for pair in scene.pairs for name in pair})
        for method in methods:
            if method.builtin:
                continue
            absent = [name for name in images if method.find(scene.name, name) is None]
            if absent:
                shown = ", ".join(absent[:3]) + (f" and {len(absent) - 3} more" if len(absent) > 3 else "")
                missing.setdefault(where, []).append(
                    f"no '{method.name}' depth map for {len(absent)} of its {len(images)} images ({shown})"
                )
    return {where: "; ".join(reasons) for where, reasons in missing.items()}


def _warn_invalid_depth(scene: str, method: str, dropped: list[tuple[float, int]]) -> None:
    """Say when a method's depth is unusable at many of a scene's matches (an all-NaN, negative
    or zero map scores like no depth at all, with exit code 0)."""
    total = sum(n for _, n in dropped)
    if method in (depthmod.NONE, depthmod.GT) or not total:
        return
    share = sum(s * n for s, n in dropped) / total
    if share > INVALID_DEPTH_WARNING:
        log.warning(
            "%s / %s: the depth is NaN, infinite or <= 0 at %.0f%% of the matches; those are "
            "dropped before every estimator (column invalid_depth of pairs.csv)",
            scene,
            method,
            100 * share,
        )
    else:
        log.info("%s / %s: %.1f%% of the matches dropped for invalid depth", scene, method, 100 * share)


@contextlib.contextmanager
def _single_threaded_children():
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
RAY_CHUNK = 8  # pairs per Ray task: a few seconds of work against a task's overhead


def _execute(tasks: list[PairTask], opts: RunOptions, cache: ResultCache, progress, label: str) -> None:
    if not tasks:
        return
    bar = progress(total=len(tasks), desc=label, unit="pair") if progress else None
    try:
        if opts.executor == "ray":
            # the same chunks a process pool gets, spread over the cluster; every pair's result
            # is computed on its own, so the report equals a local run's

            groups = [tasks[i : i + RAY_CHUNK] for i in range(0, len(tasks), RAY_CHUNK)]
            for group, records in zip(groups, map_on_ray(_run_chunk, groups, opts.settings)):
                cache.add(records)
                if bar:
                    bar.update(len(group))
            return
        if opts.jobs <= 1:
            for task in tasks:
                cache.add(run_pair_task(task, opts.settings))
                if bar:
                    bar.update(1)
            return
        chunk = max(1, min(8, len(tasks) // (4 * opts.jobs) or 1))
        groups = [tasks[i : i + chunk] for i in range(0, len(tasks), chunk)]
        # spawn: COLMAP and BLAS threads in the parent make fork unsafe. One BLAS thread per
        # worker: the GEMMs are small and jobs x threads would oversubscribe the cores.
        with (
            _single_threaded_children(),
            ProcessPoolExecutor(max_workers=opts.jobs, mp_context=get_context("spawn")) as pool,
        ):
            futures = [pool.submit(_run_chunk, g, opts.settings) for g in groups]
            for group, future in zip(groups, futures):
                cache.add(future.result())
                if bar:
                    bar.update(len(group))
    finally:
        if bar:
            bar.close()


def evaluate_depth_function(
    dataset: Path,
    fn,
    out: Path,
    *,
    name: str = "model",
    output: str = "metric",
    opts: RunOptions | None = None,
    gt: bool = True,
    baselines: bool = True,
):
    """A depth model that never leaves its framework: fn(image H x W x 3 uint8 RGB) -> depth
    (h x w float, any size of the image's aspect ratio), on every image of the dataset's pairs,
    scored as `d2p-eval run` scores a depth folder. Returns (rows of the per-scene table:
    report.scene_metrics, every per-pair record). output: metric, relative or disparity."""
    methods = ([depthmod.DepthMethod(depthmod.NONE, None)] if baselines else []) + (
        [depthmod.DepthMethod(depthmod.GT, None)] if gt else []
    )
    records = run(
        dataset,
        methods,
        Path(out),
        opts or RunOptions(),
        depth_models=[lambda scenes, where: callable_depth_method(scenes, fn, where, name=name, output=output)],
    )
    if records:
        write_reports(records, Path(out))
    return scene_metrics(records), records
