"""What the tests share besides conftest.py's fixtures: REPO (the checkout), synthetic images and
videos (helpers), the headless browser (browser), the evaluator's synthetic scenes
(eval_fixtures), tiny ONNX graphs (onnx_fixtures), a rendered person (people_fixture), the
upstream reference implementations (scm_reference). `pythonpath = ["tests"]` in pyproject.toml
makes this `support`, from every folder of tests/."""

from pathlib import Path

from d2p_data.manifest import SceneSpec

REPO = Path(__file__).resolve().parents[2]
# The bundled orbit as the tests build it (conftest's orbit_scene; a re-ingest must name it alike).
ORBIT = SceneSpec(
    name="orbit",
    category="statues",
    source=REPO / "examples" / "orbit" / "orbit.mp4",
    anonymise=False,
    licence="MIT",
    device="synthetic",
)
