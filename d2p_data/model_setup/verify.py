"""Checking model files: their I/O signature, their sha256, a tiny inference; `models import`.

Above the backends: the smoke test of a model runs the inference code that loads it.
"""

from __future__ import annotations

import logging
from pathlib import Path

from ..backends.aliked_lightglue import AlikedExtractor
from ..backends.faces import CenterFace
from ..backends.lightglue_runner import LightGlueRunner
from ..backends.onnx_session import quiet_options
from ..backends.persons import YoloSeg
from ..errors import InputError
from ..io.hashing import sha256_file
from ..weights import cache
from ..weights.catalogue import Export, ModelSpec, PackageFile, Url, spec

log = logging.getLogger(__name__)


def _centerface_smoke(path: Path) -> str:
    import numpy as np

    faces = CenterFace(path).detect(np.zeros((64, 96, 3), np.uint8))
    return f"ran on a 96x64 image: {len(faces)} faces"


def _yolo_smoke(path: Path) -> str:
    import numpy as np

    people = YoloSeg(path).detect(np.zeros((96, 128, 3), np.uint8), 128)
    return f"ran on a 128x96 image: {len(people)} people"


def _aliked_smoke(path: Path) -> str:
    import numpy as np

    rng = np.random.default_rng(0)
    image = (rng.random((96, 128, 3)) * 255).astype(np.uint8)
    points, descriptors, _ = AlikedExtractor(path).extract(image, max_keypoints=64, min_score=0.0)
    return f"ran on a 128x96 noise image: {len(points)} keypoints, {descriptors.shape[1]}-D descriptors"


def _lightglue_smoke(path: Path) -> str:
    import numpy as np

    rng = np.random.default_rng(0)
    runner = LightGlueRunner(path)
    kpts = rng.random((64, 2)).astype(np.float32) * 100
    desc = rng.normal(size=(64, runner.descriptor_dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    result = runner.match(kpts, kpts + 3, desc, desc, (100, 100), (100, 100))
    return f"matched 64 keypoints to a shifted copy: {len(result.matches)} matches, {result.stop_layer} layers"


_SMOKE = {"face": _centerface_smoke, "person": _yolo_smoke, "aliked": _aliked_smoke, "lightglue": _lightglue_smoke}


def import_file(name: str, path: Path) -> Path:
    """Put a user's file in the cache after checking it has the inputs and outputs the code needs."""
    s = spec(name)
    path = Path(path)
    if not path.is_file():
        raise InputError("no such model file", path=path)
    check_signature(s, path)
    digest = sha256_file(path)
    if s.sha256 and digest != s.sha256:
        log.warning(
            "model %s: %s has sha256 %s, not the pinned %s; using it as a user model",
            name,
            path,
            digest[:12],
            s.sha256[:12],
        )
    return cache.install(name, path, {"source": "import", "file": str(path.resolve())})


def check_signature(s: ModelSpec, path: Path) -> None:
    if s.kind == "lightglue-bundle":
        try:
            runner = LightGlueRunner(path)
        except (KeyError, ValueError, OSError) as exc:
            raise InputError(f"is not a LightGlue bundle ({exc})", path=path) from None
        except Exception as exc:  # onnxruntime's own exception types
            raise InputError(f"holds a graph onnxruntime cannot load ({exc})", path=path) from None
        if not runner.bundle or runner.manifest.get("inputs") != list(s.inputs):
            raise InputError(f"is not a LightGlue bundle with inputs {list(s.inputs)}", path=path)
        return
    import onnxruntime as ort

    try:
        session = ort.InferenceSession(str(path), quiet_options(), providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise InputError(f"is not an ONNX model onnxruntime can load ({exc})", path=path) from None
    have_in = [i.name for i in session.get_inputs()]
    have_out = [o.name for o in session.get_outputs()]
    if list(s.inputs) != have_in[: len(s.inputs)] or any(o not in have_out for o in s.outputs):
        raise InputError(
            f"has inputs {have_in} and outputs {have_out}; model {s.name} needs inputs "
            f"{list(s.inputs)} and outputs {list(s.outputs)}",
            path=path,
        )


def verify(name: str) -> list[str]:
    """Lines describing the cached model: sha256 against the pin or the sidecar, then a tiny inference."""
    s = spec(name)
    path = cache.resolve(name)
    lines = [f"{name}: {path}"]
    digest = sha256_file(path)
    rec = cache.record(name) or {}
    expected = s.sha256 or rec.get("sha256")
    if s.sha256 and digest != s.sha256 and rec.get("source") != "import":
        raise InputError(
            f"sha256 {digest} differs from the pinned {s.sha256}",
            path=path,
            hint=f"delete it and run d2p-data models fetch {name}",
        )
    if expected and digest != expected:
        raise InputError(
            f"sha256 {digest} differs from the recorded {expected}",
            path=path,
            hint="the file changed after it was cached; fetch or export it again",
        )
    official = {src.sha256 for src in s.sources if isinstance(src, Url) and src.url.endswith(Path(s.filename).suffix)}
    if rec.get("source") == "url" and digest not in official:
        raise InputError(
            f"sha256 {digest} is not the pinned sha256 of the official file",
            path=path,
            hint=f"delete it and run d2p-data models fetch {name}",
        )
    if (s.sha256 and digest == s.sha256) or digest in official:
        how = "pinned, the official file"
    else:
        how = rec.get("source", "unrecorded")
    lines.append(f"  sha256 {digest} ({how})")
    check_signature(s, path)
    lines.append(f"  inputs {list(s.inputs)}, outputs {list(s.outputs)}: ok")
    if s.network in _SMOKE:
        lines.append("  " + _SMOKE[s.network](path))
    lines.append(f"  licence: {s.licence}")
    return lines


def status(name: str) -> dict:
    s = spec(name)
    path = cache.cached_path(name)
    rec = cache.record(name)
    shipped = next((cache.package_file(src) for src in s.sources if isinstance(src, PackageFile)), None)
    exportable = any(isinstance(src, Export) and cache.package_file(src.source) for src in s.sources)
    return {
        "name": name,
        "file": s.filename,
        "cached": path.is_file(),
        "path": str(path),
        "source": (rec or {}).get("source"),
        "package_installed": shipped is not None,
        "exportable": exportable,
        "licence": s.licence,
        "description": s.description,
    }
