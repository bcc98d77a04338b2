"""LightGlue inference with onnxruntime: one fixed-depth graph, or the adaptive per-stage graphs.

A fixed-depth `.onnx` (COLMAP's `aliked-lightglue.onnx`, or our export of it) runs all nine
layers. The adaptive bundle (`aliked-lightglue-adaptive.zip`: encoder, layer i, assignment i and
a manifest) lets the host replay LightGlue's own control flow: after each layer, stop when more
than 95 % of the points are confident, and drop points that are confidently unmatchable. On a
CPU that is 2-3x faster and gives the reference implementation's adaptive matches exactly.

Conventions (COLMAP's): keypoints in pixels with the centre of the first pixel at 0, image
sizes (w, h) of the unpadded images; a match is kept when mutual and its score > min_score.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .onnx_session import session


@dataclass(frozen=True)
class MatchResult:
    matches: np.ndarray  # [K, 2] int: indices into keypoints0, keypoints1
    scores: np.ndarray  # [K] float32
    stop_layer: int  # layers run (9 for the fixed-depth graph)


def _session(model: bytes | Path, threads: int, providers: tuple[str, ...]):
    if isinstance(model, bytes):
        return session(None, providers=providers, model_bytes=model, threads=threads)
    return session(model, providers=providers, threads=threads)


class LightGlueRunner:
    def __init__(
        self,
        path: Path,
        *,
        adaptive: bool = True,
        threads: int = -1,
        providers: tuple[str, ...] = ("CPUExecutionProvider",),
    ) -> None:
        path = Path(path)
        self.path = path
        self.bundle = zipfile.is_zipfile(path)
        self.adaptive = adaptive and self.bundle
        if self.bundle:
            with zipfile.ZipFile(path) as zf:
                names = set(zf.namelist())
                if "manifest.json" not in names:
                    raise InputError("is a zip without manifest.json, not a LightGlue bundle", path=path)
                self.manifest = json.loads(zf.read("manifest.json"))
                absent = [
                    k
                    for k in ("layers", "confidence_thresholds", "depth_confidence", "width_confidence")
                    if k not in self.manifest
                ]
                if absent:
                    raise InputError(
                        f"LightGlue bundle manifest lacks {absent}",
                        path=path,
                        hint="export it again: d2p-data models export aliked-lightglue-adaptive",
                    )
                layers = self.manifest["layers"]
                wanted = (
                    ["encoder.onnx"]
                    + [f"layer{i}.onnx" for i in range(layers)]
                    + [f"assign{i}.onnx" for i in range(layers)]
                )
                missing = [n for n in wanted if n not in names]
                if missing:
                    raise InputError(f"LightGlue bundle lacks {missing}", path=path)
                # Sessions for every stage up front: creating one costs ~0.1 s, a pair ~1 s.
                self.encoder = _session(zf.read("encoder.onnx"), threads, providers)
                self.layers = [_session(zf.read(f"layer{i}.onnx"), threads, providers) for i in range(layers)]
                self.assign = [_session(zf.read(f"assign{i}.onnx"), threads, providers) for i in range(layers)]
            # LightGlue's stopping and pruning settings, written by the exporter from the model code
            self.thresholds = self.manifest["confidence_thresholds"]
            self.depth_confidence = self.manifest["depth_confidence"]
            self.width_confidence = self.manifest["width_confidence"]
        else:
            self.graph = _session(path, threads, providers)

    @property
    def descriptor_dim(self) -> int:
        """The descriptor size the graphs declare (128 for ALIKED)."""
        inputs = (self.encoder if self.bundle else self.graph).get_inputs()
        dim = next(i for i in inputs if i.name in ("desc", "desc0")).shape[-1]
        return dim if isinstance(dim, int) else 128

    def match(
        self,
        kpts0: np.ndarray,
        kpts1: np.ndarray,
        desc0: np.ndarray,
        desc1: np.ndarray,
        size0: tuple[int, int],
        size1: tuple[int, int],
        min_score: float = 0.1,
    ) -> MatchResult:
        """Match two keypoint sets ([N, 2] pixel centres at integers, [N, D] descriptors)."""
        if len(kpts0) < 2 or len(kpts1) < 2:  # the graphs need two points a side (COLMAP skips empty ones)
            return MatchResult(np.zeros((0, 2), np.int64), np.zeros(0, np.float32), 0)
        k0, k1 = np.asarray(kpts0, np.float32)[None], np.asarray(kpts1, np.float32)[None]
        d0, d1 = np.asarray(desc0, np.float32)[None], np.asarray(desc1, np.float32)[None]
        s0, s1 = np.array([size0], np.float32), np.array([size1], np.float32)
        if not self.bundle:
            matches0, scores0 = self.graph.run(
                ["matches0", "mscores0"],
                {"kpts0": k0, "kpts1": k1, "desc0": d0, "desc1": d1, "image_size0": s0, "image_size1": s1},
            )
            stop = 9
        else:
            matches0, scores0, stop = self._adaptive(k0, k1, d0, d1, s0, s1)
        matches0 = matches0.astype(np.int64).reshape(-1)
        scores0 = scores0.astype(np.float32).reshape(-1)
        keep = (matches0 >= 0) & (scores0 > min_score)
        index0 = np.nonzero(keep)[0]
        return MatchResult(np.stack([index0, matches0[index0]], axis=1), scores0[index0], stop)

    def _adaptive(self, k0, k1, d0, d1, s0, s1):
        m, n = k0.shape[1], k1.shape[1]
        x0, e0 = self.encoder.run(None, {"kpts": k0, "desc": d0, "image_size": s0})
        x1, e1 = self.encoder.run(None, {"kpts": k1, "desc": d1, "image_size": s1})
        ind0, ind1 = np.arange(m), np.arange(n)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            out = layer.run(None, {"desc0": x0, "desc1": x1, "encoding0": e0, "encoding1": e1})
            x0, x1 = out[0], out[1]
            if i == last or not self.adaptive:
                continue
            c0, c1, match0, match1 = out[2:]
            threshold = self.thresholds[i]
            # LightGlue counts unconfident points against the original m + n, pruned or not.
            if 1.0 - ((c0 < threshold).sum() + (c1 < threshold).sum()) / (m + n) > self.depth_confidence:
                break
            keep0 = np.nonzero((match0 > 1 - self.width_confidence) | (c0 <= threshold))[0]
            keep1 = np.nonzero((match1 > 1 - self.width_confidence) | (c1 <= threshold))[0]
            if len(keep0) < 2 or len(keep1) < 2:
                return np.full(m, -1), np.zeros(m, np.float32), i + 1
            ind0, ind1 = ind0[keep0], ind1[keep1]
            x0, x1 = x0[:, keep0], x1[:, keep1]
            e0, e1 = e0[..., keep0, :], e1[..., keep1, :]
        sub0, sub_scores = self.assign[i].run(None, {"desc0": x0, "desc1": x1})
        matches0 = np.full(m, -1, np.int64)
        scores0 = np.zeros(m, np.float32)
        matches0[ind0] = np.where(sub0 >= 0, ind1[np.clip(sub0, 0, None)], -1)
        scores0[ind0] = sub_scores
        return matches0, scores0, i + 1
