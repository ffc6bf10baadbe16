"""Reader for dlib's serialized DNN files (``*.dat`` written by ``dlib::serialize(net)``).

Only the layer types used by the two networks shipped in the ``face_recognition_models``
package are supported:

* ``dlib_face_recognition_resnet_model_v1.dat`` -- ResNet metric network (``loss_metric``)
* ``mmod_human_face_detector.dat`` -- MMOD CNN face detector (``loss_mmod``)

File format notes (learned from reading dlib's sources, re-implemented here):

* Integers use dlib's portable encoding: one control byte whose low nibble is the number of
  payload bytes (1..8) and whose bit 0x80 marks a negative value, followed by the magnitude
  in little-endian order.  Zero is encoded with one payload byte.
* Scalars of type float/double are written as a ``float_details`` pair: an int64 mantissa
  and an int16 exponent (both in the integer encoding above); value = mantissa * 2**exponent.
  Exponents 32000/32001/32002 encode +inf/-inf/NaN.
* ``bool`` is one ASCII byte, ``'1'`` or ``'0'``.
* ``std::string`` is an unsigned length followed by the raw bytes.
* A tensor (version 2) is ``num_samples, k, nr, nc`` followed by ``n*k*nr*nc`` raw
  little-endian IEEE float32 values (row-major, NCHW), so it is read with one ``frombuffer``.
* An ``alias_tensor`` (version 1) stores only its shape.
* The network is nested: ``add_loss_layer`` writes its version, the loss details, then the
  sub network.  ``add_layer`` writes its version, then (recursively) its sub network, then
  its own layer details plus bookkeeping (bools and scratch tensors).  ``add_tag_layer`` and
  ``add_skip_layer`` write only a version and their sub network: the tag ids are *not* in the
  file, they are part of the C++ type.  Therefore parsing is guided by an architecture spec
  (:data:`RESNET_SPEC`, :data:`MMOD_SPEC`) mirroring the C++ type definitions, and every
  layer read is validated against it (names, filter counts, kernel sizes, strides, padding).
"""

from __future__ import annotations

import os
from typing import Literal

import numpy as np

from activeface.server.onnx.dlib_layers import (
    AddPrevLayer,
    AffineLayer,
    BoxOverlapTester,
    ConvLayer,
    DetectorWindow,
    DlibFormatError,
    DlibNet,
    DlibStream,
    FcLayer,
    InputRgbImagePyramid,
    InputRgbImageSized,
    Layer,
    LossMetric,
    LossMmod,
    MmodOptions,
    PoolLayer,
    ReluLayer,
    SkipLayer,
    TagLayer,
)

__all__ = [
    "MMOD_SPEC",
    "RESNET_SPEC",
    "ModelSource",
    "Spec",
    "SpecEntry",
    "read_dlib_net",
    "read_mmod",
    "read_resnet",
]

#: A model file: its path or its whole contents.
ModelSource = str | os.PathLike[str] | bytes | bytearray | memoryview


# ----------------------------------------------------------------------------------------
# Architecture specs (mirror of the C++ type definitions), listed top (near loss) -> bottom
# ----------------------------------------------------------------------------------------
# Each entry is a tuple:
#   ("con", num_filters, nr, nc, stride)   padding is dlib's default: stride!=1 ? 0 : n/2
#   ("affine",) ("relu",) ("fc_no_bias", n)
#   ("max_pool"|"avg_pool", nr, nc, stride)  (0,0 = global "pool everything")
#   ("add_prev", tag) ("tag", id) ("skip", id)

# The shapes above, one by one (tuple[str, *tuple[int, ...]] needs Python 3.11).
SpecEntry = (
    tuple[str] | tuple[str, int] | tuple[str, int, int, int] | tuple[str, int, int, int, int]
)
Spec = list[SpecEntry]


