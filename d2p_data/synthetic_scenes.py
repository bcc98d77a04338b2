"""Scenes beyond the orbit demo, for a dataset-size benchmark (benchmarks/dataset.py): phone-like
videos (30 fps, a keyframe a second, H.264 or HEVC) with exact poses, hedge-like panels of leaf
texture, and people carried through the scene."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .synthetic import (
    OrbitSpec,
    Picture,
    _Noise,
    _undistorted_rays,
    camera_record,
    motion_blur,
    orbit_pose,
    render,
    write_video,
)


@dataclass(frozen=True)
class PhoneVideoSpec:
    """A phone-like video of an orbit: `video_fps` frames a second, a keyframe every
    `keyframe_interval` frames (phones write about one a second). One view is rendered per
    sampling window, at its middle frame, sharp; the window's other frames are that view
    motion-blurred (each its own length and angle), so the frames stage decodes what a phone
    writes and keeps one exactly posed frame per second, while the renderer runs once a second."""

    orbit: OrbitSpec
    video_fps: int = 30
    keyframe_interval: int = 30
    codec: str = "libx264"
    """libx264 or libx265 (8-bit 4:2:0, tagged BT.709)."""
    crf: int = 23


def foliage_pictures(seed: int, count: int = 10, radius: float = 4.6) -> tuple[Picture, ...]:
    """A ring of hedge-like panels of fine leaf texture (high-frequency value noise in greens),
    texture-rich like the vegetation scenes the learned backend is for."""
    rng = np.random.default_rng(seed)
    noise = _Noise(seed + 7)
    u, v = np.meshgrid(np.linspace(0, 1.6, 512), np.linspace(0, 1.2, 384))  # a 1.6 x 1.2 m panel
    pictures = []
    for k in range(count):
        offset = 50.0 * k
        fine = noise(u * 6 + offset, v * 6 + offset, np.array([0.35, 0.75, 0.30], np.float32))
        coarse = noise(u + offset, v + offset, np.array([0.5, 1.0, 0.5], np.float32))
        image = np.clip(fine * (0.55 + 0.9 * coarse), 0, 1)
        angle = 360.0 * k / count + float(rng.uniform(-8, 8))
        a = np.radians(angle)
        pictures.append(
            Picture(
                (image[..., ::-1] * 255).astype(np.uint8), (radius * np.cos(a), radius * np.sin(a), 0.0), 1.6, angle
            )
        )
    return tuple(pictures)


@dataclass(frozen=True)
class Walker:
    """A photograph of people carried through the scene on a board (a person-shaped obstacle
    for the anonymisation stage): from `start` to `stop` (ground points, metres) between the
    times `t0` and `t1` (s), absent outside them."""

    image: np.ndarray
    start: tuple[float, float]
    stop: tuple[float, float]
    t0: float
    t1: float
    width: float = 1.8

    def at(self, time_s: float) -> Picture | None:
        if not self.t0 <= time_s <= self.t1:
            return None
        f = (time_s - self.t0) / max(self.t1 - self.t0, 1e-9)
        x = self.start[0] + f * (self.stop[0] - self.start[0])
        y = self.start[1] + f * (self.stop[1] - self.start[1])
        facing = float(np.degrees(np.arctan2(y, x)))  # towards the orbit, away from the centre
        return Picture(self.image, (x, y, 0.0), self.width, facing)


def pictures_at(static: tuple[Picture, ...], walkers: tuple[Walker, ...], time_s: float) -> tuple[Picture, ...]:
    """The scene's pictures at a time: the static ones and the walkers on their way."""
    return static + tuple(p for w in walkers if (p := w.at(time_s)) is not None)


def make_phone_video(
    video_path: Path,
    gt_path: Path,
    spec: PhoneVideoSpec,
    static: tuple[Picture, ...] = (),
    walkers: tuple[Walker, ...] = (),
) -> dict:
    """Render and encode a phone-like video (PhoneVideoSpec) and write its ground truth: the
    sharp frame of each window with its exact pose (cam_from_world), the lens, and where the
    walkers were. Returns the ground-truth record."""
    orbit = spec.orbit
    rng = np.random.default_rng(orbit.seed + 1)
    noise = _Noise(orbit.seed)
    rays = _undistorted_rays(orbit)
    fps = spec.video_fps
    records = []

    def frames():
        for window in range(int(orbit.duration_s)):
            middle = window * fps + fps // 2
            time_s = middle / fps
            R, t = orbit_pose(orbit, time_s)
            sharp = render(orbit, R, t, noise, rays, pictures_at(static, walkers, time_s))
            records.append(
                {
                    "time_s": round(time_s, 6),
                    "R": R.round(12).tolist(),
                    "t": t.round(12).tolist(),
                    "people": sum(w.at(time_s) is not None for w in walkers),
                }
            )
            for i in range(window * fps, (window + 1) * fps):
                image = (
                    sharp if i == middle else motion_blur(sharp, int(rng.integers(9, 17)), float(rng.uniform(0, 180)))
                )
                yield i / fps, image

    if spec.codec == "libx265":
        options = {
            "crf": str(spec.crf),
            "preset": "ultrafast",
            "x265-params": f"log-level=error:keyint={spec.keyframe_interval}:min-keyint={spec.keyframe_interval}",
        }
    else:
        options = {"g": str(spec.keyframe_interval), "preset": "fast"}
    write_video(Path(video_path), frames(), fps=fps, crf=spec.crf, codec=spec.codec, encoder_options=options)
    gt = {
        "convention": "cam_from_world: x_cam = R @ X_world + t",
        "camera": camera_record(orbit),
        "spec": {**orbit.__dict__, "video_fps": fps, "keyframe_interval": spec.keyframe_interval, "codec": spec.codec},
        "frames": records,
    }
    Path(gt_path).write_text(json.dumps(gt, indent=1) + "\n", encoding="utf-8")
    return gt
