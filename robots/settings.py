"""Settings of the robot drivers (``activeface camera``, ``mavlink``, ``ros2``; light: pydantic
only). Every field is also ``ACTIVEFACE_<FIELD>``; a flag given wins over it."""

from __future__ import annotations

import re
from typing import Annotated, Literal

from pydantic import BaseModel, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from activeface.actions import ARC_STEP_DEG, STEP_M
from activeface.config import JsonOutput, cli, parse_size
from activeface.zenoh_session import DEFAULT_DRONE, ZenohSettings

#: How a camera/hires reply carries the full frame (its FrameInfo.encoding).
HiresEncoding = Literal["jpeg", "rgb8"]


class _DriverSettings(BaseSettings, ZenohSettings):
    """What every robot driver takes besides its Zenoh session: its drone and metrics port."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    drone: str = Field(default=DEFAULT_DRONE, description="Drone id: the <drone> of every key.")
    metrics_port: int = Field(default=0, ge=0, le=65535, description="Prometheus; 0: off.")


class _PublishedFrames(BaseModel):
    """The camera keys of a driver that publishes a camera (docs/robots.md, "Frames")."""

    policy_width_px: int = Field(
        default=400, gt=0, le=4096, description="camera/rgb width (the policy camera's)."
    )
    policy_height_px: int = Field(default=300, gt=0, le=4096, description="camera/rgb height.")
    hires_encoding: HiresEncoding = Field(
        default="jpeg",
        description="camera/hires replies: the full frame as a JPEG (--jpeg-quality) or rgb8.",
    )
    jpeg_quality: int = Field(
        default=90, ge=1, le=100, description="JPEG quality (1-100) of the camera/hires replies."
    )


class _Steps(BaseModel):
    """The moves a driver makes of the actions, and the range limits that refuse them. The
    step defaults are the ones the policies were trained with (activeface.actions)."""

    step_m: float = Field(
        default=STEP_M, gt=0, le=1, description="Distance of a forward or backward move."
    )
    arc_step_deg: float = Field(
        default=ARC_STEP_DEG,
        gt=0,
        le=90,
        description="Angle around the person of a left or right move.",
    )
    min_range_m: float = Field(
        default=0.5, gt=0, description="Geofence: a forward move to a range below this is refused."
    )
    max_range_m: float = Field(
        default=20.0, gt=0, description="Geofence: a backward move beyond this range is refused."
    )


class CameraSettings(_PublishedFrames, _DriverSettings):
    """``activeface camera``: an OpenCV source (V4L2 device, video file, RTSP/HTTP stream or
    GStreamer pipeline) published as ``camera/rgb`` at the policy size, with ``camera/hires``
    answering with the newest frame at the source's size (docs/robots.md, "Camera")."""

    source: str = Field(
        min_length=1,
        max_length=4096,
        description="A V4L2 device (0, /dev/video0), a video file, an rtsp://, rtsps://, http:// "
        "or https:// URL, or gst:PIPELINE ending in appsink.",
        json_schema_extra=cli(metavar="SRC"),
    )
    loop: bool = Field(
        default=False, description="A file source: start again at its end (off: exit after it)."
    )
    fps: float | None = Field(
        default=None,
        gt=0,
        le=240,
        description="Frames/s: the rate a file is read at, the most a live source is published "
        "at (default: the source's CAP_PROP_FPS).",
    )
    capture_width_px: int = Field(
        default=0, ge=0, le=16384, description="A V4L2 device: the width to ask for (0: its own)."
    )
    capture_height_px: int = Field(
        default=0, ge=0, le=16384, description="A V4L2 device: the height to ask for (0: its own)."
    )
    capture_fourcc: str | None = Field(
        default=None,
        pattern=r"^[0-9A-Za-z]{4}$",
        description="A V4L2 device: the pixel format to ask for, e.g. MJPG (default: its own).",
    )
    open_timeout_s: float = Field(
        default=5.0, gt=0, le=120, description="A stream: the most an open (or reopen) may take."
    )
    read_timeout_s: float = Field(
        default=5.0, gt=0, le=120, description="A stream or device: the most one frame may take."
    )
    reconnect_initial_s: float = Field(
        default=0.5, gt=0, le=60, description="The first wait before reopening a lost stream."
    )
    reconnect_max_s: float = Field(
        default=10.0, gt=0, le=600, description="The longest wait between reopen attempts."
    )

    @model_validator(mode="after")
    def _backoff_in_order(self) -> CameraSettings:
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError("reconnect_max_s must be at least reconnect_initial_s")
        return self


