"""A depth model's maps for every image the pairs use: from an ONNX file (onnxruntime) or a
Python callable, computed once per image, resized to the image, cached, and read as a depth
folder (depth.py) by the evaluation.

The model's input and output are given by DepthModelOptions, or by the model file's own
metadata (metadata_props `d2p.input_size` "W,H", `d2p.mean` and `d2p.std` "r,g,b",
`d2p.output`), or the defaults: the image at its own size, ImageNet mean and std, metric
depth. What the map means (`output`):

- metric: depth in any fixed unit (metres); every estimator makes sense;
- relative: depth up to an unknown scale (affine-invariant models: also a shift): the
  scale-free estimators H, H_f, H^R and the shift-aware H_a, H_a,f;
- disparity: inverse depth, up to scale (and shift): turned into depth as 1/value (values
  <= 0 unusable); with an unknown shift only H_a and H_a,f model the error it leaves.

Maps are cached under OUT/depth/<name>-<key>/<scene>/<stem>.npy (float32), key from the
model file's sha256 and the options, and reused by a later run; a callable's maps are
written afresh each run (nothing identifies a callable across runs).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from d2p_data.backends.onnx_session import device_in_use, session
from d2p_data.errors import InputError
from d2p_data.io.fsutil import require_regular_file
from d2p_data.io.hashing import sha256_file
from d2p_data.log import get_logger, progress_bar

from .dataset import EvalScene
from .depth import DepthMethod
from .output_dir import claim_output_dir

log = get_logger(__name__)

OUTPUT_KINDS = ("metric", "relative", "disparity")
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MAX_INPUT_SIDE = 8192


@dataclass(frozen=True)
class DepthModelOptions:
    input_size: tuple[int, int] | None = None
    """Model input (width, height); None: the model's fixed input size, else the image's own."""
    mean: tuple[float, float, float] | None = None
    """RGB mean subtracted from the [0, 1] image (default ImageNet's, or the model's metadata)."""
    std: tuple[float, float, float] | None = None
    """RGB standard deviation the image is divided by (default ImageNet's, or the model's metadata)."""
    output: str | None = None
    """What the map means: metric, relative or disparity (default metric, or the model's metadata)."""
    device: str = "cpu"
    """cpu, or cuda (onnxruntime's CUDA provider where present; the CPU otherwise)."""

    def check(self) -> None:
        if self.output is not None and self.output not in OUTPUT_KINDS:
            raise InputError(f"unknown depth output kind {self.output!r}", hint=", ".join(OUTPUT_KINDS))
        if self.input_size is not None and not all(0 < v <= MAX_INPUT_SIDE for v in self.input_size):
            raise InputError(f"depth model input size {self.input_size} is not a size in pixels")
        if self.std is not None and not all(v > 0 for v in self.std):
            raise InputError("--depth-std values must be > 0")
        if self.device not in ("cpu", "cuda"):
            raise InputError(f"unknown device {self.device!r}", hint="cpu or cuda")


def _metadata_options(meta: dict[str, str], opts: DepthModelOptions, path: Path) -> DepthModelOptions:
    """Options not given, from the model's metadata_props, then the defaults."""

    def numbers(key: str, count: int):
        if key not in meta:
            return None
        try:
            values = tuple(float(v) for v in meta[key].split(","))
        except ValueError:
            values = ()
        if len(values) != count:
            raise InputError(f"its metadata {key}={meta[key]!r} is not {count} comma-separated numbers", path=path)
        return values

    size = numbers("d2p.input_size", 2)
    filled = replace(
        opts,
        input_size=opts.input_size or (tuple(int(v) for v in size) if size else None),
        mean=opts.mean or numbers("d2p.mean", 3) or IMAGENET_MEAN,
        std=opts.std or numbers("d2p.std", 3) or IMAGENET_STD,
        output=opts.output or meta.get("d2p.output") or "metric",
    )
    filled.check()
    return filled


class OnnxDepthModel:
    """image (H x W x 3 uint8 RGB) -> depth at the model's output size, through onnxruntime."""

    def __init__(self, path: Path, opts: DepthModelOptions):

        self.path = require_regular_file(Path(path), "depth model")
        providers = (
            ("CUDAExecutionProvider", "CPUExecutionProvider") if opts.device == "cuda" else ("CPUExecutionProvider",)
        )
        try:
            self.session = session(self.path, providers)
        except Exception as exc:  # noqa: BLE001 - onnxruntime's own exception types
            raise InputError(
                f"cannot be loaded as an ONNX model ({str(exc).splitlines()[0][:200]})",
                path=self.path,
                hint="export the model with torch.onnx.export (docs/eval.md)",
            ) from None
        self.device = device_in_use(providers)
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise InputError(
                f"has {len(inputs)} inputs of shapes {[i.shape for i in inputs]}; a depth model takes "
                "one image tensor (1, 3, H, W)",
                path=self.path,
            )
        self.input_name = inputs[0].name
        fixed = inputs[0].shape[2:]
        meta = self.session.get_modelmeta().custom_metadata_map or {}
        self.opts = _metadata_options(meta, opts, self.path)
        if self.opts.input_size is None and all(isinstance(v, int) and v > 0 for v in fixed):
            self.opts = replace(self.opts, input_size=(int(fixed[1]), int(fixed[0])))

    def key(self) -> str:
        options = {k: v for k, v in asdict(self.opts).items() if k != "device"}
        return hashlib.sha256(json.dumps([sha256_file(self.path), options, self.device]).encode()).hexdigest()[:16]

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        import cv2

        h, w = rgb.shape[:2]
        size = self.opts.input_size or (w, h)
        resized = rgb if size == (w, h) else cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        x = (resized.astype(np.float32) / 255.0 - np.float32(self.opts.mean)) / np.float32(self.opts.std)
        tensor = np.ascontiguousarray(x.transpose(2, 0, 1)[None], dtype=np.float32)
        try:
            out = self.session.run(None, {self.input_name: tensor})[0]
        except Exception as exc:  # noqa: BLE001 - onnxruntime's own exception types
            raise InputError(
                f"failed on a {size[0]}x{size[1]} image ({str(exc).splitlines()[0][:200]})",
                path=self.path,
                hint="give the model's input size with --depth-input-size",
            ) from None
        return np.asarray(out)


def _as_map(out: np.ndarray, source: str) -> np.ndarray:
    squeezed = np.asarray(out)
    while squeezed.ndim > 2 and squeezed.shape[0] == 1:
        squeezed = squeezed[0]
    if squeezed.ndim != 2 or min(squeezed.shape) < 2 or not np.issubdtype(squeezed.dtype, np.number):
        raise InputError(
            f"gives an output of shape {tuple(np.shape(out))} ({np.asarray(out).dtype}); a depth map is "
            "(1, 1, H, W), (1, H, W) or (H, W) of numbers",
            path=source,
        )
    return squeezed.astype(np.float64)


def _to_depth(depth: np.ndarray, size: tuple[int, int], output: str) -> np.ndarray:
    """The map at the image's size, as depth (a disparity inverted); float32 with NaN where unusable."""
    import cv2

    w, h = size
    if depth.shape != (h, w):
        depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_LINEAR)
    if output == "disparity":
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(depth > 0, 1.0 / depth, np.nan)
    return depth.astype(np.float32)


