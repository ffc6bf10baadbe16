"""CDR codec of the ROS 2 messages ``activeface ros2`` speaks, and ROS images to RGB8.

A payload is what DDS carries and zenoh-bridge-ros2dds forwards as is: the 4-byte encapsulation
header (``00 01 00 00``: CDR little-endian, what this module writes; ``00 00 00 00``, big-endian,
is read too), then the CDR (XCDR1) body. The codec is rosbags' typestore with ROS 2 Humble's
definitions: ``sensor_msgs/msg/Image``, ``sensor_msgs/msg/CompressedImage``,
``geometry_msgs/msg/Twist`` and ``std_msgs/msg/String`` are the same in Humble, Iron, Jazzy and
Kilted, so their bytes are too.

Every decoder raises :class:`activeface.protocol.MessageError` on anything malformed: a payload
rosbags cannot read, an unsupported encoding, sizes that do not add up, too many pixels.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, cast

import numpy as np
from numpy.typing import NDArray
from PIL import Image, UnidentifiedImageError
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.stores.ros2_humble import (
    geometry_msgs__msg__Twist,
    geometry_msgs__msg__Vector3,
    sensor_msgs__msg__CompressedImage,
    sensor_msgs__msg__Image,
    std_msgs__msg__Header,
    std_msgs__msg__String,
)

from activeface.protocol import INT64_MAX, MessageError
from activeface.robots.frames import MAX_SIDE_PX, fit_frame

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
TWIST = "geometry_msgs/msg/Twist"
STRING = "std_msgs/msg/String"

#: Bytes of an Image message besides its pixels: the header's frame id and the encoding string
#: (a few dozen bytes in practice) and the fixed fields.
_IMAGE_OVERHEAD_BYTES = 4096

#: Each supported ``Image.encoding``: its channels, and whether its first three are in BGR order
#: (an alpha channel is dropped; mono8's single channel is repeated three times).
ENCODINGS: dict[str, tuple[int, bool]] = {
    "rgb8": (3, False),
    "bgr8": (3, True),
    "rgba8": (4, False),
    "bgra8": (4, True),
    "mono8": (1, False),
}


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """rosbags' typestore of ROS 2 Humble (built once: it parses every definition)."""
    return get_typestore(Stores.ROS2_HUMBLE)


def to_rgb(pixels: NDArray[np.uint8], bgr: bool) -> NDArray[np.uint8]:
    """(H, W, 3) RGB8 of ``pixels`` (H, W, C) in a ROS layout: channels past the third dropped,
    BGR reversed, one channel repeated. A new contiguous array."""
    height_px, width_px, channels = pixels.shape
    colour = pixels[:, :, : min(channels, 3)]
    if bgr:
        colour = colour[:, :, ::-1]
    return np.ascontiguousarray(np.broadcast_to(colour, (height_px, width_px, 3)))


@dataclass(frozen=True)
class RosImage:
    """A decoded ROS image: ``pixels`` (H, W, C) uint8 in the ROS encoding's layout (for a raw
    Image, a read-only view of the payload), ``bgr`` whether its colours are in BGR order, and
    ``stamp_ns`` its header stamp in ns."""

    pixels: NDArray[np.uint8]
    bgr: bool
    stamp_ns: int

    def rgb(self) -> NDArray[np.uint8]:
        """The full image as (H, W, 3) RGB8."""
        return to_rgb(self.pixels, self.bgr)


def max_payload_bytes(max_pixels: int) -> int:
    """The largest image payload worth decoding: an RGBA8 image of ``max_pixels`` plus the
    message's other fields (a JPEG of that many pixels is far smaller)."""
    return max_pixels * 4 + _IMAGE_OVERHEAD_BYTES


def _deserialize(payload: bytes, typename: str) -> object:
    try:
        return typestore().deserialize_cdr(payload, typename)
    except SerdeError as error:
        raise MessageError(f"bad {typename} CDR: {error}") from None


def header_stamp_ns(header: std_msgs__msg__Header) -> int:
    """The header's stamp in ns (ROS time: since the Unix epoch unless the system runs on
    simulated time); a negative one (before 1970) is malformed."""
    stamp_ns = header.stamp.sec * 1_000_000_000 + header.stamp.nanosec
    if not 0 <= stamp_ns <= INT64_MAX:
        raise MessageError(f"header stamp {header.stamp.sec} s is out of range")
    return stamp_ns


