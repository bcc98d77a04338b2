"""Frames stage vs `ffmpeg -vf fps=1` on the same 1080p video, in the same run.

    pip install -e '.[bench]'      # imageio-ffmpeg: an ffmpeg binary, when none is on PATH
    python benchmarks/frames.py [--seconds 60] [--gop N] [--video PATH] [--repeat 3]

Inputs: a test video generated once from a fixed seed (1920x1080, 30 fps, H.264 CRF 23, a
textured scene panning with motion-blurred frames in between; a keyframe every 250 frames,
x264's default, or every --gop frames: phones write one about every second) and cached in
benchmarks/.cache/, or --video. Both commands run --repeat times, interleaved, each in a
process of its own; the best wall time of each counts. Peak memory is the child's maximum
resident set (getrusage), measured in a separate wrapper process per command. Prints the
frames stage's peak memory on a video half as long too (memory must not grow with the video's
length), and checks that the stage on one core (taskset, where there is one: one decoder, no
segments) writes the same frames, byte for byte. Goal (issue 18): the ratio on the last line
<= 1.0 with the same frames chosen.
"""

from __future__ import annotations

import argparse
import hashlib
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


def make_video(path: Path, seconds: int, gop: int | None = None) -> Path:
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
    write_video(path, frames(), fps=30, crf=23, encoder_options={"g": str(gop)} if gop else None)
    return path


def timed(cmd: list[str]) -> tuple[float, float]:
    """Wall seconds and peak RSS (MB) of a command, run under a wrapper process of its own (a
    process's RUSAGE_CHILDREN maximum covers every child it ever waited for)."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, __file__, "--measure", *cmd], check=True, capture_output=True, text=True)
    wall = time.perf_counter() - start
    return wall, float(done.stdout.strip().splitlines()[-1]) / 1024


def _measure(cmd: list[str]) -> None:
    """Run cmd quietly and print its peak RSS in kB (Linux reports ru_maxrss in kB)."""
    import resource

    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)


def ffmpeg_binary() -> str:
    """ffmpeg on PATH, else the binary of the imageio-ffmpeg wheel (the `bench` extra)."""
    found = shutil.which("ffmpeg")
    if found:
        return found
    try:
        import imageio_ffmpeg
    except ImportError:
        sys.exit("needs an ffmpeg: put one on PATH, or pip install -e '.[bench]' (imageio-ffmpeg ships one)")
    return imageio_ffmpeg.get_ffmpeg_exe()


def ours(video: Path, out: Path) -> tuple[float, float]:
    shutil.rmtree(out, ignore_errors=True)
    return timed([sys.executable, "-m", "d2p_data", "-q", "frames", str(video), "--out", str(out)])


def ffmpeg(video: Path, out: Path) -> tuple[float, float]:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    return timed([ffmpeg_binary(), "-v", "error", "-i", str(video), "-vf", "fps=1", "-q:v", "2", str(out / "%05d.jpg")])


def _written(scene: Path) -> tuple[list, dict[str, str]]:
    """The frames a run kept (frames.json's records) and the sha256 of each written file."""
    kept = json.loads((scene / "frames.json").read_text())["kept"]
    return kept, {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((scene / "frames").iterdir())}


def main() -> None:
    if sys.argv[1:2] == ["--measure"]:
        return _measure(sys.argv[2:])
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=int, default=60)
    parser.add_argument("--gop", type=int, help="keyframe interval of the generated video (default: x264's 250)")
    parser.add_argument("--video", type=Path)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print(f"ffmpeg: {ffmpeg_binary()}")
    CACHE.mkdir(exist_ok=True)
    gop = f"_gop{args.gop}" if args.gop else ""
    video = args.video or make_video(CACHE / f"bench_{args.seconds}s_1080p{gop}.mp4", args.seconds, args.gop)
    half = (make_video(CACHE / f"bench_{args.seconds // 2}s_1080p{gop}.mp4", args.seconds // 2, args.gop)
            if not args.video else None)
    work = Path(tempfile.mkdtemp())
    try:
        results = {"ours": [], "ffmpeg": []}
        for _ in range(args.repeat):  # interleaved, so both see the same machine state
            results["ffmpeg"].append(ffmpeg(video, work / "ffmpeg"))
            results["ours"].append(ours(video, work / "ours"))
        index = json.loads((work / "ours" / "frames.json").read_text())
        chosen = [k["source_frame"] for k in index["kept"]]
        digest = hashlib.sha256(json.dumps(chosen).encode()).hexdigest()[:12]
        best = {k: min(v) for k, v in results.items()}
        print(f"video: {video.name}, {len(chosen)} frames kept by d2p-data (source frames sha256 {digest}), "
              f"{len(list((work / 'ffmpeg').iterdir()))} written by ffmpeg")
        print(f"ffmpeg -vf fps=1 : {best['ffmpeg'][0]:6.2f} s  peak {best['ffmpeg'][1]:6.0f} MB")
        print(f"d2p-data frames  : {best['ours'][0]:6.2f} s  peak {best['ours'][1]:6.0f} MB "
              "(includes Python start-up, sharpness of every frame)")
        if half is not None:
            _, half_peak = ours(half, work / "half")
            print(f"peak memory at {args.seconds // 2} s: {half_peak:.0f} MB, at {args.seconds} s: "
                  f"{best['ours'][1]:.0f} MB (ratio {best['ours'][1] / half_peak:.2f})")
        if shutil.which("taskset"):
            subprocess.run(["taskset", "-c", "0", sys.executable, "-m", "d2p_data", "-q", "frames", str(video),
                            "--out", str(work / "one_core")], check=True, capture_output=True)
            same = _written(work / "one_core") == _written(work / "ours")
            print(f"same frames and bytes on one core (one decoder): {'yes' if same else 'NO'}")
        print(f"wall-time ratio d2p-data / ffmpeg: {best['ours'][0] / best['ffmpeg'][0]:.2f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