_BenchSide = Annotated[int, Field(ge=16, le=4096)]


class CameraBenchOptions(JsonOutput):
    """``activeface bench camera``: a video file through ``activeface camera`` to a Zenoh
    subscriber; capture-to-receipt latency."""

    source: str | None = Field(
        default=None,
        description="A camera source (as --source of activeface camera; default: a video "
        "file written first at --size and --fps).",
        json_schema_extra=cli(metavar="SRC"),
    )
    frames: int = Field(
        default=300, ge=20, le=100_000, description="Frames written (or received from --source)."
    )
    fps: float = Field(default=30.0, gt=0, le=240, description="The written file's frame rate.")
    size: tuple[_BenchSide, _BenchSide] = Field(
        default=(1280, 720),
        description="The written file's frame size.",
        json_schema_extra=cli(parse=parse_size, metavar="WxH"),
    )
    warmup_frames: int = Field(
        default=10, ge=0, le=1000, description="Received frames left out of the latencies."
    )


#: A flight controller link: ``udpin://HOST:PORT`` (listen), ``udpout://HOST:PORT``,
#: ``tcp://HOST:PORT`` or ``serial://DEVICE[:BAUD]`` (docs/robots.md).
MAVLINK_URL_PATTERN = r"^((udpin|udpout|tcp)://[^\s:/]+:[0-9]{1,5}|serial://[^\s:]+(:[0-9]{1,7})?)$"


class MavlinkSettings(_Steps, _DriverSettings):
    """``activeface mavlink``: ``cmd`` to MAVLink setpoints, the vehicle's telemetry back
    (docs/robots.md, "Flight controller")."""

    connect: str = Field(
        default="udpin://0.0.0.0:14540",
        description="The flight controller: udpin://HOST:PORT (listen; PX4 SITL sends to "
        "14540), udpout://HOST:PORT, tcp://HOST:PORT (ArduPilot SITL: 5760) or "
        "serial://DEVICE[:BAUD].",
        json_schema_extra=cli(metavar="URL"),
    )
    connect_timeout_s: float = Field(
        default=10.0,
        gt=0,
        le=600,
        description="No vehicle heartbeat within this long after start: exit 2.",
    )
    system_id: int = Field(default=1, ge=1, le=255, description="Our MAVLink system id.")
    component_id: int = Field(
        default=191, ge=1, le=255, description="Our component id (191: onboard computer)."
    )
    range_m: float = Field(
        default=3.0,
        gt=0,
        le=1000,
        description="Distance to the person when the adapter takes control (the arc radius), "
        "changed by forward/backward moves, replaced by a forward rangefinder's reading.",
    )
    min_altitude_m: float = Field(
        default=1.0, ge=-1000, le=10000, description="Geofence: lowest altitude (above origin)."
    )
    max_altitude_m: float = Field(
        default=10.0, ge=-1000, le=10000, description="Geofence: highest altitude."
    )
    max_setpoint_hz: float = Field(
        default=10.0,
        gt=2,
        le=50,
        description="Setpoints per second: the hold stream's rate and at most one move each "
        "(PX4 leaves OFFBOARD below 2 Hz).",
    )
    cmd_timeout_s: float = Field(
        default=2.0, gt=0, le=60, description="No command for this long: hold (reported)."
    )
    heartbeat_timeout_s: float = Field(
        default=3.0, gt=0, le=60, description="No vehicle heartbeat for this long: hold."
    )
    telemetry_hz: float = Field(
        default=5.0, gt=0, le=50, description="vehicle messages published per second."
    )

    @field_validator("connect")
    @classmethod
    def _link_url(cls, url: str) -> str:
        if not re.fullmatch(MAVLINK_URL_PATTERN, url):
            raise ValueError(
                f"{url!r} is none of udpin://HOST:PORT, udpout://HOST:PORT, tcp://HOST:PORT, "
                "serial://DEVICE[:BAUD]"
            )
        return url

    @model_validator(mode="after")
    def _fences(self) -> MavlinkSettings:
        if not self.min_range_m <= self.range_m <= self.max_range_m:
            raise ValueError("need min_range_m <= range_m <= max_range_m")
        if self.min_altitude_m >= self.max_altitude_m:
            raise ValueError("need min_altitude_m < max_altitude_m")
        return self


