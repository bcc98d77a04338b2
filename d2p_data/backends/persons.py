"""Whole persons: YOLOv5s-seg instance segmentation (COCO class 0) run with onnxruntime.

The exported graph (d2p_data/model_setup/yolo_export.py) takes any input size that is a multiple of
32. An image is letterboxed to a long side of `size` (grey 114 padding to the next multiple of
32), RGB / 255, NCHW. `output0` rows are [cx, cy, w, h, objectness, 80 class scores, 32 mask
coefficients] in letterboxed pixels; `output1` holds 32 prototype masks at 1/4 resolution. A
person's score is objectness x p(person); its mask is sigmoid(coefficients · prototypes),
cut to its box, brought back to image pixels and thresholded at 0.5. Running two sizes and
taking the union catches both distant people (large size) and close ones (small size).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .faces import nms
from .onnx_session import session

MODEL = "yolov5s-seg"  # the weights/catalogue.py entry this detector loads
PAD_VALUE = 114
STRIDE = 32


@dataclass(frozen=True)
class Person:
    box: tuple[int, int, int, int]  # x1, y1, x2, y2 in image pixels (exclusive end)
    score: float
    mask: np.ndarray  # bool, the box's region of the image
    size: int  # the inference size that found it


def letterbox(rgb: np.ndarray, size: int) -> tuple[np.ndarray, float, tuple[int, int]]:
    import cv2

    h, w = rgb.shape[:2]
    r = size / max(h, w)
    nh, nw = max(1, round(h * r)), max(1, round(w * r))
    th, tw = int(np.ceil(nh / STRIDE)) * STRIDE, int(np.ceil(nw / STRIDE)) * STRIDE
    top, left = (th - nh) // 2, (tw - nw) // 2
    canvas = np.full((th, tw, 3), PAD_VALUE, np.uint8)
    canvas[top : top + nh, left : left + nw] = cv2.resize(
        rgb, (nw, nh), interpolation=cv2.INTER_AREA if r < 1 else cv2.INTER_LINEAR
    )
    return canvas, r, (left, top)


def _image_box(box: np.ndarray, r: float, pad: tuple[int, int], shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """A letterboxed box back in image pixels: the whole pixels it touches, clipped to the image."""
    left, top = pad
    h, w = shape
    x1, y1, x2, y2 = (box - [left, top, left, top]) / r
    return int(max(0, np.floor(x1))), int(max(0, np.floor(y1))), int(min(w, np.ceil(x2))), int(min(h, np.ceil(y2)))


class YoloSeg:
    name = "yolov5s-seg"

    def __init__(self, path: Path, providers=("CPUExecutionProvider",)):
        self.path = Path(path)
        self.session = session(self.path, providers)

    def detect(self, rgb: np.ndarray, size: int, threshold: float = 0.25, iou: float = 0.5) -> list[Person]:
        return self.detect_with_candidates(rgb, size, threshold, threshold, iou)[0]

    def detect_with_candidates(
        self, rgb: np.ndarray, size: int, threshold: float, candidate_threshold: float, iou: float = 0.5
    ) -> tuple[list[Person], list[tuple[int, int, int, int]]]:
        """Persons scoring above `threshold` with their masks, and the boxes (image pixels) of the
        weaker candidates above `candidate_threshold`, after one NMS over both (a strong box
        suppresses the weak ones on it). Candidates get no mask: only where they are matters."""
        h, w = rgb.shape[:2]
        canvas, r, (left, top) = letterbox(rgb, size)
        blob = (canvas.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
        pred, proto = self.session.run(["output0", "output1"], {"images": blob})
        pred, proto = pred[0], proto[0]
        score = pred[:, 4] * pred[:, 5]
        keep = score > min(threshold, candidate_threshold)
        pred, score = pred[keep], score[keep]
        if pred.shape[0] == 0:
            return [], []
        cx, cy, bw, bh = pred[:, 0], pred[:, 1], pred[:, 2], pred[:, 3]
        boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
        order = nms(boxes, score, iou)
        strong = order[score[order] > threshold]
        candidates = [
            b
            for b in (_image_box(box, r, (left, top), (h, w)) for box in boxes[order[score[order] <= threshold]])
            if b[2] > b[0] and b[3] > b[1]
        ]
        return self._with_masks(
            boxes[strong], score[strong], pred[strong, 85:117], proto, r, (left, top), (h, w), size
        ), candidates

    @staticmethod
    def _with_masks(
        boxes: np.ndarray,
        score: np.ndarray,
        coef: np.ndarray,
        proto: np.ndarray,
        r: float,
        pad: tuple[int, int],
        shape: tuple[int, int],
        size: int,
    ) -> list[Person]:
        import cv2

        if len(boxes) == 0:
            return []
        left, top = pad
        ph, pw = proto.shape[1:]
        logits = coef @ proto.reshape(32, -1)
        masks = (1.0 / (1.0 + np.exp(-logits))).reshape(-1, ph, pw)
        people = []
        for box, s, m in zip(boxes, score, masks):
            ix1, iy1, ix2, iy2 = _image_box(box, r, pad, shape)
            if ix2 <= ix1 or iy2 <= iy1:
                continue
            # the prototype region of this box, upsampled to the box in image pixels
            px1, py1 = (ix1 * r + left) / 4.0, (iy1 * r + top) / 4.0
            px2, py2 = (ix2 * r + left) / 4.0, (iy2 * r + top) / 4.0
            bw_px, bh_px = ix2 - ix1, iy2 - iy1
            # affine map from output (box) pixels to prototype coordinates, centre-aligned
            sx, sy = (px2 - px1) / bw_px, (py2 - py1) / bh_px
            M = np.array([[sx, 0, px1 + 0.5 * sx - 0.5], [0, sy, py1 + 0.5 * sy - 0.5]], np.float64)
            crop = cv2.warpAffine(
                m.astype(np.float32),
                M,
                (bw_px, bh_px),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REPLICATE,
            )
            mask = crop > 0.5
            if mask.any():
                people.append(Person((ix1, iy1, ix2, iy2), float(s), mask, size))
        return people
