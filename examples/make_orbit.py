"""Regenerate the bundled demo input: examples/orbit/orbit.mp4 and its ground-truth poses.

    python examples/make_orbit.py

The video is rendered by d2p_data.synthetic (a textured statue on a textured ground,
orbited by a camera with radial distortion, some frames motion-blurred): no third-party
content, so it is redistributable under the project's licence.
"""

from pathlib import Path

from d2p_data.synthetic import OrbitSpec, make_orbit_video

HERE = Path(__file__).resolve().parent / "orbit"

if __name__ == "__main__":
    gt = make_orbit_video(HERE / "orbit.mp4", HERE / "orbit_gt.json", OrbitSpec(), crf=23)
    print(f"wrote {HERE / 'orbit.mp4'} ({len(gt['frames'])} frames) and {HERE / 'orbit_gt.json'}")