#: A fully qualified ROS 2 topic name (no ``~`` or ``{}`` substitutions), e.g. ``/cmd_vel``.
_ROS_TOPIC = r"^(/[A-Za-z_][A-Za-z0-9_]*)+$"
_TOPIC = cli(metavar="TOPIC")


class Ros2Settings(_Steps, _PublishedFrames, _DriverSettings):
    """``activeface ros2``: ROS 2 topics (CDR over Zenoh, the keys of zenoh-bridge-ros2dds) to
    and from the activeface keys (docs/ros2.md)."""

    ros_namespace: str = Field(
        default="/",
        pattern=r"^/$|" + _ROS_TOPIC,
        json_schema_extra=cli(metavar="NAMESPACE"),
        description="The zenoh-bridge-ros2dds namespace (its --namespace, e.g. /bot1): the "
        "prefix of every ROS key; / for none.",
    )
    image_topic: str = Field(
        default="/camera/image_raw",
        pattern=_ROS_TOPIC,
        description="The camera topic in.",
        json_schema_extra=_TOPIC,
    )
    image_format: Literal["raw", "compressed"] = Field(
        default="raw",
        description="raw: sensor_msgs/msg/Image (rgb8, bgr8, rgba8, bgra8, mono8); compressed: "
        "sensor_msgs/msg/CompressedImage holding a JPEG (e.g. /camera/image_raw/compressed).",
    )
    cmd_topic: str = Field(
        default="/cmd_vel",
        pattern=_ROS_TOPIC,
        description="geometry_msgs/msg/Twist out: one step per activeface command.",
        json_schema_extra=_TOPIC,
    )
    recognition_topic: str = Field(
        default="/activeface/recognition",
        pattern=r"^$|" + _ROS_TOPIC,
        description="std_msgs/msg/String out: each recognition event's JSON; empty: off.",
        json_schema_extra=_TOPIC,
    )
    max_image_pixels: int = Field(
        default=3840 * 2160,
        gt=0,
        le=16384 * 16384,
        description="ROS images with more pixels (or a larger payload than such an RGBA8 image) "
        "are dropped as malformed before decoding (3840x2160: 4K UHD).",
    )
    step_s: float = Field(
        default=1.0, gt=0, le=10, description="Duration of a step (speed: step / step_s)."
    )
    settle_s: float = Field(
        default=0.3,
        ge=0,
        le=10,
        description="After a step, images are held back this long (the robot settles).",
    )
    start_range_m: float = Field(
        default=3.0,
        gt=0,
        description="Distance to the person at start: the arc radius, updated by each "
        "forward/backward step (dead reckoning).",
    )
    cmd_rate_hz: float = Field(
        default=10.0, gt=0, le=100, description="A step's Twist is repeated at this rate."
    )
    cmd_timeout_s: float = Field(
        default=2.0,
        gt=0,
        le=60,
        description="No command for this long: a zero Twist, repeated every such period.",
    )

    @model_validator(mode="after")
    def _consistent(self) -> Ros2Settings:
        if not self.min_range_m <= self.start_range_m <= self.max_range_m:
            raise ValueError("need min_range_m <= start_range_m <= max_range_m")
        if self.step_s >= self.cmd_timeout_s:
            raise ValueError("step_s must be shorter than cmd_timeout_s")
        return self
