"""The report's plots: matplotlib (object API, no pyplot state, no display) to SVG files.

SVGs are written with a fixed hash salt and no date, so the same scene gives the same bytes,
and with text kept as text (fonttype none) so they stay small and sharp.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .facts import ModelFacts

ACCENT, MUTED, BAD, GOOD = "#1f6feb", "#8b949e", "#d1242f", "#1a7f37"
ONE_PX = 1.0  # the gate's threshold: the line every error plot draws


@contextmanager
def _figure(path: Path, width: float = 6.4, height: float = 3.2, ncols: int = 1, top: float = 0.42):
    from matplotlib import rc_context
    from matplotlib.figure import Figure

    style = {
        "svg.hashsalt": "d2p-report",
        "svg.fonttype": "none",
        "font.size": 9,
        "axes.spines.top": False,
        "axes.spines.right": False,
        "axes.grid": True,
        "grid.color": "#e5e7eb",
        "grid.linewidth": 0.6,
        "axes.axisbelow": True,
    }
    with rc_context(style):
        fig = Figure(figsize=(width, height))
        axes = fig.subplots(1, ncols)
        yield fig, axes
        # fixed margins, in inches: a layout engine measures every label again and again, and
        # took most of the report's time
        # (top: inches above the axes, for their titles and a figure title)
        fig.subplots_adjust(
            left=0.85 / width, right=1 - 0.15 / width, bottom=0.55 / height, top=1 - top / height, wspace=0.28
        )
        fig.savefig(path, format="svg", dpi=150, metadata={"Date": None, "Creator": None})


def _frame_numbers(names: Sequence[str]) -> list[str]:
    """Labels by frame: the digits of its name (frame_00012.jpg -> 12), else its position."""
    out = []
    for k, name in enumerate(names):
        digits = "".join(ch for ch in Path(name).stem if ch.isdigit())
        out.append(str(int(digits)) if digits else str(k))
    return out


def view_axes(model: ModelFacts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A horizontal, a second horizontal and an up axis for the trajectory views. Up is the
    cameras' mean up direction (a handheld camera is held about upright); the first horizontal
    axis is the one the camera centres spread most along."""
    up = -model.rotations[:, :, 1].mean(axis=0) if len(model.rotations) else np.array([0.0, 0.0, 1.0])
    if np.linalg.norm(up) < 1e-9:
        up = np.array([0.0, 0.0, 1.0])
    up /= np.linalg.norm(up)
    centred = model.centres - model.centres.mean(axis=0)
    flat = centred - np.outer(centred @ up, up)
    if len(flat) >= 2 and np.linalg.norm(flat) > 1e-12:
        first = np.linalg.svd(flat, full_matrices=False)[2][0]
    else:
        first = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    first -= (first @ up) * up
    first /= np.linalg.norm(first)
    return first, np.cross(up, first), up


