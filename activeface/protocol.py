"""The Zenoh contract between drones (real or simulated), edge processes and tools.

Key expressions (``<drone>`` is the drone id):

- ``activeface/<drone>/camera/rgb``: payload raw RGB8 bytes, row-major, H x W x 3 (or JPEG);
  attachment a UTF-8 JSON :class:`FrameInfo`.
- ``activeface/<drone>/camera/hires``: queryable; each reply has the same layout.
- ``activeface/<drone>/cmd``: payload a UTF-8 JSON :class:`Command`.
- ``activeface/<drone>/recognition``: payload a UTF-8 JSON :class:`RecognitionEvent`.
- ``activeface/<drone>/state``: payload a UTF-8 JSON :class:`DroneState` (simulator ground truth,
  for evaluation only).
- ``activeface/<drone>/vehicle``: payload a UTF-8 JSON :class:`VehicleState` (a real flight
  controller's telemetry, from ``activeface mavlink``).

Decoders raise :class:`MessageError` on anything malformed; receivers count and drop those.
"""

from __future__ import annotations

import io
import json
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Literal, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray
from PIL import Image, UnidentifiedImageError
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationError

PREFIX = "activeface"
# Frame ids and stamps are int64 on the wire: what C, Rust and numpy receivers hold, and what
# the edge can still turn into a float (a bigger number would raise inside its loop).
INT64_MAX = 2**63 - 1
#: A JSON message (command, state, event, reset, vehicle) larger than this is malformed; the
#: largest real one, a command with its probabilities, is ~200 bytes.
MAX_JSON_BYTES = 64 * 1024


def key(drone_id: str, topic: str) -> str:
    """Key expression of ``topic`` (e.g. ``"camera/rgb"``) for ``drone_id``."""
    if not drone_id or any(c in drone_id for c in "/*$?#"):
        raise ValueError(f"drone id must be a non-empty key chunk without / * $ ? #: {drone_id!r}")
    return f"{PREFIX}/{drone_id}/{topic}"


CAMERA_RGB = "camera/rgb"
CAMERA_HIRES = "camera/hires"
CMD = "cmd"
RECOGNITION = "recognition"
STATE = "state"
SIM_RESET = "sim/reset"
VEHICLE = "vehicle"


class MessageError(ValueError):
    """A message that does not follow the contract (bad JSON, fields, sizes or encoding)."""


class _Message(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)

    def to_json_bytes(self) -> bytes:
        return self.model_dump_json().encode()


class FrameInfo(_Message):
    """Attachment of a camera frame."""

    frame_id: int = Field(ge=0, le=INT64_MAX)
    width: int = Field(gt=0, le=16384)
    height: int = Field(gt=0, le=16384)
    encoding: Literal["rgb8", "jpeg"] = "rgb8"
    stamp_ns: int = Field(ge=0, le=INT64_MAX, description="Capture time, ns since the Unix epoch.")
    run_id: int = Field(
        default=0,
        ge=0,
        le=INT64_MAX,
        description="The drone process's run (e.g. its start time in ns): frame ids increase "
        "within a run; a restarted drone sends a new one (0: unknown, a frame id 0 starts a run).",
    )


class Command(_Message):
    """An action for the drone, chosen from the frame ``frame_id``."""

    frame_id: int = Field(ge=0, le=INT64_MAX)
    action: int
    action_name: str = ""
    probs: list[float] = Field(default_factory=list)
    policy_ms: float = 0.0
    recognize: bool = Field(
        default=True,
        # "recognise": the spelling of the release that added the field, still read.
        validation_alias=AliasChoices("recognize", "recognise"),
        description="For a stay: whether the edge runs recognition on it (false: a hover).",
    )


class Pose(_Message):
    """Drone pose around the person: ``radius_m`` from the eyes' vertical axis, ``arc_deg``
    around it (0: in front of the face, positive towards the person's left)."""

    radius_m: float
    arc_deg: float
    x_m: float
    y_m: float
    z_m: float
    heading_deg: float = Field(description="Camera heading in the world, degrees from +x.")


