"""The pieces of a dlib ``.dat`` file: its value stream (:class:`DlibStream`, encodings in
:mod:`.dlib_format`'s docstring) and the layers read from it, as plain data (numpy arrays)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from activeface.errors import ActivefaceError


class DlibFormatError(ActivefaceError, ValueError):
    """Raised when a file does not match dlib's format or the expected architecture."""


# Low level stream

_FLOAT_SPECIAL = {32000: float("inf"), 32001: float("-inf"), 32002: float("nan")}


class DlibStream:
    """Cursor over the bytes of a dlib serialized file."""

    def __init__(self, data: bytes) -> None:
        self.data = memoryview(data)
        self.pos = 0

    def _take(self, n: int) -> memoryview:
        if self.pos + n > len(self.data):
            raise DlibFormatError(f"unexpected end of file at byte {self.pos} (wanted {n} bytes)")
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def peek_byte(self) -> int:
        if self.pos >= len(self.data):
            raise DlibFormatError(f"unexpected end of file at byte {self.pos}")
        return self.data[self.pos]

    def read_int(self, max_bytes: int = 8, signed: bool = True) -> int:
        """dlib portable integer: control byte (size | 0x80 if negative) + LE magnitude."""
        ctrl = self._take(1)[0]
        size = ctrl & 0x0F
        neg = bool(ctrl & 0x80)
        if size == 0 or size > max_bytes or (neg and not signed):
            raise DlibFormatError(f"bad integer control byte 0x{ctrl:02x} at byte {self.pos - 1}")
        value = int.from_bytes(self._take(size), "little")
        return -value if neg else value

    def read_uint(self, max_bytes: int = 8) -> int:
        return self.read_int(max_bytes=max_bytes, signed=False)

    def read_float(self) -> float:
        """A float/double written as ``float_details`` (int64 mantissa, int16 exponent)."""
        if self.peek_byte() & 0x70:
            # dlib's very old ASCII float format; never produced by the files we target.
            raise DlibFormatError(f"legacy ASCII float at byte {self.pos} is not supported")
        mantissa = self.read_int(8)
        exponent = self.read_int(2)
        if exponent in _FLOAT_SPECIAL:
            return _FLOAT_SPECIAL[exponent]
        return float(np.ldexp(np.float64(mantissa), exponent))

    def read_float32(self) -> np.float32:
        """A scalar deserialized into a C++ ``float`` (dlib converts mantissa to float first)."""
        mantissa = self.read_int(8)
        exponent = self.read_int(2)
        # Declared: numpy's stubs type scalars with typing.Self, which is Any for Python 3.10.
        value: np.float32
        if exponent in _FLOAT_SPECIAL:
            value = np.float32(_FLOAT_SPECIAL[exponent])
        else:
            value = np.float32(np.ldexp(np.float32(mantissa), exponent))
        return value

    def read_bool(self) -> bool:
        ch = self._take(1)[0]
        if ch not in (ord("0"), ord("1")):
            raise DlibFormatError(f"bad bool byte 0x{ch:02x} at byte {self.pos - 1}")
        return ch == ord("1")

    def read_byte(self) -> int:
        return self._take(1)[0]

    def read_str(self) -> str:
        n = self.read_uint()
        return bytes(self._take(n)).decode("latin-1")

    def expect_str(self, *allowed: str) -> str:
        at = self.pos
        s = self.read_str()
        if s not in allowed:
            raise DlibFormatError(f"expected one of {allowed} at byte {at}, found {s!r}")
        return s

    def read_version(self, allowed: tuple[int, ...], what: str) -> int:
        at = self.pos
        v = self.read_int()
        if v not in allowed:
            raise DlibFormatError(f"unexpected {what} version {v} at byte {at} (allowed {allowed})")
        return v

    def read_tensor(self) -> NDArray[np.float32]:
        """``resizable_tensor`` (version 2): shape (n, k, nr, nc) + raw LE float32 data."""
        self.read_version((2,), "tensor")
        shape = tuple(self.read_int() for _ in range(4))
        count = int(np.prod(shape, dtype=np.int64))
        raw = self._take(4 * count)
        return np.frombuffer(raw, dtype="<f4").astype(np.float32).reshape(shape)

    def read_alias_tensor(self) -> tuple[int, int, int, int]:
        """``alias_tensor`` (version 1): only its shape (n, k, nr, nc)."""
        self.read_version((1,), "alias_tensor")
        n, k, nr, nc = (self.read_int() for _ in range(4))
        return (n, k, nr, nc)


# Layer dataclasses (plain data, numpy arrays)


