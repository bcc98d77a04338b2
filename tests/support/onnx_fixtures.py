"""Tiny ONNX graphs with the real models' input/output signatures (COLMAP's contract), built with
onnx.helper, so pre/post-processing, coordinate conventions and database writing are tested
exactly, without the networks.

* `aliked_graph`: finds the brightest pixel of the padded input and reports it as ALIKED would
  (normalised align-corners coordinates), plus a point at the padded bottom-right corner and a
  low-score point at the centre; 4-D descriptors that encode the peak's position.
* `lightglue_graph`: matches each keypoint of image 0 to the nearest keypoint of image 1 and
  scores it exp(-distance), but only when both image sizes are the expected (w, h).
* `lightglue_bundle`: the adaptive per-stage graphs. Descriptor columns drive the host loop:
  column 0 is a point's confidence, column 1 its matchability, columns 2-3 an identity code that
  the assignment matches by; the stage-i assignment scales its scores by (i + 1) / 10, so a test
  can read off which layer's assignment was used.
"""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import onnx
from onnx import TensorProto as T
from onnx import helper as h
from onnx import numpy_helper

OPSET = [h.make_opsetid("", 18)]


def _const(name: str, value) -> onnx.NodeProto:
    return h.make_node("Constant", [], [name], value=numpy_helper.from_array(np.asarray(value), name))


def _model(nodes, inputs, outputs) -> bytes:
    graph = h.make_graph(nodes, "tiny", inputs, outputs)
    model = h.make_model(graph, opset_imports=OPSET)
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def aliked_graph(descriptor_dim: int = 4) -> bytes:
    f32, i64 = np.float32, np.int64
    nodes = [
        _const("axes1", np.array([1], i64)),
        _const("flat", np.array([1, -1], i64)),
        h.make_node("ReduceSum", ["image", "axes1"], ["gray"], keepdims=0),  # [1, H, W]
        h.make_node("Reshape", ["gray", "flat"], ["gray_flat"]),
        h.make_node("ArgMax", ["gray_flat"], ["index"], axis=1, keepdims=0),  # [1]
        h.make_node("Shape", ["image"], ["shape"]),
        _const("i2", np.array([2], i64)),
        _const("i3", np.array([3], i64)),
        h.make_node("Gather", ["shape", "i2"], ["H"]),
        h.make_node("Gather", ["shape", "i3"], ["W"]),
        h.make_node("Div", ["index", "W"], ["iy"]),
        h.make_node("Mul", ["iy", "W"], ["iyW"]),
        h.make_node("Sub", ["index", "iyW"], ["ix"]),
        h.make_node("Cast", ["ix"], ["fx"], to=T.FLOAT),
        h.make_node("Cast", ["iy"], ["fy"], to=T.FLOAT),
        h.make_node("Cast", ["W"], ["fW"], to=T.FLOAT),
        h.make_node("Cast", ["H"], ["fH"], to=T.FLOAT),
        _const("one", np.array([1.0], f32)),
        _const("two", np.array([2.0], f32)),
        h.make_node("Sub", ["fW", "one"], ["W1"]),
        h.make_node("Sub", ["fH", "one"], ["H1"]),
        h.make_node("Div", ["fx", "W1"], ["nx0"]),
        h.make_node("Mul", ["nx0", "two"], ["nx1"]),
        h.make_node("Sub", ["nx1", "one"], ["nx"]),
        h.make_node("Div", ["fy", "H1"], ["ny0"]),
        h.make_node("Mul", ["ny0", "two"], ["ny1"]),
        h.make_node("Sub", ["ny1", "one"], ["ny"]),
        h.make_node("Concat", ["nx", "ny"], ["peak"], axis=0),  # [2]
        _const("corner", np.array([1.0, 1.0], f32)),
        _const("centre", np.array([0.0, 0.0], f32)),
        h.make_node("Concat", ["peak", "corner", "centre"], ["kp_flat"], axis=0),
        _const("kp_shape", np.array([1, 3, 2], i64)),
        h.make_node("Reshape", ["kp_flat", "kp_shape"], ["keypoints"]),
        # descriptors: (fx, fy, 0, ...) for the peak, zeros for the other two
        _const("zeros_d", np.zeros(descriptor_dim - 2, f32)),
        _const("zeros_2d", np.zeros(2 * descriptor_dim, f32)),
        h.make_node("Concat", ["fx", "fy", "zeros_d", "zeros_2d"], ["desc_flat"], axis=0),
        _const("desc_shape", np.array([1, 3, descriptor_dim], i64)),
        h.make_node("Reshape", ["desc_flat", "desc_shape"], ["descriptors"]),
        _const("scores", np.array([[0.9, 0.9, 0.05]], f32)),
    ]
    inputs = [
        h.make_tensor_value_info("image", T.FLOAT, [1, 3, "h", "w"]),
        h.make_tensor_value_info("max_keypoints", T.INT64, []),
        h.make_tensor_value_info("min_score", T.FLOAT, []),
    ]
    outputs = [
        h.make_tensor_value_info("keypoints", T.FLOAT, [1, "k", 2]),
        h.make_tensor_value_info("descriptors", T.FLOAT, [1, "k", descriptor_dim]),
        h.make_tensor_value_info("scores", T.FLOAT, [1, "k"]),
    ]
    return _model(nodes, inputs, outputs)


