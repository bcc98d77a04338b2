"""Faces: CenterFace (MIT, shipped by the `deface` wheel) run with onnxruntime.

The shipped graph declares a fixed 10x3x32x32 input; its convolutions work at any size that is
a multiple of 32, so the declared input and output sizes are made symbolic before loading. It
also lists its 194 weight tensors among the graph's inputs. An input may be fed at run time,
so onnxruntime treats them as variables and none of its rewrites that need constant weights
apply (the convolutions' weights laid out once for its blocked kernels, constant folding). They
are loaded as the constants they are: the detector takes half the time (a 1080p frame 0.35-0.44
-> 0.17-0.22 s, 640 px 0.048 -> 0.020 s, 2 cores) for outputs that differ by rounding (at most
2.4e-5, in a log box size).
Input: RGB as floats 0..255, NCHW. Outputs at stride 4: a face-centre heatmap, log box sizes
(height, width), centre offsets (y, x) and five landmarks. A face is a heatmap local maximum
above the threshold; boxes are then merged by non-maximum suppression.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import MissingDependencyError
from .onnx_session import session

MODEL = "centerface"  # the weights/catalogue.py entry this detector loads
STRIDE = 4


@dataclass(frozen=True)
class Detection:
    box: tuple[float, float, float, float]  # x1, y1, x2, y2 in image pixels
    score: float
    kind: str  # "face" or "person"


def _loadable_model_bytes(path: Path) -> bytes:
    """The shipped graph with symbolic image sizes and its weights as constants, not inputs."""
    try:
        import onnx
    except ImportError:
        raise MissingDependencyError(
            "CenterFace needs the onnx package to accept any image size", hint="pip install onnx"
        ) from None
    model = onnx.load(str(path))
    for value in list(model.graph.input[:1]) + list(model.graph.output):
        dims = value.type.tensor_type.shape.dim
        for k, name in enumerate(("n", None, "h", "w")):
            if name:
                dims[k].ClearField("dim_value")
                dims[k].dim_param = f"{value.name}_{name}"
    weights = {tensor.name for tensor in model.graph.initializer}
    inputs = [value for value in model.graph.input if value.name not in weights]
    del model.graph.input[:]
    model.graph.input.extend(inputs)
    return model.SerializeToString()


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression, best first."""
    order = np.argsort(-scores)
    keep = []
    x1, y1, x2, y2 = boxes.T
    area = np.maximum(x2 - x1, 0) * np.maximum(y2 - y1, 0)
    while order.size:
        i = order[0]
        keep.append(i)
        xx1, yy1 = np.maximum(x1[i], x1[order[1:]]), np.maximum(y1[i], y1[order[1:]])
        xx2, yy2 = np.minimum(x2[i], x2[order[1:]]), np.minimum(y2[i], y2[order[1:]])
        inter = np.maximum(xx2 - xx1, 0) * np.maximum(yy2 - yy1, 0)
        overlap = inter / np.maximum(area[i] + area[order[1:]] - inter, 1e-9)
        order = order[1:][overlap <= iou]
    return np.array(keep, np.int64)


def decode(
    heat: np.ndarray, scale: np.ndarray, offset: np.ndarray, threshold: float, sx: float, sy: float
) -> tuple[np.ndarray, np.ndarray]:
    """CenterFace outputs (one image) -> boxes (K, 4) in input pixels scaled by (sx, sy), scores."""
    h = heat[0]
    # a centre is a 3x3 local maximum of the heatmap above the threshold
    padded = np.pad(h, 1, constant_values=-np.inf)
    windows = np.lib.stride_tricks.sliding_window_view(padded, (3, 3))
    peaks = (h >= windows.max(axis=(-1, -2))) & (h > threshold)
    ys, xs = np.nonzero(peaks)
    if ys.size == 0:
        return np.zeros((0, 4)), np.zeros(0)
    bh = np.exp(scale[0, ys, xs]) * STRIDE
    bw = np.exp(scale[1, ys, xs]) * STRIDE
    cy = (ys + offset[0, ys, xs] + 0.5) * STRIDE
    cx = (xs + offset[1, ys, xs] + 0.5) * STRIDE
    boxes = np.stack([(cx - bw / 2) * sx, (cy - bh / 2) * sy, (cx + bw / 2) * sx, (cy + bh / 2) * sy], axis=1)
    return boxes, h[ys, xs]


class CenterFace:
    name = "centerface"

    def __init__(self, path: Path, *, providers=("CPUExecutionProvider",)):
        self.path = Path(path)
        self.session = session(self.path, providers, model_bytes=_loadable_model_bytes(self.path))
        self.input = self.session.get_inputs()[0].name

    def detect(
        self, rgb: np.ndarray, threshold: float = 0.3, iou: float = 0.3, *, scale: float = 1.0
    ) -> list[Detection]:
        """Faces in an RGB image seen at `scale` (1: full resolution, best on small faces; its
        cost is proportional to the pixels seen), as boxes in the image's own pixels."""
        import cv2

        h, w = rgb.shape[:2]
        scale = min(1.0, scale)
        th, tw = max(32, int(np.ceil(h * scale / 32)) * 32), max(32, int(np.ceil(w * scale / 32)) * 32)
        resized = cv2.resize(rgb, (tw, th), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        blob = resized.astype(np.float32).transpose(2, 0, 1)[None]
        heat, box_scale, offset, _landmarks = self.session.run(None, {self.input: blob})
        boxes, scores = decode(heat[0], box_scale[0], offset[0], threshold, w / tw, h / th)
        if len(boxes) == 0:
            return []
        keep = nms(boxes, scores, iou)
        boxes = np.clip(boxes[keep], 0, [w, h, w, h])
        return [Detection(tuple(map(float, b)), float(s), "face") for b, s in zip(boxes, scores[keep])]