def _block(n: int, stride: int, sub: Spec) -> Spec:
    # block<N,BN,stride,SUB> = BN<con<N,3,3,1,1,relu<BN<con<N,3,3,stride,stride,SUB>>>>>
    head: Spec = [
        ("affine",),
        ("con", n, 3, 3, 1),
        ("relu",),
        ("affine",),
        ("con", n, 3, 3, stride),
    ]
    return head + sub


def _ares(n: int, sub: Spec) -> Spec:
    # relu<add_prev1<block<N,affine,1,tag1<SUB>>>>
    head: Spec = [("relu",), ("add_prev", 1)]
    return head + _block(n, 1, [("tag", 1), *sub])


def _ares_down(n: int, sub: Spec) -> Spec:
    # relu<add_prev2<avg_pool<2,2,2,2,skip1<tag2<block<N,affine,2,tag1<SUB>>>>>>>
    head: Spec = [("relu",), ("add_prev", 2), ("avg_pool", 2, 2, 2), ("skip", 1), ("tag", 2)]
    return head + _block(n, 2, [("tag", 1), *sub])


def _resnet_spec() -> Spec:
    s: Spec = [("max_pool", 3, 3, 2), ("relu",), ("affine",), ("con", 32, 7, 7, 2)]
    for _ in range(3):  # alevel4
        s = _ares(32, s)
    s = _ares_down(64, s)  # alevel3
    for _ in range(3):
        s = _ares(64, s)
    s = _ares_down(128, s)  # alevel2
    for _ in range(2):
        s = _ares(128, s)
    s = _ares_down(256, s)  # alevel1
    for _ in range(2):
        s = _ares(256, s)
    s = _ares_down(256, s)  # alevel0
    return [("fc_no_bias", 128), ("avg_pool", 0, 0, 1), *s]


def _mmod_spec() -> Spec:
    def rcon5(sub: Spec) -> Spec:
        head: Spec = [("relu",), ("affine",), ("con", 45, 5, 5, 1)]
        return head + sub

    down: Spec = [("relu",), ("affine",), ("con", 32, 5, 5, 2)]
    down += [("relu",), ("affine",), ("con", 32, 5, 5, 2)]
    down += [("relu",), ("affine",), ("con", 16, 5, 5, 2)]
    return [("con", 1, 9, 9, 1), *rcon5(rcon5(rcon5(down)))]


#: ``anet_type`` of dlib's face recognition example (input_rgb_image_sized<150>, loss_metric).
RESNET_SPEC: Spec = _resnet_spec()
#: ``net_type`` of dlib's mmod face detector (input_rgb_image_pyramid<pyramid_down<6>>,
#: loss_mmod).
MMOD_SPEC: Spec = _mmod_spec()


# ----------------------------------------------------------------------------------------
# Layer detail readers
# ----------------------------------------------------------------------------------------


def _spec_ints(spec: SpecEntry, n: int) -> tuple[int, ...]:
    """The ``n`` integer arguments of a spec entry (the spec tables are ours, so a wrong
    count is a programming error, reported like a format error to keep one failure type)."""
    args = spec[1:]
    if len(args) != n:
        raise DlibFormatError(f"spec entry {spec} should have {n} arguments")
    return args


def _default_pad(n: int, stride: int) -> int:
    return 0 if stride != 1 else n // 2