@dataclass
class ConvLayer:
    """``con_``: cross-correlation, weights [num_filters, in_channels, nr, nc] (OIHW)."""

    num_filters: int
    nr: int
    nc: int
    stride_y: int
    stride_x: int
    padding_y: int
    padding_x: int
    weights: NDArray[np.float32]  # [O, I, nr, nc]
    bias: NDArray[np.float32] | None  # [O]
    use_relu: bool = False  # dlib's fused relu flag (con_6 only)
    version: str = ""


@dataclass
class AffineLayer:
    """``affine_`` (y = x * gamma + beta per channel in CONV mode).

    ``source`` is ``"affine_"``/``"affine_2"`` or ``"bn_con2"`` when a batch-norm layer was
    stored and converted the way dlib does: ``gamma = g / sqrt(running_var + eps)`` and
    ``beta = b - gamma * running_mean`` (float32 arithmetic).
    """

    gamma: NDArray[np.float32]  # [C] (CONV mode) or [C*H*W] (FC mode)
    beta: NDArray[np.float32]
    mode: Literal["conv", "fc"]
    disabled: bool = False
    source: str = "affine_"


@dataclass
class ReluLayer:
    disabled: bool = False


@dataclass
class FcLayer:
    """``fc_``: y = x_flat @ weights (+ bias).  weights [num_inputs, num_outputs]."""

    num_outputs: int
    num_inputs: int
    weights: NDArray[np.float32]  # [num_inputs, num_outputs]
    bias: NDArray[np.float32] | None  # [num_outputs]


@dataclass
class PoolLayer:
    """``max_pool_``/``avg_pool_``.  ``nr == nc == 0`` means "whole input" (global pool)."""

    kind: Literal["max", "avg"]
    nr: int
    nc: int
    stride_y: int
    stride_x: int
    padding_y: int
    padding_x: int

    @property
    def is_global(self) -> bool:
        return self.nr == 0 and self.nc == 0


@dataclass
class AddPrevLayer:
    """``add_prev_<tag>``: output = input + tagged output; shapes may differ, in which case
    the output has the element-wise max shape and missing entries count as zero."""

    tag: int


@dataclass
class TagLayer:
    id: int


@dataclass
class SkipLayer:
    id: int


@dataclass
class InputRgbImageSized:
    """``input_rgb_image_sized<NR,NC>``: tensor = (pixel - avg) / 256, planar RGB."""

    avg_red: np.float32
    avg_green: np.float32
    avg_blue: np.float32
    nr: int
    nc: int


@dataclass
class InputRgbImagePyramid:
    """``input_rgb_image_pyramid<pyramid_down<N>>``: normalisation like the sized input,
    then all pyramid levels are tiled into one tensor (see
    :func:`activeface.server.onnx.runtime.tiled_pyramid`)."""

    avg_red: np.float32
    avg_green: np.float32
    avg_blue: np.float32
    pyramid_padding: int
    pyramid_outer_padding: int
    pyramid_down: int  # N of pyramid_down<N>; not stored in the file (part of the C++ type)


@dataclass
class LossMetric:
    margin: float
    dist_thresh: float


@dataclass
class BoxOverlapTester:
    """dlib ``test_box_overlap``: boxes a, b (integer, inclusive corners) overlap iff
    ``area(a & b) / area(bounding box of a and b) > iou_thresh`` or ``area(a & b) / area(a)``
    or ``area(a & b) / area(b) > percent_covered_thresh``.  Note the denominator of the first
    ratio is the *bounding rectangle* area, not the area of the union."""

    iou_thresh: float
    percent_covered_thresh: float


@dataclass
class DetectorWindow:
    """Size in pixels of one MMOD sliding window (at pyramid level 0)."""

    width: int
    height: int
    label: str = ""


@dataclass
class MmodOptions:
    detector_windows: list[DetectorWindow]
    loss_per_false_alarm: float
    loss_per_missed_target: float
    truth_match_iou_threshold: float
    overlaps_nms: BoxOverlapTester
    overlaps_ignore: BoxOverlapTester
    assume_image_pyramid: bool = True
    use_bounding_box_regression: bool = False
    bbr_lambda: float = 100.0
    version: int = 0


@dataclass
class LossMmod:
    options: MmodOptions


Layer = (
    ConvLayer | AffineLayer | ReluLayer | FcLayer | PoolLayer | AddPrevLayer | TagLayer | SkipLayer
)


@dataclass
class DlibNet:
    """A parsed network.

    ``layers`` is in *forward* order (the layer right above the input first, the layer
    feeding the loss last).  Tag/skip layers appear as :class:`TagLayer`/:class:`SkipLayer`.
    ``file_size`` is the size of the parsed file in bytes.
    """

    input: InputRgbImageSized | InputRgbImagePyramid
    layers: list[Layer]
    loss: LossMetric | LossMmod
    file_size: int = 0