def depth_folder(
    scenes: list[EvalScene], model, out: Path, *, name: str, key: str | None, output: str = "metric"
) -> DepthMethod:
    """Every image of the scenes' pairs through `model` (rgb -> depth), written as a depth
    folder under OUT/depth/; with a key, maps already there are reused (the same model file
    and options)."""
    import cv2

    folder = claim_output_dir(out) / "depth" / (f"{name}-{key}" if key else f"{name}-callable")
    todo = []
    for scene in scenes:
        for image in sorted({n for pair in scene.pairs for n in pair}):
            target = folder / scene.name / f"{Path(image).stem}.npy"
            if key is None or not target.is_file():
                todo.append((scene, image, target))
    reused = sum(len({n for p in s.pairs for n in p}) for s in scenes) - len(todo)
    log.info("depth model %s: %d images to run, %d reused from %s", name, len(todo), reused, folder)
    with progress_bar(desc=f"depth {name}", total=len(todo), unit="image") as bar:
        for scene, image, target in todo:
            path = scene.root / "images" / image
            bgr = cv2.imread(str(require_regular_file(path, "image")), cv2.IMREAD_COLOR)
            if bgr is None:
                raise InputError("cannot be read as an image", path=path)
            raw = model(np.ascontiguousarray(bgr[..., ::-1]))
            depth = _to_depth(_as_map(raw, getattr(model, "path", name)), scene.images[image].size, output)
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_suffix(".tmp.npy")
            np.save(tmp, depth)
            tmp.replace(target)
            bar.update(1)
    return DepthMethod(name, folder)


def onnx_depth_method(scenes: list[EvalScene], path: Path, opts: DepthModelOptions, out: Path) -> DepthMethod:
    opts.check()
    model = OnnxDepthModel(path, opts)
    log.info(
        "depth model %s on %s: input %s, output %s",
        Path(path).name,
        model.device,
        "the image's size" if model.opts.input_size is None else "x".join(map(str, model.opts.input_size)),
        model.opts.output,
    )
    return depth_folder(scenes, model, out, name=Path(path).stem, key=model.key(), output=model.opts.output)


def callable_depth_method(
    scenes: list[EvalScene], fn: Callable[[np.ndarray], np.ndarray], out: Path, *, name: str, output: str = "metric"
) -> DepthMethod:
    if output not in OUTPUT_KINDS:
        raise InputError(f"unknown depth output kind {output!r}", hint=", ".join(OUTPUT_KINDS))
    return depth_folder(scenes, fn, out, name=name, key=None, output=output)