def _read_con(st: DlibStream, spec: SpecEntry) -> ConvLayer:
    version = st.expect_str("con_4", "con_5", "con_6")
    params = st.read_tensor()
    num_filters = st.read_int()
    nr, nc = st.read_int(), st.read_int()
    stride_y, stride_x = st.read_int(), st.read_int()
    pad_y, pad_x = st.read_int(), st.read_int()
    filt_shape = st.read_alias_tensor()
    bias_shape = st.read_alias_tensor()
    for _ in range(4):  # learning-rate / weight-decay multipliers (training only)
        st.read_float()
    use_bias = st.read_bool() if version in ("con_5", "con_6") else True
    use_relu = st.read_bool() if version == "con_6" else False
    n, knr, knc, stride = _spec_ints(spec, 4)
    found = (num_filters, nr, nc, stride_y, stride_x)
    if found != (n, knr, knc, stride, stride):
        raise DlibFormatError(f"con mismatch: file has {found}, spec {spec}")
    if (pad_y, pad_x) != (_default_pad(nr, stride_y), _default_pad(nc, stride_x)):
        raise DlibFormatError(f"con padding {(pad_y, pad_x)} differs from the C++ type default")
    flat = params.reshape(-1)
    n_w = int(np.prod(filt_shape))
    if filt_shape[0] != num_filters or filt_shape[2:] != (nr, nc):
        raise DlibFormatError(f"bad filter shape {filt_shape}")
    weights = flat[:n_w].reshape(filt_shape).copy()
    bias = None
    if use_bias:
        if bias_shape[1] != num_filters or flat.size != n_w + num_filters:
            raise DlibFormatError("con bias size mismatch")
        bias = flat[n_w:].copy()
    elif flat.size != n_w:
        raise DlibFormatError("con params size mismatch")
    return ConvLayer(
        num_filters, nr, nc, stride_y, stride_x, pad_y, pad_x, weights, bias, use_relu, version
    )


def _read_bn_as_affine(st: DlibStream, version: str) -> AffineLayer:
    params = st.read_tensor().reshape(-1)
    gamma_shape = st.read_alias_tensor()
    st.read_alias_tensor()  # beta has the same shape
    st.read_tensor()  # means (batch statistics, training only)
    st.read_tensor()  # invstds
    running_means = st.read_tensor().reshape(-1)
    running_vars = st.read_tensor().reshape(-1)
    st.read_uint()  # num_updates
    st.read_uint()  # running_stats_window_size
    for _ in range(4):
        st.read_float()
    eps = st.read_float()
    n = int(np.prod(gamma_shape))
    g_src, b_src = params[:n], params[n : 2 * n]
    # Same float32 arithmetic as dlib's affine_(const bn_&) constructor.
    g = (g_src / np.sqrt(running_vars + np.float32(eps))).astype(np.float32)
    b = (b_src - g * running_means).astype(np.float32)
    return AffineLayer(g, b, "conv" if version == "bn_con2" else "fc", False, version)


def _read_affine(st: DlibStream) -> AffineLayer:
    version = st.expect_str("affine_", "affine_2", "bn_con2", "bn_fc2")
    if version.startswith("bn_"):
        return _read_bn_as_affine(st, version)
    params = st.read_tensor().reshape(-1)
    gamma_shape = st.read_alias_tensor()
    st.read_alias_tensor()
    mode = st.read_int()  # dlib layer_mode enum: CONV_MODE = 0, FC_MODE = 1
    disabled = st.read_bool() if version == "affine_2" else False
    n = int(np.prod(gamma_shape))
    return AffineLayer(
        params[:n].copy(),
        params[n : 2 * n].copy(),
        "conv" if mode == 0 else "fc",
        disabled,
        version,
    )


def _read_relu(st: DlibStream) -> ReluLayer:
    version = st.expect_str("relu_", "relu_2")
    return ReluLayer(st.read_bool() if version == "relu_2" else False)


def _read_fc(st: DlibStream, spec: SpecEntry) -> FcLayer:
    version = st.expect_str("fc_2", "fc_3")
    num_outputs = st.read_uint()
    num_inputs = st.read_uint()
    params = st.read_tensor().reshape(-1)
    w_shape = st.read_alias_tensor()
    st.read_alias_tensor()  # biases
    bias_mode = st.read_int()  # 0 = FC_HAS_BIAS, 1 = FC_NO_BIAS
    for _ in range(4):
        st.read_float()
    use_bias = st.read_bool() if version == "fc_3" else True
    (n_out,) = _spec_ints(spec, 1)
    # Only fc_no_bias occurs in the specs, so a file with a bias is a different network.
    if num_outputs != n_out or bias_mode != 1:
        raise DlibFormatError(
            f"fc mismatch: outputs {num_outputs}, bias_mode {bias_mode}, spec {spec}"
        )
    n_w = num_inputs * num_outputs
    weights = params[:n_w].reshape(w_shape[0], w_shape[1]).copy()
    bias = params[n_w : n_w + num_outputs].copy() if (bias_mode == 0 and use_bias) else None
    return FcLayer(num_outputs, num_inputs, weights, bias)