def _nearest_nodes(a: str, b: str, prefix: str) -> list:
    """[1, M, 2] and [1, N, 2] -> {prefix}index [M] (nearest in b) and {prefix}dist [M]."""
    return [
        _const(prefix + "ax2", np.array([2], np.int64)),
        _const(prefix + "ax1", np.array([1], np.int64)),
        _const(prefix + "ax0", np.array([0], np.int64)),
        _const(prefix + "ax_1", np.array([-1], np.int64)),
        h.make_node("Unsqueeze", [a, prefix + "ax2"], [prefix + "a4"]),  # [1, M, 1, 2]
        h.make_node("Unsqueeze", [b, prefix + "ax1"], [prefix + "b4"]),  # [1, 1, N, 2]
        h.make_node("Sub", [prefix + "a4", prefix + "b4"], [prefix + "diff"]),
        h.make_node("Mul", [prefix + "diff", prefix + "diff"], [prefix + "sq"]),
        h.make_node("ReduceSum", [prefix + "sq", prefix + "ax_1"], [prefix + "d2"], keepdims=0),  # [1, M, N]
        h.make_node("ArgMin", [prefix + "d2"], [prefix + "argmin"], axis=2, keepdims=0),  # [1, M]
        h.make_node("ReduceMin", [prefix + "d2", prefix + "ax2"], [prefix + "min"], keepdims=0),
        h.make_node("Squeeze", [prefix + "argmin", prefix + "ax0"], [prefix + "index"]),
        h.make_node("Squeeze", [prefix + "min", prefix + "ax0"], [prefix + "mind2"]),
        h.make_node("Sqrt", [prefix + "mind2"], [prefix + "dist"]),
    ]


def lightglue_graph(expected_size0=(640, 480), expected_size1=(640, 480)) -> bytes:
    f32 = np.float32
    nodes = _nearest_nodes("kpts0", "kpts1", "n_") + [
        h.make_node("Neg", ["n_dist"], ["neg"]),
        h.make_node("Exp", ["neg"], ["raw_scores"]),
        _const("want0", np.array([expected_size0], f32)),
        _const("want1", np.array([expected_size1], f32)),
        h.make_node("Equal", ["image_size0", "want0"], ["eq0"]),
        h.make_node("Equal", ["image_size1", "want1"], ["eq1"]),
        h.make_node("Cast", ["eq0"], ["ok0"], to=T.FLOAT),
        h.make_node("Cast", ["eq1"], ["ok1"], to=T.FLOAT),
        h.make_node("ReduceMin", ["ok0"], ["all0"], keepdims=0),
        h.make_node("ReduceMin", ["ok1"], ["all1"], keepdims=0),
        h.make_node("Mul", ["all0", "all1"], ["ok"]),
        h.make_node("Mul", ["raw_scores", "ok"], ["mscores0"]),
        h.make_node("Identity", ["n_index"], ["matches0"]),
    ]
    inputs = [h.make_tensor_value_info(n, T.FLOAT, [1, d, 2]) for n, d in (("kpts0", "m"), ("kpts1", "n"))]
    inputs += [h.make_tensor_value_info(n, T.FLOAT, [1, d, 4]) for n, d in (("desc0", "m"), ("desc1", "n"))]
    inputs += [h.make_tensor_value_info(n, T.FLOAT, [1, 2]) for n in ("image_size0", "image_size1")]
    outputs = [
        h.make_tensor_value_info("matches0", T.INT64, ["m"]),
        h.make_tensor_value_info("mscores0", T.FLOAT, ["m"]),
    ]
    return _model(nodes, inputs, outputs)