def trajectory(model: ModelFacts, path: Path, max_points: int = 4000) -> None:
    """Top view (the two horizontal axes) and side view (first horizontal axis, up): the
    points in grey, the camera centres in frame order with their viewing directions, numbered."""
    a, b, up = view_axes(model)
    centre = model.centres.mean(axis=0) if len(model.centres) else np.zeros(3)
    points = model.points[:: max(1, len(model.points) // max_points)] - centre
    cams = model.centres - centre
    looks = model.rotations[:, :, 2]
    spread = np.ptp(cams, axis=0).max() if len(cams) > 1 else 1.0
    arrow = 0.08 * (spread if spread > 0 else 1.0)
    labels = _frame_numbers(model.names)
    step = max(1, int(np.ceil(len(labels) / 16)))
    # the points that fall far outside the cameras' region would squash the view: show the
    # central 98 % of them
    with _figure(path, 9.0, 4.2, ncols=2, top=0.75) as (fig, axes):
        for ax, (u, v), title in zip(axes, ((a, b), (a, up)), ("top view", "side view")):
            pu, pv = points @ u, points @ v
            if len(pu):
                lo_u, hi_u = np.percentile(pu, [1, 99])
                lo_v, hi_v = np.percentile(pv, [1, 99])
                keep = (pu >= lo_u) & (pu <= hi_u) & (pv >= lo_v) & (pv <= hi_v)
                # thousands of points: one embedded bitmap layer, not an SVG element each
                ax.scatter(pu[keep], pv[keep], s=0.6, c=MUTED, alpha=0.5, linewidths=0, rasterized=True)
            cu, cv = cams @ u, cams @ v
            ax.plot(cu, cv, "-", color=ACCENT, linewidth=0.8, alpha=0.6)
            ax.quiver(
                cu,
                cv,
                looks @ u * arrow,
                looks @ v * arrow,
                angles="xy",
                scale_units="xy",
                scale=1,
                color=ACCENT,
                width=0.004,
            )
            ax.scatter(cu, cv, s=10, c=ACCENT, zorder=3)
            for k in range(0, len(labels), step):
                ax.annotate(labels[k], (cu[k], cv[k]), textcoords="offset points", xytext=(3, 3), fontsize=7)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(title)
        fig.suptitle(f"{len(labels)} cameras (arrows: viewing direction), {len(model.points)} points")


def distortion(curves: list[tuple[str, np.ndarray, np.ndarray, float]], path: Path) -> None:
    """One curve per camera: (label, undistorted radius px, displacement px, half width px)."""
    with _figure(path, 6.4, 3.0) as (_fig, ax):
        for label, radius, moved, half_width in curves:
            (line,) = ax.plot(radius, moved, label=label)
            ax.axvline(half_width, color=line.get_color(), linestyle=":", linewidth=0.8)
        ax.axhline(0.0, color="black", linewidth=0.6)
        ax.set_xlabel("radius from the principal point (px, undistorted; dotted: image edge)")
        ax.set_ylabel("distortion (px)")
        ax.legend(loc="best", fontsize=7)


def error_histogram(errors: np.ndarray, path: Path) -> None:
    top = max(2.0 * ONE_PX, float(np.percentile(errors, 99.5))) if len(errors) else 2.0
    with _figure(path) as (_fig, ax):
        ax.hist(np.clip(errors, 0, top), bins=60, range=(0, top), color=ACCENT)
        ax.axvline(ONE_PX, color=BAD, linewidth=1)
        ax.set_yscale("log")
        ax.set_xlabel(f"reprojection error per observation (px; red: 1 px; last bar: {top:.2f} px or more)")
        ax.set_ylabel("observations")
        ax.set_title(f"{len(errors)} observations, median {np.median(errors) if len(errors) else 0:.3f} px")


def image_errors(names: list[str], errors: list[float], path: Path) -> None:
    with _figure(path, 9.0, 2.8) as (_fig, ax):
        x = np.arange(len(names))
        values = np.asarray(errors, float)
        ax.bar(x, values, color=[BAD if e > ONE_PX else ACCENT for e in values], width=0.8)
        ax.axhline(ONE_PX, color=BAD, linewidth=1)
        labels = _frame_numbers(names)
        step = max(1, int(np.ceil(len(names) / 30)))
        ax.set_xticks(x[::step], labels[::step], fontsize=7)
        ax.set_xlabel("frame")
        ax.set_ylabel("mean error (px)")
        ax.set_ylim(0, max(1.2 * ONE_PX, float(values.max()) * 1.1 if len(values) else 1.0))


def histogram(values: np.ndarray, path: Path, xlabel: str, *, integer: bool = False, line: float | None = None) -> None:
    with _figure(path, 4.4, 2.8) as (_fig, ax):
        if integer and len(values):
            edges = np.arange(values.min(), values.max() + 2) - 0.5
            ax.hist(values, bins=edges if len(edges) <= 80 else 80, color=ACCENT)
        else:
            ax.hist(values, bins=40, color=ACCENT)
        if line is not None:
            ax.axvline(line, color=BAD, linewidth=1)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("count")
        if len(values):
            ax.set_title(f"median {np.median(values):.3g}")


def masked_fractions(fractions: dict[str, float], path: Path) -> None:
    names = sorted(fractions)
    with _figure(path, 9.0, 2.6) as (_fig, ax):
        x = np.arange(len(names))
        ax.bar(x, [100 * fractions[n] for n in names], color=ACCENT, width=0.8)
        labels = _frame_numbers(names)
        step = max(1, int(np.ceil(len(names) / 30)))
        ax.set_xticks(x[::step], labels[::step], fontsize=7)
        ax.set_xlabel("image")
        ax.set_ylabel("masked (% of the image)")


def covisibility(model: ModelFacts, pairs: list[tuple[str, str]], path: Path) -> None:
    """Frame x frame: 3D points two images share (log colour), the kept pairs as dots."""
    index = {n: k for k, n in enumerate(model.names)}
    shared = model.covisibility.astype(float)
    np.fill_diagonal(shared, np.nan)
    with _figure(path, 5.2, 4.4) as (fig, ax):
        image = ax.imshow(np.log10(1 + shared), cmap="Blues", interpolation="nearest", origin="upper")
        kept = np.array([(index[a], index[b]) for a, b in pairs if a in index and b in index]).reshape(-1, 2)
        if len(kept):
            ax.scatter(kept[:, 1], kept[:, 0], s=16, c=BAD, marker="o", edgecolors="white", linewidths=0.6)
        labels = _frame_numbers(model.names)
        step = max(1, int(np.ceil(len(labels) / 12)))
        ticks = np.arange(len(labels))[::step]
        ax.set_xticks(ticks, [labels[k] for k in ticks], fontsize=7)
        ax.set_yticks(ticks, [labels[k] for k in ticks], fontsize=7)
        ax.set_xlabel("frame")  # frame numbers, as the other plots (a dropped frame leaves a gap)
        ax.set_ylabel("frame")
        ax.grid(False)
        fig.colorbar(image, ax=ax, label="log10(1 + shared 3D points)", shrink=0.8)
        ax.set_title(f"co-visibility; red: the {len(kept)} pairs kept")


def ground_truth(names: list[str], rotation_deg: list[float], position_rel: list[float], path: Path) -> None:
    with _figure(path, 9.0, 3.0, ncols=2) as (_fig, axes):
        x = np.arange(len(names))
        labels = _frame_numbers(names)
        step = max(1, int(np.ceil(len(names) / 20)))
        for ax, values, label in (
            (axes[0], rotation_deg, "rotation error (deg)"),
            (axes[1], [100 * p for p in position_rel], "position error (% of the extent)"),
        ):
            ax.plot(x, values, "o-", color=ACCENT, markersize=3)
            ax.set_xticks(x[::step], labels[::step], fontsize=7)
            ax.set_xlabel("frame")
            ax.set_ylabel(label)
            ax.set_ylim(bottom=0)


def pair_sigmas(
    model: ModelFacts,
    pairs: list[tuple[str, str]],
    overlaps: Sequence[float],
    rotation: Sequence[float],
    translation: Sequence[float],
    limit: float,
    path: Path,
) -> None:
    """Each kept pair's reference sigmas (log scale) against its overlap and its baseline (the
    distance of the two camera centres over the cameras' median distance to the scene)."""
    index = {n: k for k, n in enumerate(model.names)}
    centre = np.median(model.points, axis=0) if len(model.points) else model.centres.mean(axis=0)
    scale = float(np.median(np.linalg.norm(model.centres - centre, axis=1))) or 1.0
    baseline = np.array(
        [
            np.linalg.norm(model.centres[index[a]] - model.centres[index[b]]) / scale
            if a in index and b in index
            else np.nan
            for a, b in pairs
        ]
    )
    rot, trans = np.maximum(np.asarray(rotation, float), 1e-6), np.maximum(np.asarray(translation, float), 1e-6)
    with _figure(path, 9.0, 3.2, ncols=2) as (_fig, axes):
        for ax, x, label in (
            (axes[0], np.asarray(overlaps, float), "overlap"),
            (axes[1], baseline, "baseline / distance to the scene"),
        ):
            ax.scatter(x, trans, s=10, c=ACCENT, label="translation direction", alpha=0.8)
            ax.scatter(x, rot, s=10, c=MUTED, marker="^", label="rotation", alpha=0.8)
            ax.axhline(limit, color=BAD, linewidth=1.0)
            ax.set_yscale("log")
            ax.set_xlabel(label)
            ax.set_ylabel("sigma (deg)")
        axes[0].legend(fontsize=7, loc="upper right")
        axes[0].set_title(f"reference uncertainty per pair; red: {limit:g} deg")