def _read_pool(st: DlibStream, spec: SpecEntry) -> PoolLayer:
    kind: Literal["max", "avg"] = "max" if spec[0] == "max_pool" else "avg"
    st.expect_str(f"{kind}_pool_2")
    nr, nc = st.read_int(), st.read_int()
    sy, sx = st.read_int(), st.read_int()
    py, px = st.read_int(), st.read_int()
    knr, knc, stride = _spec_ints(spec, 3)
    if (nr, nc, sy, sx) != (knr, knc, stride, stride):
        raise DlibFormatError(f"pool mismatch: file {(nr, nc, sy, sx)}, spec {spec}")
    return PoolLayer(kind, nr, nc, sy, sx, py, px)


def _read_add_prev(st: DlibStream, spec: SpecEntry) -> AddPrevLayer:
    st.expect_str("add_prev_")
    (tag,) = _spec_ints(spec, 1)
    return AddPrevLayer(tag)


def _read_details(st: DlibStream, spec: SpecEntry) -> Layer:
    kind = spec[0]
    if kind == "con":
        return _read_con(st, spec)
    if kind == "affine":
        return _read_affine(st)
    if kind == "relu":
        return _read_relu(st)
    if kind == "fc_no_bias":
        return _read_fc(st, spec)
    if kind in ("max_pool", "avg_pool"):
        return _read_pool(st, spec)
    if kind == "add_prev":
        return _read_add_prev(st, spec)
    raise DlibFormatError(f"unsupported layer kind {kind}")


def _read_input(st: DlibStream, pyramid_down: int) -> InputRgbImageSized | InputRgbImagePyramid:
    name = st.expect_str(
        "input_rgb_image_sized", "input_rgb_image_pyramid", "input_rgb_image_pyramid2"
    )
    # The mean colours are stored as C++ float, so keep them as float32.
    red, green, blue = st.read_float32(), st.read_float32(), st.read_float32()
    if name == "input_rgb_image_sized":
        nr, nc = st.read_uint(), st.read_uint()
        return InputRgbImageSized(red, green, blue, nr, nc)
    if name == "input_rgb_image_pyramid2":
        pad, outer = st.read_uint(), st.read_uint()
    else:  # the old version had these hard-coded
        pad, outer = 10, 11
    return InputRgbImagePyramid(red, green, blue, pad, outer, pyramid_down)


def _read_overlap(st: DlibStream) -> BoxOverlapTester:
    iou = st.read_float()
    pcov = st.read_float()
    return BoxOverlapTester(iou, pcov)


def _read_loss(st: DlibStream) -> LossMetric | LossMmod:
    name = st.expect_str("loss_metric_", "loss_metric_2", "loss_mmod_")
    if name == "loss_metric_":
        return LossMetric(0.1, 0.75)  # dlib's defaults; version 1 did not store them
    if name == "loss_metric_2":
        return LossMetric(st.read_float(), st.read_float())
    version = st.read_version((1, 2, 3, 4), "mmod_options")
    if version == 1:
        windows = [DetectorWindow(st.read_uint(), st.read_uint())]
    else:
        windows = []
        for _ in range(st.read_uint()):  # std::vector: size then elements
            wv = st.read_version((1, 2), "detector_window_details")
            w, h = st.read_uint(), st.read_uint()
            windows.append(DetectorWindow(w, h, st.read_str() if wv == 2 else ""))
    opts = MmodOptions(
        detector_windows=windows,
        loss_per_false_alarm=st.read_float(),
        loss_per_missed_target=st.read_float(),
        truth_match_iou_threshold=st.read_float(),
        overlaps_nms=_read_overlap(st),
        overlaps_ignore=_read_overlap(st),
        version=version,
    )
    if version >= 3:
        opts.assume_image_pyramid = st.read_byte() != 0
    if version >= 4:
        opts.use_bounding_box_regression = st.read_bool()
        opts.bbr_lambda = st.read_float()
    return LossMmod(opts)


