"""Frames stage vs `ffmpeg -vf fps=1` on the same video, in the same run.

    pip install -e '.[bench]'      # imageio-ffmpeg: an ffmpeg binary, when none is on PATH
    python benchmarks/frames.py [--profile 1080p-h264|4k-hevc-sdr|4k-hevc-hlg] [--seconds 60] [--gop N]
                                [--video PATH] [--repeat 3]

Profiles: `1080p-h264` (the default below); `4k-hevc-sdr`, 3840x2160 8-bit HEVC tagged BT.709,
and `4k-hevc-hlg`, 3840x2160 10-bit HEVC HLG tagged BT.2020 (an iPhone's default), both with a
keyframe every 30 frames as phones write them. The frames stage writes 1920 px frames
(max_size), so ffmpeg is given the same scale; for HLG it is given ffmpeg's own HDR-to-SDR chain
(zimg's linearisation with SDR white at 203 cd/m2, BT.709 primaries, `tonemap=mobius` with
its knee at 0.9 and the HLG peak, BT.709 transfer and matrix): the same work, by its own
formulas (docs/frames.md, "Colour", gives ours).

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


PROFILES = {
    "1080p-h264": (1920, 1080, "libx264", None),
    "4k-hevc-sdr": (3840, 2160, "libx265", "sdr"),
    "4k-hevc-hlg": (3840, 2160, "libx265", "hlg"),
}
HLG_TO_SDR = (
    "zscale=t=linear:npl=203,format=gbrpf32le,zscale=p=bt709,tonemap=mobius:param=0.9:desat=0:"
    "peak=4.926,zscale=t=bt709:m=bt709:r=tv,format=yuv420p"
)


def make_hevc_video(path: Path, seconds: int, width: int, height: int, kind: str) -> Path:
    """The panning texture at width x height, HEVC: 8-bit tagged BT.709, or 10-bit HLG BT.2020
    made with BT.2408's mapping (SDR white at 203 cd/m2), a keyframe every 30 frames."""
    from d2p_data.synthetic import write_tagged_video

    if path.exists():
        return path
    big = _texture(height, width)
    if kind == "hlg":  # converted once; the frames pan and blur over the HLG signal itself
        big = _hlg_signal(big[..., ::-1])
    print(f"generating {path.name} ({seconds} s of {width}x{height} HEVC {kind}) ...", file=sys.stderr)
    frames = (
        image if kind == "hlg" else np.ascontiguousarray(image[..., ::-1])
        for _, image in _panning(big, seconds, width, height)
    )
    # closed GOPs, an IDR picture every 30 frames, as phone encoders write them
    options = {"preset": "ultrafast", "x265-params": "log-level=error:keyint=30:min-keyint=30:open-gop=0"}
    return write_tagged_video(path, frames, fps=30, kind=kind, encoder_options=options)


def _hlg_signal(rgb8: np.ndarray) -> np.ndarray:
    """SDR RGB -> HLG BT.2020 R'G'B' (uint16): BT.1886 display light, SDR white at 203 cd/m2,
    BT.2087's primaries, the inverse OOTF of a 1000 cd/m2 display, the HLG OETF."""
    to2020 = np.array([[0.6274, 0.3293, 0.0433], [0.0691, 0.9195, 0.0114], [0.0164, 0.0880, 0.8956]], np.float32)
    display = (np.power(rgb8.astype(np.float32) / 255.0, 2.4) * (203.0 / 1000.0)) @ to2020.T
    luminance = np.maximum(display @ np.array([0.2627, 0.6780, 0.0593], np.float32), 1e-9)[..., None]
    scene = display * np.power(luminance, -0.2 / 1.2)
    a = 0.17883277
    b, c = 1 - 4 * a, 0.5 - a * np.log(4 * a)
    e = np.where(scene <= 1 / 12, np.sqrt(3 * np.maximum(scene, 0)), a * np.log(np.maximum(12 * scene - b, 1e-9)) + c)
    return np.rint(np.clip(e, 0, 1) * 65535).astype(np.uint16)