def _check_size(width_px: int, height_px: int, max_pixels: int) -> None:
    if not (0 < width_px <= MAX_SIDE_PX and 0 < height_px <= MAX_SIDE_PX):
        raise MessageError(f"image of {width_px}x{height_px} pixels")
    if width_px * height_px > max_pixels:
        raise MessageError(
            f"image of {width_px}x{height_px} is over the limit of {max_pixels} pixels"
        )


def image_pixels(message: sensor_msgs__msg__Image, max_pixels: int) -> RosImage:
    """The pixels of a decoded ``sensor_msgs/msg/Image`` (a view: each row's padding left out)."""
    width_px, height_px = message.width, message.height
    _check_size(width_px, height_px, max_pixels)
    try:
        channels, bgr = ENCODINGS[message.encoding]
    except KeyError:
        raise MessageError(f"unsupported image encoding {message.encoding[:32]!r}") from None
    row_bytes = width_px * channels
    if message.step < row_bytes:
        raise MessageError(f"step {message.step} is shorter than a row ({row_bytes} bytes)")
    data = message.data
    if data.size != message.step * height_px:
        raise MessageError(f"{data.size} data bytes, expected step * height")
    rows = data.reshape(height_px, message.step)[:, :row_bytes]
    pixels = rows.reshape(height_px, width_px, channels)
    return RosImage(pixels, bgr, header_stamp_ns(message.header))


def decode_image(payload: bytes, max_pixels: int) -> RosImage:
    """A ``sensor_msgs/msg/Image`` payload in one of the :data:`ENCODINGS`."""
    if len(payload) > max_payload_bytes(max_pixels):
        raise MessageError(f"image payload of {len(payload)} bytes is over the limit")
    message = cast(sensor_msgs__msg__Image, _deserialize(payload, IMAGE))
    return image_pixels(message, max_pixels)


def decode_compressed_image(payload: bytes, max_pixels: int) -> RosImage:
    """A ``sensor_msgs/msg/CompressedImage`` payload holding a JPEG, as RGB8. The JPEG's header
    size is checked against ``max_pixels`` before a pixel is decoded; the pixels are RGB."""
    if len(payload) > max_payload_bytes(max_pixels):
        raise MessageError(f"image payload of {len(payload)} bytes is over the limit")
    message = cast(sensor_msgs__msg__CompressedImage, _deserialize(payload, COMPRESSED_IMAGE))
    stamp_ns = header_stamp_ns(message.header)
    try:
        with warnings.catch_warnings():
            # The size check below replaces Pillow's decompression-bomb warning.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            jpeg = Image.open(io.BytesIO(message.data.tobytes()), formats=["JPEG"])
        with jpeg:
            _check_size(jpeg.width, jpeg.height, max_pixels)
            rgb = np.asarray(jpeg.convert("RGB"), dtype=np.uint8)
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as error:
        raise MessageError(f"CompressedImage is no readable JPEG: {error}") from None
    return RosImage(rgb, False, stamp_ns)


def policy_frame(image: RosImage, width_px: int, height_px: int) -> NDArray[np.uint8]:
    """``image`` as a (height_px, width_px, 3) RGB8 policy frame: fitted as a camera's frame is
    (:func:`activeface.robots.frames.fit_frame`: centre crop, area resize), then
    :func:`to_rgb`. Fitting first in the image's own layout costs the colour conversion only
    the small frame's pixels."""
    channels = min(image.pixels.shape[2], 3)  # an alpha channel is never resized
    return to_rgb(fit_frame(image.pixels[:, :, :channels], width_px, height_px), image.bgr)


def encode_twist(linear_x: float, linear_y: float, angular_z: float) -> bytes:
    """A ``geometry_msgs/msg/Twist`` payload (m/s along the body's x forward and y left, rad/s
    about z up, REP 103); the other three components are zero."""
    twist = geometry_msgs__msg__Twist(
        linear=geometry_msgs__msg__Vector3(x=linear_x, y=linear_y, z=0.0),
        angular=geometry_msgs__msg__Vector3(x=0.0, y=0.0, z=angular_z),
    )
    return bytes(typestore().serialize_cdr(twist, TWIST))


def encode_string(text: str) -> bytes:
    """A ``std_msgs/msg/String`` payload."""
    return bytes(typestore().serialize_cdr(std_msgs__msg__String(data=text), STRING))