def _column(src: str, col: int, out: str) -> list:
    return [
        _const(out + "_i", np.array(col, np.int64)),
        h.make_node("Gather", [src, out + "_i"], [out + "_b"], axis=2),  # [1, N]
        _const(out + "_ax", np.array([0], np.int64)),
        h.make_node("Squeeze", [out + "_b", out + "_ax"], [out]),
    ]


def _bundle_graphs(layers: int) -> dict[str, bytes]:
    desc = [h.make_tensor_value_info(n, T.FLOAT, [1, d, 4]) for n, d in (("desc0", "m"), ("desc1", "n"))]
    enc = [h.make_tensor_value_info(n, T.FLOAT, [1, 1, 1, d, 2]) for n, d in (("encoding0", "m"), ("encoding1", "n"))]
    graphs = {
        "encoder.onnx": _model(
            [
                _const("shape", np.array([1, 1, 1, -1, 2], np.int64)),
                h.make_node("Identity", ["desc"], ["desc_out"]),
                h.make_node("Reshape", ["kpts", "shape"], ["encoding"]),
            ],
            [
                h.make_tensor_value_info("kpts", T.FLOAT, [1, "m", 2]),
                h.make_tensor_value_info("desc", T.FLOAT, [1, "m", 4]),
                h.make_tensor_value_info("image_size", T.FLOAT, [1, 2]),
            ],
            [
                h.make_tensor_value_info("desc_out", T.FLOAT, [1, "m", 4]),
                h.make_tensor_value_info("encoding", T.FLOAT, [1, 1, 1, "m", 2]),
            ],
        )
    }
    for i in range(layers):
        nodes = [h.make_node("Identity", ["desc0"], ["desc0_out"]), h.make_node("Identity", ["desc1"], ["desc1_out"])]
        outputs = [
            h.make_tensor_value_info("desc0_out", T.FLOAT, [1, "m", 4]),
            h.make_tensor_value_info("desc1_out", T.FLOAT, [1, "n", 4]),
        ]
        if i < layers - 1:
            nodes += _column("desc0", 0, "confidence0") + _column("desc1", 0, "confidence1")
            nodes += _column("desc0", 1, "matchability0") + _column("desc1", 1, "matchability1")
            outputs += [
                h.make_tensor_value_info(n, T.FLOAT, [d])
                for n, d in (("confidence0", "m"), ("confidence1", "n"), ("matchability0", "m"), ("matchability1", "n"))
            ]
        # encodings pass through unused, as graph inputs they must be consumed by no node
        graphs[f"layer{i}.onnx"] = _model(nodes, desc + enc, outputs)
        code_nodes = [
            _const("start", np.array([2], np.int64)),
            _const("end", np.array([4], np.int64)),
            _const("axis", np.array([2], np.int64)),
            h.make_node("Slice", ["desc0", "start", "end", "axis"], ["code0"]),
            h.make_node("Slice", ["desc1", "start", "end", "axis"], ["code1"]),
        ]
        graphs[f"assign{i}.onnx"] = _model(
            code_nodes
            + _nearest_nodes("code0", "code1", "n_")
            + [
                h.make_node("Neg", ["n_dist"], ["neg"]),
                h.make_node("Exp", ["neg"], ["raw"]),
                _const("layer_scale", np.array(0.1 * (i + 1), np.float32)),
                h.make_node("Mul", ["raw", "layer_scale"], ["mscores0"]),
                h.make_node("Identity", ["n_index"], ["matches0"]),
            ],
            desc,
            [
                h.make_tensor_value_info("matches0", T.INT64, ["m"]),
                h.make_tensor_value_info("mscores0", T.FLOAT, ["m"]),
            ],
        )
    return graphs


def lightglue_bundle(layers: int = 9) -> bytes:
    import math

    manifest = {
        "format": "d2p-lightglue-adaptive/1",
        "layers": layers,
        "confidence_thresholds": [0.8 + 0.1 * math.exp(-4.0 * i / layers) for i in range(layers)],
        "depth_confidence": 0.95,
        "width_confidence": 0.99,
        "inputs": ["kpts0", "kpts1", "desc0", "desc1", "image_size0", "image_size1"],
        "outputs": ["matches0", "mscores0"],
    }
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as zf:
        zf.writestr("manifest.json", json.dumps(manifest))
        for name, data in _bundle_graphs(layers).items():
            zf.writestr(name, data)
    return buffer.getvalue()