def _texture(height: int, width: int) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(0)
    big = np.zeros((height + 400 * height // 1080, width + 2400 * width // 1920, 3), np.float32)
    for cells in (8, 32, 128, 512):
        small = rng.random((max(2, big.shape[0] * cells // big.shape[1]), cells, 3)).astype(np.float32)
        big += cv2.resize(small, (big.shape[1], big.shape[0]), interpolation=cv2.INTER_CUBIC)
    return ((big - big.min()) / (big.max() - big.min()) * 255).astype(np.uint8)


def _panning(big: np.ndarray, seconds: int, width: int, height: int):
    """(index, BGR frame): a crop panning across the texture, two frames of three motion-blurred."""
    import cv2

    span, rise = big.shape[1] - width, (big.shape[0] - height) // 2
    for i in range(seconds * 30):
        x = int(i * span / (seconds * 30))
        y = int(rise + 0.75 * rise * np.sin(i / 40))
        image = np.ascontiguousarray(big[y : y + height, x : x + width])
        if i % 3:
            image = cv2.blur(image, (9 * width // 1920, 1))
        yield i, image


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
            image = np.ascontiguousarray(big[y : y + 1080, x : x + 1920])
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


def ffmpeg(video: Path, out: Path, filters: str = "fps=1") -> tuple[float, float]:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    return timed([ffmpeg_binary(), "-v", "error", "-i", str(video), "-vf", filters, "-q:v", "2", str(out / "%05d.jpg")])


def _written(scene: Path) -> tuple[list, dict[str, str]]:
    """The frames a run kept (frames.json's records) and the sha256 of each written file."""
    kept = json.loads((scene / "frames.json").read_text())["kept"]
    return kept, {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((scene / "frames").iterdir())}


def main() -> None:
    if sys.argv[1:2] == ["--measure"]:
        return _measure(sys.argv[2:])
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", choices=sorted(PROFILES), default="1080p-h264")
    parser.add_argument("--seconds", type=int, default=60)
    parser.add_argument("--gop", type=int, help="keyframe interval of the generated video (default: x264's 250)")
    parser.add_argument("--video", type=Path)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print(f"ffmpeg: {ffmpeg_binary()}")
    CACHE.mkdir(exist_ok=True)
    gop = f"_gop{args.gop}" if args.gop else ""
    width, height, _, kind = PROFILES[args.profile]
    filters = "fps=1" if width <= 1920 else "fps=1,scale=1920:-2:flags=area"
    if kind == "hlg":
        filters = f"fps=1,scale=1920:-2:flags=area,{HLG_TO_SDR}"
    print(f"ffmpeg -vf {filters}")

    def generated(seconds: int) -> Path:
        if kind is None:
            return make_video(CACHE / f"bench_{seconds}s_1080p{gop}.mp4", seconds, args.gop)
        return make_hevc_video(CACHE / f"bench_{seconds}s_{args.profile}.mp4", seconds, width, height, kind)

    video = args.video or generated(args.seconds)
    half = generated(args.seconds // 2) if not args.video else None
    work = Path(tempfile.mkdtemp())
    try:
        results = {"ours": [], "ffmpeg": []}
        for _ in range(args.repeat):  # interleaved, so both see the same machine state
            results["ffmpeg"].append(ffmpeg(video, work / "ffmpeg", filters))
            results["ours"].append(ours(video, work / "ours"))
        index = json.loads((work / "ours" / "frames.json").read_text())
        chosen = [k["source_frame"] for k in index["kept"]]
        digest = hashlib.sha256(json.dumps(chosen).encode()).hexdigest()[:12]
        best = {k: min(v) for k, v in results.items()}
        print(
            f"video: {video.name}, {len(chosen)} frames kept by d2p-data (source frames sha256 {digest}), "
            f"{len(list((work / 'ffmpeg').iterdir()))} written by ffmpeg"
        )
        print(f"ffmpeg -vf fps=1 : {best['ffmpeg'][0]:6.2f} s  peak {best['ffmpeg'][1]:6.0f} MB")
        print(
            f"d2p-data frames  : {best['ours'][0]:6.2f} s  peak {best['ours'][1]:6.0f} MB "
            "(includes Python start-up, sharpness of every frame)"
        )
        if half is not None:
            _, half_peak = ours(half, work / "half")
            print(
                f"peak memory at {args.seconds // 2} s: {half_peak:.0f} MB, at {args.seconds} s: "
                f"{best['ours'][1]:.0f} MB (ratio {best['ours'][1] / half_peak:.2f})"
            )
        if shutil.which("taskset"):
            subprocess.run(
                [
                    "taskset",
                    "-c",
                    "0",
                    sys.executable,
                    "-m",
                    "d2p_data",
                    "-q",
                    "frames",
                    str(video),
                    "--out",
                    str(work / "one_core"),
                ],
                check=True,
                capture_output=True,
            )
            same = _written(work / "one_core") == _written(work / "ours")
            print(f"same frames and bytes on one core (one decoder): {'yes' if same else 'NO'}")
        print(f"wall-time ratio d2p-data / ffmpeg: {best['ours'][0] / best['ffmpeg'][0]:.2f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
