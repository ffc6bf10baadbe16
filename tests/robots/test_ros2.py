"""``activeface ros2``: ROS 2 messages as CDR on zenoh-bridge-ros2dds keys, to and from the
contract.

The bridge encodes and decodes CDR with rosbags; this test speaks to it with another
implementation, pycdr2 (its own dataclasses of the ROS 2 definitions below), so a shared bug in
one codec cannot hide. The process tests run the real bridge (``python -P -m activeface ros2``)
against one more Zenoh participant, this test, standing in for zenoh-bridge-ros2dds: it
publishes CDR images on ``camera/image_raw`` and reads CDR Twists from ``cmd_vel``, as the
bridge in front of a ROS 2 system would.
"""

from __future__ import annotations

import builtins
import io
import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import astuple, dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from PIL import Image as PILImage
from pycdr2 import IdlStruct
from pycdr2.types import float64, int32, sequence, uint8, uint32

from activeface import protocol
from activeface.actions import Action
from activeface.cli import main
from activeface.process import ChildProcess, free_port
from activeface.protocol import Command, FrameInfo, MessageError, RecognitionEvent
from activeface.robots import ros2_cdr
from activeface.robots.frames import fit_frame
from activeface.robots.ros2 import STAY, StepPlanner, Velocity, ros_key
from activeface.zenoh_session import ZenohSettings, open_session

# -- the ROS 2 definitions, for pycdr2 -----------------------------------------------------------
# pycdr2 resolves each annotation by its name in this module (they are strings here): `str` by
# its full name, and the sequence through an alias.

Bytes = sequence[uint8]