def read_dlib_net(data: bytes, spec: Spec, pyramid_down: int = 6) -> DlibNet:
    """Parse a serialized ``add_loss_layer<LOSS, ...>`` network guided by ``spec``.

    Args:
        data: the whole file contents.
        spec: architecture, top (next to the loss) to bottom (next to the input).
        pyramid_down: N of ``pyramid_down<N>`` if the input is an image pyramid (the file
            does not store it).
    Returns:
        :class:`DlibNet` with layers in forward order.
    Raises:
        DlibFormatError: the bytes are not this architecture in dlib's format.
    """
    if not spec or spec[-1][0] in ("tag", "skip"):
        raise DlibFormatError("the layer directly above the input must be a computational one")
    st = DlibStream(data)
    st.read_version((1,), "add_loss_layer")
    loss = _read_loss(st)
    # Versions of every layer object, outermost first.  Tag/skip layers write version 1 and
    # nothing else; the add_layer directly above the input writes 2 or 3 and then the input.
    versions: list[int] = []
    for i, entry in enumerate(spec):
        bottom = i == len(spec) - 1
        if entry[0] in ("tag", "skip"):
            versions.append(st.read_version((1,), entry[0]))
        elif bottom:
            versions.append(st.read_version((2, 3), "add_layer<input>"))
        else:
            versions.append(st.read_version((1, 2), "add_layer"))
    inp = _read_input(st, pyramid_down)
    layers: list[Layer] = []
    for i in range(len(spec) - 1, -1, -1):  # bottom -> top: details follow the sub network
        entry = spec[i]
        if entry[0] == "tag":
            layers.append(TagLayer(*_spec_ints(entry, 1)))
            continue
        if entry[0] == "skip":
            layers.append(SkipLayer(*_spec_ints(entry, 1)))
            continue
        layers.append(_read_details(st, entry))
        # add_layer bookkeeping, irrelevant for inference but must be consumed.
        st.read_bool()  # this_layer_setup_called
        st.read_bool()  # gradient_input_is_stale
        st.read_bool()  # get_output_and_gradient_input_disabled
        st.read_tensor()  # x_grad
        st.read_tensor()  # cached_output
        if i == len(spec) - 1:
            st.read_tensor()  # grad_final
            if versions[i] >= 3:
                st.read_uint()  # _sample_expansion_factor
        elif versions[i] == 2:
            st.read_tensor()  # params_grad
    if st.pos != len(data):
        raise DlibFormatError(f"{len(data) - st.pos} trailing bytes after the network")
    return DlibNet(inp, layers, loss, len(data))


def _load(source: ModelSource) -> bytes:
    if isinstance(source, bytes):
        return source
    if isinstance(source, bytearray | memoryview):
        return bytes(source)
    with open(source, "rb") as f:
        return f.read()


def read_resnet(source: ModelSource) -> DlibNet:
    """Read ``dlib_face_recognition_resnet_model_v1.dat`` (150x150 RGB -> 128-D).

    Args:
        source: path of the file, or its contents.
    """
    net = read_dlib_net(_load(source), RESNET_SPEC)
    if not isinstance(net.input, InputRgbImageSized) or not isinstance(net.loss, LossMetric):
        raise DlibFormatError("not a loss_metric / input_rgb_image_sized network")
    return net


def read_mmod(source: ModelSource) -> DlibNet:
    """Read ``mmod_human_face_detector.dat`` (input_rgb_image_pyramid<pyramid_down<6>>).

    Args:
        source: path of the file, or its contents.
    """
    net = read_dlib_net(_load(source), MMOD_SPEC, pyramid_down=6)
    if not isinstance(net.input, InputRgbImagePyramid) or not isinstance(net.loss, LossMmod):
        raise DlibFormatError("not a loss_mmod / input_rgb_image_pyramid network")
    return net