class DroneState(_Message):
    """Simulator ground truth after a frame (never read by the edge)."""

    frame_id: int = Field(ge=0)
    pose: Pose
    person: str
    person_yaw_deg: float
    actions_applied: int
    actions_rejected: int = Field(description="Unknown or malformed commands dropped so far.")


class SimReset(_Message):
    """A query on the simulator's ``sim/reset`` queryable: start a new episode.

    Simulation only (evaluation and demos), like ``state``; a real drone has no such key. The reply
    is the :class:`DroneState` of the first frame of the new episode.
    """

    person: int | None = Field(
        default=None, ge=0, description="Index under the node's people root; None: keep."
    )
    distance_m: float = Field(gt=0, le=1000, description="Start distance, snapped to the grid.")
    arc_deg: float = Field(default=0.0, ge=-3600, le=3600, description="Start angle; 0: frontal.")
    seed: int | None = Field(
        default=None, ge=0, description="Person heading and light; None: heading 0, default light."
    )


class RecognitionEvent(_Message):
    """The outcome of one recognition call made on a *stay*."""

    frame_id: int = Field(ge=0)
    identity: str | None
    distance: float | None
    confidence: float
    latency_ms: float
    faces: int = 0
    error: str | None = None


class VehicleState(_Message):
    """A flight controller's telemetry and the MAVLink adapter's own state (``vehicle``).

    Positions are the autopilot's local NED frame (metres from its local origin: north, east,
    down); angles in degrees, yaw clockwise from north. None: not received yet."""

    stamp_ns: int = Field(ge=0, le=INT64_MAX, description="Publication time, ns since epoch.")
    connected: bool = Field(description="A vehicle heartbeat within the heartbeat timeout.")
    autopilot: Literal["px4", "ardupilot", "other"]
    mode: str = Field(description="The flight mode's name, e.g. OFFBOARD, GUIDED.")
    armed: bool
    in_control: bool = Field(description="Connected, armed, in OFFBOARD/GUIDED: moves apply.")
    hold: Literal["not_in_control", "heartbeat_lost", "cmd_timeout"] | None = Field(
        description="Why the setpoint is held (None: following commands)."
    )
    north_m: float | None = None
    east_m: float | None = None
    down_m: float | None = None
    roll_deg: float | None = None
    pitch_deg: float | None = None
    yaw_deg: float | None = None
    battery_v: float | None = None
    battery_pct: float | None = Field(default=None, description="Remaining charge, 0-100.")
    range_m: float = Field(description="Estimated horizontal distance to the person.")
    range_source: Literal["configured", "sensor"]
    target_north_m: float | None = None
    target_east_m: float | None = None
    target_down_m: float | None = None
    target_yaw_deg: float | None = None
    moves_applied: int = Field(ge=0)
    moves_refused: int = Field(ge=0)
    commands_malformed: int = Field(ge=0)


MessageT = TypeVar("MessageT", bound=_Message)


