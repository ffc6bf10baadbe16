"""ONNX graphs of dlib's face networks, built from the parsed ``.dat`` files.

* :func:`build_embedding_model` -- ResNet (``dlib_face_recognition_resnet_model_v1``):
  input ``chips`` uint8 [N,150,150,3] (RGB, HWC, as ``dlib.get_face_chip(img, shape, 150,
  0.25)`` returns), output ``embeddings`` float32 [N,128].
* :func:`build_detector_model` -- MMOD CNN (``mmod_human_face_detector``) as a fully
  convolutional graph: input ``image`` float32 [B,3,H,W] (NCHW, *already normalised*,
  i.e. ``(pixel - mean_rgb) / 256`` with 0 = background, normally the tiled pyramid canvas),
  output ``scores`` float32 [B, n_windows, H', W'].
* :func:`build_pyramid_model` -- dlib's tiled image pyramid for one fixed image size, to be
  merged in front of the detector graph.

Everything the runners (:mod:`activeface.server.onnx.runtime`) need -- mean colours,
detector windows, NMS thresholds, pyramid settings, output->input coordinate mapping -- is
stored as JSON in the model's ``metadata_props`` under :data:`META_KEY`, so an exported
``.onnx`` file is self contained.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import onnx
from numpy.typing import NDArray
from onnx import TensorProto, helper, numpy_helper

from activeface.server.onnx.dlib_layers import (
    AddPrevLayer,
    AffineLayer,
    ConvLayer,
    DlibNet,
    FcLayer,
    InputRgbImagePyramid,
    InputRgbImageSized,
    Layer,
    LossMmod,
    PoolLayer,
    ReluLayer,
    SkipLayer,
    TagLayer,
)
from activeface.server.onnx.pyramid import (
    Rect,
    clamp_level_range,
    pyramid_layout,
    pyramid_level_sizes,
)

__all__ = [
    "EMBEDDING_KIND",
    "META_KEY",
    "OPSET",
    "MmodMetadata",
    "build_detector_model",
    "build_embedding_model",
    "build_pyramid_model",
    "read_metadata",
]

OPSET = 17
#: ``metadata_props`` key of the JSON metadata of the embedding and detector models.
META_KEY = "activeface.dlib"
#: ``metadata_props`` key of the pyramid graph (a different key, so that merging the
#: pyramid in front of the detector keeps the detector's metadata unambiguous).
PYRAMID_META_KEY = "activeface.pyramid"
#: ``kind`` in the metadata of :func:`build_embedding_model` models.
EMBEDDING_KIND = "dlib_resnet_embedding"

#: (C, H, W) of a tensor; H/W are None where they depend on the (dynamic) input size.
_Shape = tuple[int, int | None, int | None]
_Attr = int | str | Sequence[int]


# ----------------------------------------------------------------------------------------
# Metadata
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MmodMetadata:
    """What the MMOD runner needs besides the network, stored in the detector model.

    Attributes:
        mean_rgb: per-channel mean subtracted before dividing by 256.
        pyramid_down: N of dlib's ``pyramid_down<N>`` (levels shrink by (N-1)/N).
        pyramid_padding, pyramid_outer_padding: tiled-pyramid gaps, in pixels.
        windows: (width, height, label) of each detector window, in pixels.
        nms_iou_thresh, nms_percent_covered_thresh: dlib's ``test_box_overlap`` for NMS.
        out_to_in_scale, out_to_in_offset: (x, y) of the affine map from a score location
            to its point in the network's input tensor, ``p_in = scale * p_out + offset``.
    """

    KIND: ClassVar[str] = "dlib_mmod_detector"

    mean_rgb: tuple[float, float, float]
    pyramid_down: int
    pyramid_padding: int
    pyramid_outer_padding: int
    windows: tuple[tuple[int, int, str], ...]
    nms_iou_thresh: float
    nms_percent_covered_thresh: float
    out_to_in_scale: tuple[float, float]
    out_to_in_offset: tuple[float, float]

    def to_json_dict(self) -> dict[str, object]:
        return {"kind": self.KIND, **dataclasses.asdict(self)}

    @classmethod
    def from_model(cls, model: onnx.ModelProto) -> MmodMetadata:
        """Read the metadata of a :func:`build_detector_model` model.

        Raises:
            ValueError: the model is not such a detector.
        """
        meta = read_metadata(model)
        if meta.get("kind") != cls.KIND:
            raise ValueError(f"not an MMOD detector model (kind {meta.get('kind')!r})")
        r, g, b = (float(v) for v in meta["mean_rgb"])
        sx, sy = (float(v) for v in meta["out_to_in_scale"])
        ox, oy = (float(v) for v in meta["out_to_in_offset"])
        return cls(
            mean_rgb=(r, g, b),
            pyramid_down=int(meta["pyramid_down"]),
            pyramid_padding=int(meta["pyramid_padding"]),
            pyramid_outer_padding=int(meta["pyramid_outer_padding"]),
            windows=tuple((int(w), int(h), str(label)) for w, h, label in meta["windows"]),
            nms_iou_thresh=float(meta["nms_iou_thresh"]),
            nms_percent_covered_thresh=float(meta["nms_percent_covered_thresh"]),
            out_to_in_scale=(sx, sy),
            out_to_in_offset=(ox, oy),
        )


def read_metadata(model: onnx.ModelProto) -> dict[str, Any]:
    """The JSON metadata stored under :data:`META_KEY` (decoded JSON, hence ``Any`` values).

    Raises:
        ValueError: the model has none.
    """
    for prop in model.metadata_props:
        if prop.key == META_KEY:
            meta: dict[str, Any] = json.loads(prop.value)
            return meta
    raise ValueError(f"ONNX model has no {META_KEY} metadata")


# ----------------------------------------------------------------------------------------
# Graph building
# ----------------------------------------------------------------------------------------


class _GraphBuilder:
    """Accumulates nodes and initializers with unique names (``scope`` prefixes them, so
    two graphs can be merged without clashes)."""

    def __init__(self, scope: str = "") -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.inits: list[onnx.TensorProto] = []
        self._n = 0
        self.scope = scope

    def name(self, prefix: str) -> str:
        self._n += 1
        return f"{self.scope}{prefix}_{self._n}"

    def const(self, arr: NDArray[Any], prefix: str = "c") -> str:
        n = self.name(prefix)
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(arr), n))
        return n

    def op(self, op_type: str, inputs: list[str], prefix: str | None = None, **attrs: _Attr) -> str:
        out = self.name(prefix or op_type.lower())
        node = helper.make_node(op_type, inputs, [out], name=out)
        # Added here rather than through make_node(**attrs), whose keyword parameters
        # (doc_string, domain, ...) a typed **attrs would collide with; same sorted order.
        node.attribute.extend(helper.make_attribute(k, v) for k, v in sorted(attrs.items()))
        self.nodes.append(node)
        return out

    def pad(self, x: str, pads: Sequence[int]) -> str:
        """Zero padding; ``pads`` in ONNX order (all begins, then all ends)."""
        return self.op("Pad", [x, self.const(np.array(pads, np.int64), "pads")], mode="constant")


def _conv_out(n: int | None, k: int, s: int, p: int) -> int | None:
    return None if n is None else 1 + (n + 2 * p - k) // s


def _static(shape: _Shape) -> tuple[int, int, int]:
    c, h, w = shape
    if h is None or w is None:
        raise NotImplementedError("add_prev with dynamic, different shapes")
    return c, h, w


def _emit_conv(
    g: _GraphBuilder, x: str, shape: _Shape, layer: ConvLayer, affine: AffineLayer | None
) -> tuple[str, _Shape]:
    """A ``con_`` (and its ReLU), with ``affine`` (the per-channel ``affine_`` after it, when
    folded) merged into its filters and bias."""
    w = layer.weights
    b = layer.bias if layer.bias is not None else np.zeros(layer.num_filters, np.float32)
    if affine is not None:
        w = (w * affine.gamma[:, None, None, None]).astype(np.float32)
        b = (b * affine.gamma + affine.beta).astype(np.float32)
    x = g.op(
        "Conv",
        [x, g.const(w, "W"), g.const(b, "B")],
        kernel_shape=[layer.nr, layer.nc],
        strides=[layer.stride_y, layer.stride_x],
        pads=[layer.padding_y, layer.padding_x, layer.padding_y, layer.padding_x],
    )
    if layer.use_relu:
        x = g.op("Relu", [x])
    return x, (
        layer.num_filters,
        _conv_out(shape[1], layer.nr, layer.stride_y, layer.padding_y),
        _conv_out(shape[2], layer.nc, layer.stride_x, layer.padding_x),
    )


def _emit_pool(g: _GraphBuilder, x: str, shape: _Shape, layer: PoolLayer) -> tuple[str, _Shape]:
    if layer.is_global:
        x = g.op("GlobalAveragePool" if layer.kind == "avg" else "GlobalMaxPool", [x])
        return x, (shape[0], 1, 1)
    x = g.op(
        "AveragePool" if layer.kind == "avg" else "MaxPool",
        [x],
        kernel_shape=[layer.nr, layer.nc],
        strides=[layer.stride_y, layer.stride_x],
        pads=[layer.padding_y, layer.padding_x, layer.padding_y, layer.padding_x],
    )
    return x, (
        shape[0],
        _conv_out(shape[1], layer.nr, layer.stride_y, layer.padding_y),
        _conv_out(shape[2], layer.nc, layer.stride_x, layer.padding_x),
    )


def _emit_add(
    g: _GraphBuilder, x: str, shape: _Shape, y: str, yshape: _Shape
) -> tuple[str, _Shape]:
    """``add_prev``: x + y. With different shapes, as dlib's tt::add: the output has the max of
    both shapes, missing values are 0 (the strided shortcut of the ResNet is smaller than the
    block output)."""
    if shape != yshape:
        a, b = _static(shape), _static(yshape)
        out = (max(a[0], b[0]), max(a[1], b[1]), max(a[2], b[2]))
        if a != out:
            x = g.pad(x, [0, 0, 0, 0, 0, out[0] - a[0], out[1] - a[1], out[2] - a[2]])
        if b != out:
            y = g.pad(y, [0, 0, 0, 0, 0, out[0] - b[0], out[1] - b[1], out[2] - b[2]])
        shape = out
    return g.op("Add", [x, y]), shape


def _emit_layers(
    g: _GraphBuilder, x: str, shape: _Shape, layers: Sequence[Layer], fold_affine: bool
) -> tuple[str, _Shape]:
    """Append ``layers`` (forward order) to the graph.

    Args:
        x: name of the input tensor, NCHW.
        shape: (C, H, W) of ``x``.
        fold_affine: fold an ``affine_`` directly after a ``con_`` into its weights.
    Returns:
        The output name and its (C, H, W).
    """
    tags: dict[int, tuple[str, _Shape]] = {}
    i = 0
    while i < len(layers):
        layer = layers[i]
        if isinstance(layer, ConvLayer):
            nxt = layers[i + 1] if i + 1 < len(layers) else None
            affine = (
                nxt
                if fold_affine
                and isinstance(nxt, AffineLayer)
                and nxt.mode == "conv"
                and not nxt.disabled
                else None
            )
            x, shape = _emit_conv(g, x, shape, layer, affine)
            if affine is not None:
                i += 1
        elif isinstance(layer, AffineLayer) and not layer.disabled:
            if layer.mode != "conv":
                raise NotImplementedError("affine_ in FC mode")
            x = g.op("Mul", [x, g.const(layer.gamma.reshape(1, -1, 1, 1), "gamma")])
            x = g.op("Add", [x, g.const(layer.beta.reshape(1, -1, 1, 1), "beta")])
        elif isinstance(layer, ReluLayer) and not layer.disabled:
            x = g.op("Relu", [x])
        elif isinstance(layer, PoolLayer):
            x, shape = _emit_pool(g, x, shape, layer)
        elif isinstance(layer, TagLayer):
            tags[layer.id] = (x, shape)
        elif isinstance(layer, SkipLayer):
            x, shape = tags[layer.id]
        elif isinstance(layer, AddPrevLayer):
            x, shape = _emit_add(g, x, shape, *tags[layer.tag])
        elif isinstance(layer, FcLayer):
            x = g.op("Flatten", [x], axis=1)
            x = g.op("MatMul", [x, g.const(layer.weights, "fcW")])
            if layer.bias is not None:
                x = g.op("Add", [x, g.const(layer.bias, "fcB")])
            shape = (layer.num_outputs, None, None)
        elif not isinstance(layer, AffineLayer | ReluLayer):  # disabled ones emit nothing
            raise NotImplementedError(type(layer).__name__)
        i += 1
    return x, shape


def _finish(
    g: _GraphBuilder,
    name: str,
    inputs: list[onnx.ValueInfoProto],
    outputs: list[onnx.ValueInfoProto],
    meta: Mapping[str, object],
    key: str = META_KEY,
) -> onnx.ModelProto:
    graph = helper.make_graph(g.nodes, name, inputs, outputs, initializer=g.inits)
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="activeface"
    )
    model.ir_version = 8  # accepted by every onnxruntime >= 1.10
    helper.set_model_props(model, {key: json.dumps(meta)})
    onnx.checker.check_model(model)
    return model


def _mean(inp: InputRgbImageSized | InputRgbImagePyramid) -> NDArray[np.float32]:
    return np.array([inp.avg_red, inp.avg_green, inp.avg_blue], dtype=np.float32)


def build_embedding_model(parsed: DlibNet, fold_affine: bool = True) -> onnx.ModelProto:
    """ONNX model of the dlib ResNet metric network.

    Graph: ``chips`` uint8 [N,150,150,3] -> float -> (x - mean_rgb) / 256 (exactly dlib's
    ``input_rgb_image_sized::to_tensor``) -> NCHW -> ResNet -> ``embeddings`` float32 [N,128]
    (the raw fc output; dlib does not L2-normalise it either).  Batch size is dynamic.

    Args:
        parsed: result of :func:`activeface.server.onnx.dlib_format.read_resnet`.
        fold_affine: fold every ``affine_`` that follows a ``con_`` into the conv weights
            (faster; changes float rounding only, ~1e-6).
    """
    if not isinstance(parsed.input, InputRgbImageSized):
        raise ValueError("expected an input_rgb_image_sized network")
    nr, nc = parsed.input.nr, parsed.input.nc
    g = _GraphBuilder()
    x = g.op("Cast", ["chips"], to=TensorProto.FLOAT)
    x = g.op("Sub", [x, g.const(_mean(parsed.input), "mean")])
    x = g.op("Div", [x, g.const(np.array(256.0, np.float32), "scale")])  # exact (power of 2)
    x = g.op("Transpose", [x], perm=[0, 3, 1, 2])
    x, shape = _emit_layers(g, x, (3, nr, nc), parsed.layers, fold_affine)
    g.nodes.append(helper.make_node("Identity", [x], ["embeddings"], name="embeddings"))
    inputs = [helper.make_tensor_value_info("chips", TensorProto.UINT8, ["N", nr, nc, 3])]
    outputs = [helper.make_tensor_value_info("embeddings", TensorProto.FLOAT, ["N", shape[0]])]
    meta = {
        "kind": EMBEDDING_KIND,
        "chip_size": [nr, nc],
        "mean_rgb": _mean(parsed.input).tolist(),
    }
    return _finish(g, "dlib_resnet_v1", inputs, outputs, meta)


def _output_to_input_affine(layers: Sequence[Layer]) -> tuple[list[float], list[float]]:
    """dlib's ``output_tensor_to_input_tensor``: compose each layer's map_output_to_input
    (top to bottom).  Every layer here is affine in (x, y), so the result is
    ``p_in = scale * p_out + offset`` per axis; returned as ([sx, sy], [ox, oy])."""
    scale = [1.0, 1.0]
    offset = [0.0, 0.0]
    for layer in reversed(layers):
        if isinstance(layer, ConvLayer | PoolLayer):
            if isinstance(layer, PoolLayer) and layer.is_global:
                raise ValueError("global pooling in a detector")
            axes = [
                (layer.stride_x, layer.padding_x, layer.nc),
                (layer.stride_y, layer.padding_y, layer.nr),
            ]
            for ax, (s, p, k) in enumerate(axes):
                # p_in = p_out * s - pad + k//2 applied to (scale*q + offset)
                scale[ax], offset[ax] = scale[ax] * s, offset[ax] * s - p + k // 2
        elif isinstance(layer, SkipLayer | AddPrevLayer):
            raise ValueError("detector mapping through skip/add_prev is not supported")
    return scale, offset


def build_detector_model(parsed: DlibNet, fold_affine: bool = True) -> onnx.ModelProto:
    """Fully convolutional ONNX model of the MMOD detector network.

    Input ``image``: float32 [B,3,H,W], NCHW, RGB planes already normalised as dlib does,
    ``(pixel - mean_rgb) / 256``; H and W are dynamic (normally the tiled pyramid canvas,
    whose background is 0).  Output ``scores``: float32 [B, n_windows, H', W'] (three
    stride-2 5x5 valid convs, so about H/8 x W/8); a location (c, r) corresponds to input
    point ``(8c+14, 8r+14)`` (see :class:`MmodMetadata`, stored in the model).

    Args:
        parsed: result of :func:`activeface.server.onnx.dlib_format.read_mmod`.
        fold_affine: as in :func:`build_embedding_model`.
    """
    if not isinstance(parsed.input, InputRgbImagePyramid) or not isinstance(parsed.loss, LossMmod):
        raise ValueError("expected an input_rgb_image_pyramid + loss_mmod network")
    opts = parsed.loss.options
    if opts.use_bounding_box_regression:
        raise NotImplementedError("MMOD bounding box regression outputs")
    g = _GraphBuilder()
    x, shape = _emit_layers(g, "image", (3, None, None), parsed.layers, fold_affine)
    g.nodes.append(helper.make_node("Identity", [x], ["scores"], name="scores"))
    inputs = [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["B", 3, "H", "W"])]
    outputs = [
        helper.make_tensor_value_info("scores", TensorProto.FLOAT, ["B", shape[0], "Ho", "Wo"])
    ]
    (sx, sy), (ox, oy) = _output_to_input_affine(parsed.layers)
    r, gr, b = _mean(parsed.input).tolist()
    meta = MmodMetadata(
        mean_rgb=(r, gr, b),
        pyramid_down=parsed.input.pyramid_down,
        pyramid_padding=parsed.input.pyramid_padding,
        pyramid_outer_padding=parsed.input.pyramid_outer_padding,
        windows=tuple((w.width, w.height, w.label) for w in opts.detector_windows),
        nms_iou_thresh=opts.overlaps_nms.iou_thresh,
        nms_percent_covered_thresh=opts.overlaps_nms.percent_covered_thresh,
        out_to_in_scale=(sx, sy),
        out_to_in_offset=(ox, oy),
    )
    return _finish(g, "dlib_mmod_v1", inputs, outputs, meta.to_json_dict())


def build_pyramid_model(
    rows: int,
    cols: int,
    mean_rgb: Sequence[float],
    n: int = 6,
    padding: int = 10,
    outer_padding: int = 11,
    first_level: int = 0,
    last_level: int | None = None,
) -> tuple[onnx.ModelProto, list[Rect], list[int]]:
    """ONNX graph (static shapes, one per image size) building the tiled pyramid canvas.

    Input ``rgb`` uint8 [rows, cols, 3]; output ``canvas`` float32 [1,3,R,C] laid out like
    :func:`activeface.server.onnx.runtime.tiled_pyramid`.  Levels are chained ``Resize``
    ops (linear, align_corners: the same sampling grid as dlib) so only float rounding
    differs from dlib (~1e-7).  Tiles are assembled per column with Pad/Concat and the two
    columns summed (they don't overlap), which is much cheaper than numpy.

    Args:
        rows, cols: image size in pixels.
        mean_rgb: per-channel mean, as in :class:`MmodMetadata`.
        n: N of ``pyramid_down<N>``.
        padding, outer_padding: tiled-pyramid gaps, in pixels.
        first_level, last_level: keep only this inclusive range of levels (speed option).
    Returns:
        (model, rects, levels): canvas rectangle and pyramid level of each tile.
    """
    sizes = pyramid_level_sizes(rows, cols, n)
    first, last = clamp_level_range(len(sizes), first_level, last_level)
    rects, out_r, out_c = pyramid_layout(sizes[first : last + 1], padding, outer_padding)
    g = _GraphBuilder("pyr/")
    x = g.op("Cast", ["rgb"], to=TensorProto.FLOAT)
    x = g.op("Sub", [x, g.const(np.asarray(mean_rgb, np.float32), "mean")])
    x = g.op("Div", [x, g.const(np.array(256.0, np.float32), "scale")])
    x = g.op(
        "Unsqueeze",
        [g.op("Transpose", [x], perm=[2, 0, 1]), g.const(np.array([0], np.int64), "ax")],
    )
    # Chain the levels like dlib (level i from level i-1), including skipped ones.
    level_names = {0: x}
    for i in range(1, first + len(rects)):
        h, w = sizes[i]
        x = g.op(
            "Resize",
            [x, "", "", g.const(np.array([1, 3, h, w], np.int64), "sizes")],
            mode="linear",
            coordinate_transformation_mode="align_corners",
        )
        level_names[i] = x
    names = [level_names[first + t] for t in range(len(rects))]
    # split tiles into columns: first column tiles share the left edge of tile 0
    col1 = [t for t, r in enumerate(rects) if r[0] == rects[0][0]]
    col2 = [t for t in range(len(rects)) if t not in col1]
    parts: list[str] = []
    for tiles in (col1, col2):
        if not tiles:
            continue
        col = sorted(tiles, key=lambda t: rects[t][1])
        cl = min(rects[t][0] for t in col)
        cr = max(rects[t][2] for t in col)
        pieces = []
        for j, t in enumerate(col):
            left, _, right, bottom = rects[t]
            gap = rects[col[j + 1]][1] - bottom - 1 if j + 1 < len(col) else 0
            pieces.append(g.pad(names[t], [0, 0, 0, left - cl, 0, 0, gap, cr - right]))
        comp = pieces[0] if len(pieces) == 1 else g.op("Concat", pieces, axis=2)
        top, bot = rects[col[0]][1], rects[col[-1]][3]
        parts.append(g.pad(comp, [0, 0, top, cl, 0, 0, out_r - 1 - bot, out_c - 1 - cr]))
    canvas = parts[0] if len(parts) == 1 else g.op("Add", parts)
    g.nodes.append(helper.make_node("Identity", [canvas], ["canvas"], name="canvas"))
    inputs = [helper.make_tensor_value_info("rgb", TensorProto.UINT8, [rows, cols, 3])]
    outputs = [helper.make_tensor_value_info("canvas", TensorProto.FLOAT, [1, 3, out_r, out_c])]
    model = _finish(
        g, "dlib_tiled_pyramid", inputs, outputs, {"kind": "tiled_pyramid"}, PYRAMID_META_KEY
    )
    return model, rects, [first + t for t in range(len(rects))]
