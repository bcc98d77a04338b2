"""Frames stage vs `ffmpeg -vf fps=1` on the same 1080p video, in the same run.

    python benchmarks/frames.py [--seconds 60] [--video PATH]

Prints wall time and peak memory of each, their ratio, and the frames stage's peak memory on
a video half as long (memory must not grow with the video's length). The test video is
generated once (1920x1080, 30 fps, a moving textured scene with motion-blurred frames) and
cached in benchmarks/.cache/.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
CACHE = HERE / ".cache"


def make_video(path: Path, seconds: int) -> Path:
    import cv2

    from d2p_data.synthetic import write_video

    if path.exists():
        return path
    rng = np.random.default_rng(0)
    big = np.zeros((1080 + 400, 1920 + 2400, 3), np.float32)
    for cells in (8, 32, 128, 512):
        small = rng.random((max(2, big.shape[0] * cells // big.shape[1]), cells, 3)).astype(np.float32)
        big += cv2.resize(small, (big.shape[1], big.shape[0]), interpolation=cv2.INTER_CUBIC)
    big = ((big - big.min()) / (big.max() - big.min()) * 255).astype(np.uint8)

    def frames():
        for i in range(seconds * 30):
            x = int(i * 2400 / (seconds * 30))
            y = int(200 + 150 * np.sin(i / 40))
            image = np.ascontiguousarray(big[y:y + 1080, x:x + 1920])
            if i % 3:
                image = cv2.blur(image, (9, 1))
            yield i / 30, image

    print(f"generating {path.name} ({seconds} s of 1080p) ...", file=sys.stderr)
    write_video(path, frames(), fps=30, crf=23)
    return path


def timed(cmd: list[str]) -> tuple[float, float]:
    """Wall seconds and peak RSS (MB) of a command, measured by GNU time in its own process."""
    with tempfile.NamedTemporaryFile("r") as report:
        start = time.perf_counter()
        subprocess.run(["/usr/bin/time", "-f", "%M", "-o", report.name, *cmd], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - start
        peak_kb = float(report.read().strip().splitlines()[-1])
    return wall, peak_kb / 1024


def ours(video: Path, out: Path) -> tuple[float, float]:
    shutil.rmtree(out, ignore_errors=True)
    return timed([sys.executable, "-m", "d2p_data", "-q", "frames", str(video), "--out", str(out)])


def ffmpeg(video: Path, out: Path) -> tuple[float, float]:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    return timed(["ffmpeg", "-v", "error", "-i", str(video), "-vf", "fps=1", "-q:v", "2", str(out / "%05d.jpg")])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=int, default=60)
    parser.add_argument("--video", type=Path)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    if shutil.which("ffmpeg") is None or not Path("/usr/bin/time").exists():
        sys.exit("needs ffmpeg and GNU time (apt-get install ffmpeg time)")
    CACHE.mkdir(exist_ok=True)
    video = args.video or make_video(CACHE / f"bench_{args.seconds}s_1080p.mp4", args.seconds)
    half = make_video(CACHE / f"bench_{args.seconds // 2}s_1080p.mp4", args.seconds // 2) if not args.video else None
    work = Path(tempfile.mkdtemp())
    try:
        results = {"ours": [], "ffmpeg": []}
        for _ in range(args.repeat):  # interleaved, so both see the same machine state
            results["ffmpeg"].append(ffmpeg(video, work / "ffmpeg"))
            results["ours"].append(ours(video, work / "ours"))
        kept = len(json.loads((work / "ours" / "frames.json").read_text())["kept"])
        best = {k: min(v) for k, v in results.items()}
        print(f"video: {video.name}, {kept} frames kept by d2p-data, "
              f"{len(list((work / 'ffmpeg').iterdir()))} written by ffmpeg")
        print(f"ffmpeg -vf fps=1 : {best['ffmpeg'][0]:6.2f} s  peak {best['ffmpeg'][1]:6.0f} MB")
        print(f"d2p-data frames  : {best['ours'][0]:6.2f} s  peak {best['ours'][1]:6.0f} MB "
              "(includes Python start-up, sharpness of every frame)")
        print(f"wall-time ratio d2p-data / ffmpeg: {best['ours'][0] / best['ffmpeg'][0]:.2f}")
        if half is not None:
            _, half_peak = ours(half, work / "half")
            print(f"peak memory at {args.seconds // 2} s: {half_peak:.0f} MB, at {args.seconds} s: "
                  f"{best['ours'][1]:.0f} MB (ratio {best['ours'][1] / half_peak:.2f})")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