def decode_json(model: type[MessageT], data: bytes | None) -> MessageT:
    """Parse ``data`` (UTF-8 JSON) as ``model``; :class:`MessageError` when it does not fit.

    Strict: an integer field takes only a JSON integer (not ``"7"``, ``true`` or ``7.0``); a
    float field takes any JSON number."""
    if data is None:
        raise MessageError(f"missing {model.__name__}")
    if len(data) > MAX_JSON_BYTES:
        raise MessageError(f"{model.__name__} of {len(data)} bytes is over {MAX_JSON_BYTES}")
    try:
        return model.model_validate_json(data, strict=True)
    except (ValidationError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise MessageError(f"bad {model.__name__}: {error}") from None


class Payload(Protocol):
    """A transport's payload (``zenoh.ZBytes``): its size known before it is copied out."""

    def __len__(self) -> int: ...

    def to_bytes(self) -> bytes: ...


def decode_payload(model: type[MessageT], payload: Payload) -> MessageT:
    """:func:`decode_json` of a received payload whose size is checked before it is copied
    out of the transport (a 50 MB "command" costs its sender, not the receiver)."""
    if len(payload) > MAX_JSON_BYTES:
        raise MessageError(f"{model.__name__} of {len(payload)} bytes is over {MAX_JSON_BYTES}")
    return decode_json(model, payload.to_bytes())


def encode_frame(
    image: NDArray[np.uint8], frame_id: int, stamp_ns: int, run_id: int = 0
) -> tuple[bytes, bytes]:
    """(payload, attachment) of an RGB8 frame of shape (H, W, 3)."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected uint8 (H, W, 3), got {image.dtype} {image.shape}")
    height, width = image.shape[:2]
    info = FrameInfo(
        frame_id=frame_id, width=width, height=height, stamp_ns=stamp_ns, run_id=run_id
    )
    return np.ascontiguousarray(image).tobytes(), info.to_json_bytes()


def decode_frame(
    payload: bytes, attachment: bytes | None, max_pixels: int | None = None
) -> tuple[NDArray[np.uint8], FrameInfo]:
    """The (H, W, 3) uint8 image and its info: :func:`check_frame`, then :func:`decode_pixels`."""
    info = check_frame(payload, attachment, max_pixels)
    return decode_pixels(payload, info), info


def check_frame(
    payload: bytes, attachment: bytes | None, max_pixels: int | None = None
) -> FrameInfo:
    """The frame's info, checked against its payload without decoding a pixel (cheap enough
    for a Zenoh callback).

    ``max_pixels``: a frame declaring more (``width * height``), or whose payload is larger than
    such a frame's RGB8 bytes, is a :class:`MessageError`. A JPEG's own header must declare the
    size the info does: a few bytes can claim a 65535x65535 image, and Pillow refuses only the
    largest of those."""
    info = decode_json(FrameInfo, attachment)
    if max_pixels is not None:
        if info.width * info.height > max_pixels:
            raise MessageError(
                f"frame of {info.width}x{info.height} is over the limit of {max_pixels} pixels"
            )
        check_payload_size(len(payload), max_pixels)
    if info.encoding == "jpeg":
        with _open_jpeg(payload) as jpeg:
            if jpeg.size != (info.width, info.height):
                raise MessageError(
                    f"JPEG is {jpeg.size[0]}x{jpeg.size[1]}, info says {info.width}x{info.height}"
                )
        return info
    expected = info.width * info.height * 3
    if len(payload) != expected:
        raise MessageError(f"rgb8 frame has {len(payload)} bytes, expected {expected}")
    return info


def check_payload_size(size_bytes: int, max_pixels: int) -> None:
    """A frame payload larger than an RGB8 frame of ``max_pixels`` is a :class:`MessageError`
    (a receiver can check this before it copies the payload out of its transport)."""
    if size_bytes > max_pixels * 3:
        raise MessageError(f"frame payload of {size_bytes} bytes is over the limit")


def decode_pixels(payload: bytes, info: FrameInfo) -> NDArray[np.uint8]:
    """The (H, W, 3) uint8 image of a frame that passed :func:`check_frame` with ``info``."""
    if info.encoding == "jpeg":
        with _open_jpeg(payload) as jpeg:
            try:
                image = np.asarray(jpeg.convert("RGB"), dtype=np.uint8)
            except OSError as error:
                raise MessageError(f"bad JPEG frame: {error}") from None
        if image.shape[:2] != (info.height, info.width):
            raise MessageError(f"JPEG decoded to {image.shape[1]}x{image.shape[0]}")
        return image
    return np.frombuffer(payload, dtype=np.uint8).reshape(info.height, info.width, 3)


@contextmanager
def _open_jpeg(payload: bytes) -> Iterator[Image.Image]:
    """The JPEG opened (its header read, no pixel decoded); MessageError when it is none."""
    try:
        with warnings.catch_warnings():
            # The caller's own size checks replace Pillow's decompression-bomb warning.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            jpeg = Image.open(io.BytesIO(payload), formats=["JPEG"])
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as error:
        raise MessageError(f"bad JPEG frame: {error}") from None
    with jpeg:
        yield jpeg