@dataclass
class Time(IdlStruct, typename="builtin_interfaces/msg/Time"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs/msg/Header"):
    stamp: Time
    frame_id: builtins.str


@dataclass
class Image(IdlStruct, typename="sensor_msgs/msg/Image"):
    header: Header
    height: uint32
    width: uint32
    encoding: builtins.str
    is_bigendian: uint8
    step: uint32
    data: Bytes


@dataclass
class CompressedImage(IdlStruct, typename="sensor_msgs/msg/CompressedImage"):
    header: Header
    format: builtins.str
    data: Bytes


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs/msg/Vector3"):
    x: float64
    y: float64
    z: float64


@dataclass
class Twist(IdlStruct, typename="geometry_msgs/msg/Twist"):
    linear: Vector3
    angular: Vector3


@dataclass
class String(IdlStruct, typename="std_msgs/msg/String"):
    data: builtins.str


# -- test images ---------------------------------------------------------------------------------

POLICY_W, POLICY_H = 160, 120  # the bridges below run with this policy size
WIDTH, HEIGHT = 640, 360  # the ROS camera: 16:9, centre-cropped to 480x360 (4:3), then 3:1
MARGIN_RGB = (255, 0, 255)  # the columns the crop cuts off
ENCODINGS = ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"]


def _cells(seed: int) -> NDArray[np.uint8]:
    """The policy frame every test image must become: (120, 160, 3) random colours."""
    return np.random.default_rng(seed).integers(0, 256, (POLICY_H, POLICY_W, 3), dtype=np.uint8)


def _camera_rgb(cells: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """A 640x360 image whose centred 480x360 is ``cells`` blown up 3x (so the area resize gives
    them back exactly), with magenta margins."""
    image = np.empty((HEIGHT, WIDTH, 3), np.uint8)
    image[:] = MARGIN_RGB
    image[:, 80:560] = cells.repeat(3, axis=0).repeat(3, axis=1)
    return image


def _smooth_rgb() -> NDArray[np.uint8]:
    """A 640x360 gradient: JPEG at quality 90 or 95 keeps it within a few levels (noise would
    not)."""
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH]
    return np.stack([xs * 255 // WIDTH, ys * 255 // HEIGHT, (xs + ys) % 256], axis=2).astype(
        np.uint8
    )


def _grey(rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    grey: NDArray[np.uint8] = rgb.mean(axis=2).astype(np.uint8)
    return grey


def _as_encoding(rgb: NDArray[np.uint8], encoding: str) -> NDArray[np.uint8]:
    """``rgb`` (H, W, 3) in a ROS encoding's channel layout (alpha: a ramp, to be dropped)."""
    alpha = np.arange(rgb.shape[0] * rgb.shape[1], dtype=np.uint32).astype(np.uint8)
    alpha = alpha.reshape(rgb.shape[0], rgb.shape[1], 1)
    if encoding == "mono8":
        return _grey(rgb)[..., None]
    colour = rgb[..., ::-1] if encoding.startswith("bgr") else rgb
    return np.concatenate([colour, alpha], axis=2) if encoding.endswith("a8") else colour


def _image_cdr(
    pixels: NDArray[np.uint8],
    encoding: str,
    stamp_ns: int,
    padding: int = 0,
    step: int | None = None,
) -> bytes:
    """A sensor_msgs/msg/Image of ``pixels`` (H, W, C) serialised by pycdr2; ``padding`` bytes
    of garbage end each row."""
    height, width, channels = pixels.shape
    rows = pixels.reshape(height, width * channels)
    if padding:
        rows = np.concatenate([rows, np.full((height, padding), 7, np.uint8)], axis=1)
    stamp = Time(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
    message = Image(
        Header(stamp, "camera"), height, width, encoding, 0,
        rows.shape[1] if step is None else step, rows.tobytes(),
    )  # fmt: skip
    return bytes(message.serialize())


def _jpeg(rgb: NDArray[np.uint8], image_format: str = "JPEG") -> bytes:
    buffer = io.BytesIO()
    PILImage.fromarray(rgb).save(buffer, format=image_format, quality=95)
    return buffer.getvalue()


def _compressed_cdr(data: bytes, stamp_ns: int) -> bytes:
    stamp = Time(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
    return bytes(CompressedImage(Header(stamp, "camera"), "jpeg", data).serialize())


STAMP_NS = 1_765_600_000_123_456_789


# -- CDR: pycdr2 <-> the bridge's codec, byte for byte ------------------------------------------


def test_pycdr2_images_decode_and_re_encode_to_the_same_bytes() -> None:
    rgb = _camera_rgb(_cells(0))[:4, 70:75]  # 5x4, margins and cells
    payload = _image_cdr(_as_encoding(rgb, "bgr8"), "bgr8", STAMP_NS, padding=3)
    decoded = ros2_cdr.decode_image(payload, max_pixels=100)
    assert decoded.stamp_ns == STAMP_NS
    np.testing.assert_array_equal(decoded.rgb(), rgb)
    store = ros2_cdr.typestore()
    message = store.deserialize_cdr(payload, ros2_cdr.IMAGE)
    assert bytes(store.serialize_cdr(message, ros2_cdr.IMAGE)) == payload
    assert payload[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation, as DDS sends


@pytest.mark.parametrize(
    ("linear_x", "linear_y", "angular_z"), [(0.0, 0.0, 0.0), (0.1, -2.5, 0.29), (-1e-3, 3.0, -7.0)]
)
def test_bridge_twists_decode_and_re_encode_with_pycdr2(
    linear_x: float, linear_y: float, angular_z: float
) -> None:
    payload = ros2_cdr.encode_twist(linear_x, linear_y, angular_z)
    twist = Twist.deserialize(payload)
    assert twist == Twist(Vector3(linear_x, linear_y, 0.0), Vector3(0.0, 0.0, angular_z))
    assert bytes(twist.serialize()) == payload
    assert len(payload) == 4 + 6 * 8


def test_bridge_strings_decode_and_re_encode_with_pycdr2() -> None:
    text = json.dumps({"identity": "Łukasz", "confidence": 0.5})
    payload = ros2_cdr.encode_string(text)
    assert String.deserialize(payload) == String(text)
    assert bytes(String(text).serialize()) == payload


# -- images: encodings, crop, limits -------------------------------------------------------------


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("padding", [0, 5])
def test_every_encoding_becomes_the_same_rgb(encoding: str, padding: int) -> None:
    """Full size (hires) and policy frame: the crop cuts the margins off, each 3x3 cell is one
    policy pixel."""
    cells = _cells(1)
    rgb = _camera_rgb(cells)
    payload = _image_cdr(_as_encoding(rgb, encoding), encoding, STAMP_NS, padding)
    decoded = ros2_cdr.decode_image(payload, max_pixels=WIDTH * HEIGHT)
    if encoding == "mono8":
        rgb, cells = (np.repeat(_grey(image)[..., None], 3, axis=2) for image in (rgb, cells))
    np.testing.assert_array_equal(decoded.rgb(), rgb)
    np.testing.assert_array_equal(ros2_cdr.policy_frame(decoded, POLICY_W, POLICY_H), cells)


def _bad_images() -> dict[str, bytes]:
    rgb = np.zeros((4, 6, 3), np.uint8)
    good = _image_cdr(rgb, "rgb8", STAMP_NS)
    return {
        "unsupported encoding": _image_cdr(rgb[..., :2].copy(), "16UC1", STAMP_NS),
        "yuv": _image_cdr(rgb[..., :2].copy(), "yuv422", STAMP_NS),
        "step shorter than a row": _image_cdr(rgb, "rgb8", STAMP_NS, step=17),
        "data shorter than step * height": _image_cdr(rgb, "rgb8", STAMP_NS, step=20),
        "no pixels": _image_cdr(np.zeros((0, 6, 3), np.uint8), "rgb8", STAMP_NS),
        "too many pixels": _image_cdr(np.zeros((5, 6, 3), np.uint8), "rgb8", STAMP_NS),
        "negative stamp": bytes(
            Image(Header(Time(-1, 0), ""), 4, 6, "rgb8", 0, 18, rgb.tobytes()).serialize()
        ),
        "truncated": good[:-5],
        "not CDR": b"\x00\x01\x00\x00" + b"\xff" * 64,
        "no encapsulation": b"\x07\x07",
        "payload over the limit": good + bytes(ros2_cdr.max_payload_bytes(24)),
    }


@pytest.mark.parametrize("case", list(_bad_images()))
def test_bad_images_are_malformed(case: str) -> None:
    with pytest.raises(MessageError):
        ros2_cdr.decode_image(_bad_images()[case], max_pixels=24)


_GOOD_IMAGE = _image_cdr(np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3), "rgb8", STAMP_NS)


@hypothesis_settings(max_examples=300, deadline=None, database=None)
@given(
    st.lists(st.tuples(st.integers(0, len(_GOOD_IMAGE) - 1), st.integers(0, 255)), max_size=6),
    st.integers(0, len(_GOOD_IMAGE)),
)
def test_corrupted_images_decode_or_raise_message_error(
    edits: list[tuple[int, int]], keep: int
) -> None:
    """Whatever bytes arrive, the decoder returns an image or raises MessageError (which the
    bridge counts): nothing else escapes to kill its worker."""
    data = bytearray(_GOOD_IMAGE)
    for index, value in edits:
        data[index] = value
    try:
        decoded = ros2_cdr.decode_image(bytes(data[:keep]), max_pixels=64)
    except MessageError:
        return
    assert decoded.rgb().ndim == 3 and decoded.rgb().shape[2] == 3


def test_compressed_jpegs_decode_within_the_pixel_limit() -> None:
    rgb = _smooth_rgb()
    jpeg = _jpeg(rgb)
    payload = _compressed_cdr(jpeg, STAMP_NS)
    decoded = ros2_cdr.decode_compressed_image(payload, max_pixels=WIDTH * HEIGHT)
    assert decoded.stamp_ns == STAMP_NS
    np.testing.assert_array_equal(decoded.rgb(), np.asarray(PILImage.open(io.BytesIO(jpeg))))
    assert np.abs(decoded.rgb().astype(int) - rgb).mean() < 3  # JPEG at quality 95
    with pytest.raises(MessageError, match="over the limit"):  # read from the JPEG header
        ros2_cdr.decode_compressed_image(payload, max_pixels=WIDTH * HEIGHT - 1)
    with pytest.raises(MessageError, match="no readable JPEG"):
        ros2_cdr.decode_compressed_image(_compressed_cdr(_jpeg(rgb, "PNG"), 0), WIDTH * HEIGHT)


@pytest.mark.parametrize("encoding", ["bgr8", "rgba8", "mono8"])
@pytest.mark.parametrize("size", [(1280, 800), (1279, 719), (300, 400)])
def test_ros_images_are_fitted_as_the_camera_fits_its_frames(
    encoding: str, size: tuple[int, int]
) -> None:
    """Whatever the layout, the policy frame is the camera's fit (activeface.robots.frames: the
    same crop and resize) of the image's RGB."""
    width, height = size
    rgb = np.random.default_rng(width).integers(0, 256, (height, width, 3), dtype=np.uint8)
    payload = _image_cdr(_as_encoding(rgb, encoding), encoding, STAMP_NS, padding=3)
    decoded = ros2_cdr.decode_image(payload, max_pixels=width * height)
    policy = ros2_cdr.policy_frame(decoded, 400, 300)
    assert policy.shape == (300, 400, 3) and policy.flags.c_contiguous
    np.testing.assert_array_equal(policy, fit_frame(decoded.rgb(), 400, 300))


# -- keys and motion -----------------------------------------------------------------------------


def test_ros_keys_follow_zenoh_bridge_ros2dds() -> None:
    assert ros_key("/camera/image_raw") == "camera/image_raw"
    assert ros_key("/cmd_vel", "/bot1") == "bot1/cmd_vel"
    assert ros_key("/a/b", "/fleet/bot_2") == "fleet/bot_2/a/b"


def _integrate(velocity: Velocity, duration_s: float, heading_rad: float) -> tuple[float, ...]:
    """(x, y, heading) of a body starting at the world's (0, 0) with ``heading_rad``, after
    holding the body-frame ``velocity`` for ``duration_s`` (midpoint rule, 20,000 steps)."""
    x = y = 0.0
    heading = heading_rad
    steps = 20_000
    dt = duration_s / steps
    for _ in range(steps):
        mid = heading + velocity.yaw_radps * dt / 2
        x += (velocity.forward_mps * math.cos(mid) - velocity.left_mps * math.sin(mid)) * dt
        y += (velocity.forward_mps * math.sin(mid) + velocity.left_mps * math.cos(mid)) * dt
        heading += velocity.yaw_radps * dt
    return x, y, heading


def test_forward_and_backward_steps_move_step_m_along_the_camera_axis() -> None:
    planner = StepPlanner(0.1, 5.0, 0.5, 3.0, 0.5, 20.0)
    forward = planner.plan(Action.FORWARD)
    assert forward is not None and forward.duration_s == 0.5
    assert astuple(forward.velocity) == pytest.approx((0.2, 0.0, 0.0))
    x, y, heading = _integrate(forward.velocity, forward.duration_s, heading_rad=1.0)
    assert (x, y, heading) == pytest.approx((0.1 * math.cos(1.0), 0.1 * math.sin(1.0), 1.0))
    backward = planner.plan(Action.BACKWARD)
    assert backward is not None and astuple(backward.velocity) == pytest.approx((-0.2, 0, 0))
    assert planner.plan(Action.STAY) is STAY and STAY.velocity == Velocity()


@pytest.mark.parametrize("action", [Action.LEFT, Action.RIGHT])
def test_arc_steps_go_round_the_person_with_the_camera_on_them(action: Action) -> None:
    """The person stands at the world's origin, the robot 2.5 m away on +x, looking at them
    (heading pi). After one arc step it is still 2.5 m away, 12 degrees round the circle on
    its own left (-y, for a body looking along -x) or right, and looks at the person again."""
    range_m, arc_deg = 2.5, 12.0
    planner = StepPlanner(0.1, arc_deg, 0.8, range_m, 0.5, 20.0)
    step = planner.plan(action)
    assert step is not None and step.duration_s == 0.8
    dx, dy, heading = _integrate(step.velocity, step.duration_s, heading_rad=math.pi)
    x, y = range_m + dx, dy
    assert math.hypot(x, y) == pytest.approx(range_m, abs=1e-6)
    own_left = -1.0 if action is Action.LEFT else 1.0  # the body's left is the world's -y
    assert math.degrees(math.atan2(y, x)) == pytest.approx(own_left * arc_deg, abs=1e-6)
    looking_at_person = math.atan2(-y, -x)
    assert math.remainder(heading - looking_at_person, math.tau) == pytest.approx(0, abs=1e-6)


def test_range_limits_refuse_steps_and_arcs_follow_the_range() -> None:
    planner = StepPlanner(0.1, 5.0, 1.0, 0.6, 0.5, 0.8)
    assert planner.plan(Action.FORWARD) is not None
    assert planner.range_m == 0.6  # planning alone changes nothing
    planner.commit(Action.FORWARD)
    assert planner.range_m == pytest.approx(0.5)
    assert planner.plan(Action.FORWARD) is None  # 0.4 m: too near
    arc = planner.plan(Action.LEFT)
    assert arc is not None
    assert arc.velocity.left_mps == pytest.approx(0.5 * math.radians(5.0))
    for _ in range(3):
        assert planner.plan(Action.BACKWARD) is not None
        planner.commit(Action.BACKWARD)
    assert planner.range_m == pytest.approx(0.8)
    assert planner.plan(Action.BACKWARD) is None  # 0.9 m: too far


# -- bad invocations -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--step-s", "2", "--cmd-timeout-s", "2"], "step_s"),
        (["--image-topic", "camera/image_raw"], "image_topic"),
        (["--ros-namespace", "bot1"], "ros_namespace"),
        (["--cmd-rate-hz", "0"], "cmd_rate_hz"),
        (["--start-range-m", "0.2"], "start_range_m"),
        (["--drone", "a/b"], "drone id"),
        (["--image-format", "png"], "invalid choice"),
    ],
)
def test_bad_options_fail_in_one_line(
    args: list[str], named: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Each fails before a session opens: in the parser (SystemExit), the settings or the drone
    id check."""
    try:
        status = main(["ros2", *args])
    except SystemExit as exit_:
        status = int(str(exit_.code))
    assert status == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and named in err, err


# -- the real process ----------------------------------------------------------------------------

START_S = 60.0  # a bridge process start here: ~1-3 s, more under load


class _Inbox:
    """What one test session received on a key: (arrival monotonic s, decoded item) in order."""

    def __init__(self, decode: Callable[[zenoh.Sample], object]) -> None:
        self._decode = decode
        self._condition = threading.Condition()
        self.items: list[tuple[float, object]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        item = self._decode(sample)
        with self._condition:
            self.items.append((time.monotonic(), item))
            self._condition.notify_all()

    def wait(
        self, ok: Callable[[object], bool], what: str, timeout_s: float, after: int = 0
    ) -> tuple[int, object]:
        """The first (index, item) at index >= ``after`` that is ``ok``."""
        deadline = time.monotonic() + timeout_s
        with self._condition:
            while True:
                for index in range(after, len(self.items)):
                    if ok(self.items[index][1]):
                        return index, self.items[index][1]
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(f"no {what} within {timeout_s} s")
                self._condition.wait(remaining)


def _frame(sample: zenoh.Sample) -> tuple[NDArray[np.uint8], FrameInfo]:
    attachment = sample.attachment.to_bytes() if sample.attachment else None
    return protocol.decode_frame(sample.payload.to_bytes(), attachment)


def _twist(sample: zenoh.Sample) -> tuple[float, ...]:
    twist = Twist.deserialize(sample.payload.to_bytes())
    return (twist.linear.x, twist.linear.y, twist.linear.z,
            twist.angular.x, twist.angular.y, twist.angular.z)  # fmt: skip


def _bridge(tmp_path: Path, drone: str, endpoint: str, *args: str) -> ChildProcess:
    return ChildProcess(
        ["ros2", "--drone", drone, "--zenoh-listen", endpoint,
         "--policy-width-px", str(POLICY_W), "--policy-height-px", str(POLICY_H), *args],
        tmp_path / f"ros2-{drone}.log",
    )  # fmt: skip


def _summary(bridge: ChildProcess) -> dict[str, object]:
    """SIGTERM the bridge; it must exit 0 and print its summary as its last JSON line."""
    bridge.stop(grace_s=20)
    assert bridge.returncode == 0, f"exit {bridge.returncode}; see {bridge.log_path}"
    for line in reversed(bridge.log_path.read_text().splitlines()):
        if line.startswith('{"ros2"'):
            summary = json.loads(line)["ros2"]
            assert isinstance(summary, dict)
            return summary
    raise AssertionError(f"no summary line; see {bridge.log_path}")


@dataclass
class _Running:
    process: ChildProcess
    session: zenoh.Session
    frames: _Inbox
    metrics_url: str
    camera: zenoh.Publisher

    def send_until_frame(self, payload: bytes, stamp_ns: int, timeout_s: float = 10.0) -> int:
        """Publish ``payload`` every 0.2 s until a camera/rgb frame stamped ``stamp_ns`` comes
        back (the first one waits for the bridge to be up); that frame's index."""
        after = len(self.frames.items)
        deadline = time.monotonic() + timeout_s
        while True:
            assert self.process.returncode is None, f"the bridge exited; {self.process.log_path}"
            self.camera.put(payload)
            try:
                index, _ = self.frames.wait(
                    lambda item: _info(item).stamp_ns == stamp_ns, "frame", 0.2, after
                )
                return index
            except AssertionError:
                if time.monotonic() > deadline:
                    raise

    def metric(self, series: str) -> float:
        text = httpx.get(self.metrics_url, timeout=5).text
        for line in text.splitlines():
            if line.startswith(series + " "):
                return float(line.split()[-1])
        return 0.0

    def wait_metric(self, series: str, value: float, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while (seen := self.metric(series)) < value:
            assert time.monotonic() < deadline, f"{series} is {seen}, not {value}"
            time.sleep(0.05)
        assert seen == value, f"{series} is {seen}, expected {value}"


def _info(item: object) -> FrameInfo:
    assert isinstance(item, tuple)
    info = item[1]
    assert isinstance(info, FrameInfo)
    return info


def _image(item: object) -> NDArray[np.uint8]:
    assert isinstance(item, tuple)
    image: NDArray[np.uint8] = item[0]
    return image


DRONE = "ros2a"


@pytest.fixture(scope="module")
def bridge(tmp_path_factory: pytest.TempPathFactory) -> Iterator[_Running]:
    """One bridge for the image tests: raw images, JPEG hires, small image limit, metrics."""
    tmp_path = tmp_path_factory.mktemp("ros2")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    metrics_port = free_port()
    process = _bridge(
        tmp_path, DRONE, endpoint, "--metrics-port", str(metrics_port),
        "--max-image-pixels", str(WIDTH * HEIGHT),
    )  # fmt: skip
    with process, open_session(ZenohSettings(zenoh_connect=[endpoint])) as session:
        frames = _Inbox(_frame)
        subscriber = session.declare_subscriber(protocol.key(DRONE, protocol.CAMERA_RGB), frames)
        camera = session.declare_publisher("camera/image_raw")
        running = _Running(
            process, session, frames, f"http://127.0.0.1:{metrics_port}/metrics", camera
        )
        running.send_until_frame(_image_cdr(_camera_rgb(_cells(9)), "rgb8", 1), 1, START_S)
        yield running
        summary = _summary(process)
        del subscriber
    assert isinstance(summary["images"], dict) and summary["images"]["published"] >= 6


@pytest.mark.integration
@pytest.mark.parametrize("encoding", ENCODINGS)
def test_ros_images_become_policy_frames(bridge: _Running, encoding: str) -> None:
    cells = _cells(10)
    stamp_ns = STAMP_NS + ENCODINGS.index(encoding)  # tells this image's frame from the others
    payload = _image_cdr(_as_encoding(_camera_rgb(cells), encoding), encoding, stamp_ns, 4)
    index = bridge.send_until_frame(payload, stamp_ns)
    image, info = _image(bridge.frames.items[index][1]), _info(bridge.frames.items[index][1])
    assert (info.width, info.height, info.encoding) == (POLICY_W, POLICY_H, "rgb8")
    assert info.stamp_ns == stamp_ns and info.run_id > 0
    expected = np.repeat(_grey(cells)[..., None], 3, axis=2) if encoding == "mono8" else cells
    np.testing.assert_array_equal(image, expected)  # no margin, each cell exact
    previous = _info(bridge.frames.items[index - 1][1])
    assert info.frame_id == previous.frame_id + 1 and info.run_id == previous.run_id


@pytest.mark.integration
def test_hires_answers_with_the_full_image(bridge: _Running) -> None:
    rgb = _smooth_rgb()
    index = bridge.send_until_frame(_image_cdr(rgb, "rgb8", STAMP_NS + 100), STAMP_NS + 100)
    frame_id = _info(bridge.frames.items[index][1]).frame_id
    replies = list(bridge.session.get(protocol.key(DRONE, protocol.CAMERA_HIRES), timeout=10))
    assert len(replies) == 1 and replies[0].ok is not None
    sample = replies[0].ok
    attachment = sample.attachment.to_bytes() if sample.attachment else None
    image, info = protocol.decode_frame(sample.payload.to_bytes(), attachment)
    assert (info.width, info.height, info.encoding) == (WIDTH, HEIGHT, "jpeg")
    assert (info.frame_id, info.stamp_ns) == (frame_id, STAMP_NS + 100)
    assert np.abs(image.astype(int) - rgb).mean() < 3  # JPEG at quality 90 (the default)


@pytest.mark.integration
def test_malformed_images_are_counted_and_dropped(bridge: _Running) -> None:
    series = 'activeface_ros2_images_total{outcome="malformed"}'
    before = bridge.metric(series)
    rgb = _camera_rgb(_cells(12))
    bad = [
        b"\x00\x01\x00\x00garbage",
        _image_cdr(_as_encoding(rgb, "rgb8")[..., :2].copy(), "yuv422", 5),
        _image_cdr(rgb, "rgb8", 5, step=WIDTH * 3 + 1),
        _image_cdr(np.zeros((HEIGHT, WIDTH + 1, 3), np.uint8), "rgb8", 5),  # > max pixels
        bytes(ros2_cdr.max_payload_bytes(WIDTH * HEIGHT) + 1),  # dropped before it is copied
    ]
    for count, payload in enumerate(bad, start=1):
        # One at a time: a newer image replaces one still waiting, which is never decoded.
        bridge.camera.put(payload)
        bridge.wait_metric(series, before + count)
    index = bridge.send_until_frame(_image_cdr(rgb, "rgb8", STAMP_NS + 200), STAMP_NS + 200)
    np.testing.assert_array_equal(_image(bridge.frames.items[index][1]), _cells(12))
    assert bridge.metric(series) == before + len(bad)
    assert 'activeface_build_info{component="ros2"' in httpx.get(bridge.metrics_url).text


@pytest.mark.integration
def test_recognition_events_are_republished_as_ros_strings(bridge: _Running) -> None:
    strings = _Inbox(lambda sample: String.deserialize(sample.payload.to_bytes()).data)
    subscriber = bridge.session.declare_subscriber("activeface/recognition", strings)
    events = bridge.session.declare_publisher(protocol.key(DRONE, protocol.RECOGNITION))
    event = RecognitionEvent(
        frame_id=3, identity="person_03", distance=0.21, confidence=0.51, latency_ms=180.0
    )
    deadline = time.monotonic() + 10
    while not strings.items:  # until the subscription has reached the bridge
        assert time.monotonic() < deadline, "no std_msgs/String came back"
        events.put(b'{"frame_id": "3"}')  # malformed: counted, never republished
        events.put(event.to_json_bytes())
        time.sleep(0.1)
    text = strings.items[0][1]
    assert isinstance(text, str) and json.loads(text) == event.model_dump()
    series = 'activeface_ros2_recognitions_total{outcome="malformed"}'
    assert bridge.metric(series) >= 1
    assert all(item == text for _, item in strings.items)
    del subscriber


@pytest.mark.integration
def test_commands_become_twist_steps_then_a_timeout_zero(tmp_path: Path) -> None:
    """A second bridge: compressed images under a namespace, hires rgb8, short steps. A camera
    thread publishes JPEGs every 50 ms (frames are held back while a step runs); each command
    is sent for the newest frame published after the previous step's end."""
    step_s, rate_hz, timeout_s, arc_deg, range_m = 0.3, 20.0, 1.0, 10.0, 2.0
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    process = _bridge(
        tmp_path, "ros2b", endpoint, "--ros-namespace", "/bot7",
        "--image-topic", "/camera/image_raw/compressed", "--image-format", "compressed",
        "--hires-encoding", "rgb8", "--step-s", str(step_s), "--settle-s", "0.1",
        "--cmd-rate-hz", str(rate_hz), "--cmd-timeout-s", str(timeout_s),
        "--arc-step-deg", str(arc_deg), "--start-range-m", str(range_m),
    )  # fmt: skip
    jpeg = _jpeg(_camera_rgb(_cells(13)))
    stop_camera = threading.Event()
    with process, open_session(ZenohSettings(zenoh_connect=[endpoint])) as session:
        frames, twists = _Inbox(_frame), _Inbox(_twist)
        subscribers = [
            session.declare_subscriber(protocol.key("ros2b", protocol.CAMERA_RGB), frames),
            session.declare_subscriber("bot7/cmd_vel", twists),
        ]
        camera = session.declare_publisher("bot7/camera/image_raw/compressed")
        cmd = session.declare_publisher(protocol.key("ros2b", protocol.CMD))

        def publish_images() -> None:
            stamp_ns = STAMP_NS
            while not stop_camera.wait(0.05):
                stamp_ns += 50_000_000
                camera.put(_compressed_cdr(jpeg, stamp_ns))

        camera_thread = threading.Thread(target=publish_images)
        camera_thread.start()
        try:
            _, first = frames.wait(lambda item: True, "first frame", START_S)
            first_id = _info(first).frame_id
            assert _image(first).shape == (POLICY_H, POLICY_W, 3)
            replies = list(session.get(protocol.key("ros2b", protocol.CAMERA_HIRES), timeout=10))
            sample = replies[0].ok
            assert sample is not None and sample.attachment is not None
            hires, hires_info = protocol.decode_frame(
                sample.payload.to_bytes(), sample.attachment.to_bytes()
            )
            assert hires_info.encoding == "rgb8"  # exactly the JPEG as Pillow decodes it
            np.testing.assert_array_equal(hires, np.asarray(PILImage.open(io.BytesIO(jpeg))))

            frame_id = first_id

            def command(action: Action, frame: int) -> float:
                """Send it; when."""
                cmd.put(Command(frame_id=frame, action=int(action)).to_json_bytes())
                return time.monotonic()

            command(Action.STAY, frame_id)
            twist_index, _ = twists.wait(lambda t: t == (0.0,) * 6, "the stay's zero", 10)
            for action in (Action.FORWARD, Action.BACKWARD, Action.LEFT, Action.RIGHT):
                last_applied = command(action, frame_id)
                if action is Action.FORWARD:
                    command(Action.BACKWARD, frame_id)  # during the step: stale, dropped
                started, _ = twists.wait(lambda t: t != (0.0,) * 6, "a step", 10, twist_index)
                twist_index, _ = twists.wait(lambda t: t == (0.0,) * 6, "its end", 10, started)
                seen = len(frames.items)
                _, item = frames.wait(lambda item: True, "a frame after", 10, seen)
                frame_id = _info(item).frame_id
            command(Action.FORWARD, first_id)  # taken before the steps: stale
            cmd.put(b"not json")
            cmd.put(Command(frame_id=frame_id, action=9).to_json_bytes())
            timeouts = [
                twists.wait(lambda t: True, "a timeout zero", 10, twist_index + 1)[0],
            ]
            timeouts.append(twists.wait(lambda t: True, "another", 10, timeouts[0] + 1)[0])
        finally:
            stop_camera.set()
            camera_thread.join()
        summary = _summary(process)
        del subscribers

    received = [twist for _, twist in twists.items]
    runs = [received[0]] + [t for i, t in enumerate(received[1:]) if t != received[i]]
    speed, yaw = 0.1 / step_s, math.radians(arc_deg) / step_s
    zero = (0.0,) * 6
    expected = [
        zero, (speed, 0, 0, 0, 0, 0), zero, (-speed, 0, 0, 0, 0, 0), zero,
        (0, range_m * yaw, 0, 0, 0, -yaw), zero, (0, -range_m * yaw, 0, 0, 0, yaw), zero,
    ]  # fmt: skip
    assert len(runs) == len(expected), runs
    for run, want in zip(runs, expected, strict=True):
        assert run == pytest.approx(want, abs=1e-12)
    # Each step: its Twist repeated at 20 Hz for 0.3 s, then the zero.
    forward_times = [t for t, twist in twists.items if twist == runs[1]]
    assert 3 <= len(forward_times) <= 7
    end_time = next(t for t, twist in twists.items if t > forward_times[-1])
    assert 0.2 <= end_time - forward_times[0] <= 1.0
    # No command taken after the last step's: zero Twists every cmd_timeout_s from it.
    first_timeout, second_timeout = (twists.items[i][0] for i in timeouts)
    assert 0.8 * timeout_s <= first_timeout - last_applied <= 3 * timeout_s
    assert second_timeout - first_timeout >= 0.8 * timeout_s
    assert summary["commands"] == {"applied": 5, "stale": 2, "malformed": 2}
    twist_counts = summary["twists"]
    assert isinstance(twist_counts, dict)
    assert twist_counts["stay"] == 1 and twist_counts["end"] == 4 and twist_counts["exit"] == 1
    assert twist_counts["timeout"] >= 2
    assert summary["range_m"] == pytest.approx(range_m)
    images = summary["images"]
    assert isinstance(images, dict) and images["held"] >= 4  # while the steps ran
