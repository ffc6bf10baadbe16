"""The camera keys both camera drivers share (``activeface.robots.frames``): the fit to the
policy camera, the camera/hires encoding, and the hires queryable on a real Zenoh session."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh
from numpy.typing import NDArray

from activeface import protocol
from activeface.robots.frames import (
    NO_FRAME_YET,
    HiresFrame,
    HiresQueryable,
    crop_box,
    encode_hires,
)
from activeface.zenoh_session import ZenohSettings, open_session

DRONE = "frames1"
RUN_ID = 1_765_600_000_000_000_000


# -- the fit --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("size", "out", "box"),
    [
        ((1280, 720), (400, 300), (160, 0, 960, 720)),  # 16:9: the sides go
        ((640, 480), (400, 300), (0, 0, 640, 480)),  # 4:3 already
        ((1920, 1080), (400, 300), (240, 0, 1440, 1080)),
        ((1080, 1920), (400, 300), (0, 555, 1080, 810)),  # portrait: top and bottom go
        ((1280, 800), (400, 300), (107, 0, 1066, 800)),
        ((320, 240), (400, 300), (0, 0, 320, 240)),  # smaller: enlarged
    ],
)
def test_crop_box(
    size: tuple[int, int], out: tuple[int, int], box: tuple[int, int, int, int]
) -> None:
    assert crop_box(*size, *out) == box


@pytest.mark.parametrize("width", [333, 640, 1023, 1280, 1366, 1920, 2592, 4056])
@pytest.mark.parametrize("height", [240, 480, 720, 768, 1080, 1944, 3040])
@pytest.mark.parametrize("out", [(400, 300), (160, 120), (401, 299)])
def test_the_crop_keeps_the_aspect_centred_inside_and_nearly_all(
    width: int, height: int, out: tuple[int, int]
) -> None:
    x, y, crop_width, crop_height = crop_box(width, height, *out)
    assert x >= 0 and y >= 0 and x + crop_width <= width and y + crop_height <= height
    assert abs(x - (width - crop_width - x)) <= 1 and abs(y - (height - crop_height - y)) <= 1
    assert abs(crop_height * out[0] / out[1] - crop_width) <= out[0] / out[1] / 2 + 1e-9
    assert crop_width == min(width, height * out[0] // out[1])


# -- camera/hires ---------------------------------------------------------------------------------


def _gradient(width: int = 320, height: int = 240) -> NDArray[np.uint8]:
    """Smooth: a JPEG keeps it within a few levels."""
    ys, xs = np.mgrid[0:height, 0:width]
    return np.stack([xs * 255 // width, ys * 255 // height, 255 - xs * 255 // width], 2).astype(
        np.uint8
    )


def test_rgb8_hires_replies_are_the_frame_itself() -> None:
    rgb = _gradient()
    payload, attachment = encode_hires(rgb, "rgb8", 90, 7, 123, RUN_ID)
    image, info = protocol.decode_frame(payload, attachment)
    np.testing.assert_array_equal(image, rgb)
    assert (info.frame_id, info.stamp_ns, info.run_id, info.encoding) == (7, 123, RUN_ID, "rgb8")


@pytest.mark.parametrize("quality", [50, 90])
def test_jpeg_hires_replies_declare_their_size_and_keep_the_picture(quality: int) -> None:
    rgb = _gradient()
    payload, attachment = encode_hires(rgb, "jpeg", quality, 7, 123, RUN_ID)
    image, info = protocol.decode_frame(payload, attachment)  # checks the JPEG header's size
    assert (info.width, info.height, info.encoding) == (320, 240, "jpeg")
    assert (info.frame_id, info.stamp_ns, info.run_id) == (7, 123, RUN_ID)
    assert np.abs(image.astype(int) - rgb).mean() < 3
    assert len(payload) < rgb.nbytes / 10


class _Outcomes:
    """What the queryable counted, waited for with a deadline (it counts after the reply)."""

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self.items: list[str] = []

    def __call__(self, outcome: str) -> None:
        with self._condition:
            self.items.append(outcome)
            self._condition.notify_all()

    def wait(self, count: int, timeout_s: float = 10.0) -> list[str]:
        with self._condition:
            if not self._condition.wait_for(lambda: len(self.items) >= count, timeout_s):
                raise AssertionError(f"counted {self.items}, expected {count} outcomes")
            return list(self.items)


@pytest.fixture
def session() -> Iterator[zenoh.Session]:
    with open_session(ZenohSettings()) as opened:  # no endpoints: this process only
        yield opened


def _ask(session: zenoh.Session, timeout_s: float = 10.0) -> list[zenoh.Reply]:
    return list(session.get(protocol.key(DRONE, protocol.CAMERA_HIRES), timeout=timeout_s))


def test_the_hires_queryable_answers_each_query_and_encodes_a_frame_once(
    session: zenoh.Session,
) -> None:
    rgb = _gradient()
    encoded: list[int] = []  # one entry per encoding of the frame

    def frame_rgb() -> NDArray[np.uint8]:
        encoded.append(1)
        return rgb

    def broken_rgb() -> NDArray[np.uint8]:
        raise RuntimeError("a frame that cannot be read")

    latest: list[HiresFrame | None] = [None]
    outcomes = _Outcomes()
    with HiresQueryable(session, DRONE, lambda: latest[0], "rgb8", 90, RUN_ID, outcomes):
        (before,) = _ask(session)
        assert before.err is not None and before.err.payload.to_bytes() == NO_FRAME_YET
        latest[0] = HiresFrame(3, 456, frame_rgb)
        for _ in range(3):
            (reply,) = _ask(session)
            assert reply.ok is not None and reply.ok.attachment is not None
            image, info = protocol.decode_frame(
                reply.ok.payload.to_bytes(), reply.ok.attachment.to_bytes()
            )
            np.testing.assert_array_equal(image, rgb)
            assert (info.frame_id, info.stamp_ns, info.run_id) == (3, 456, RUN_ID)
        latest[0] = HiresFrame(4, 789, broken_rgb)
        assert _ask(session) == []  # failed: no reply (the query is finalised all the same)
        latest[0] = HiresFrame(5, 790, frame_rgb)
        (after,) = _ask(session)  # the queryable goes on
        assert after.ok is not None
        assert outcomes.wait(6) == ["empty", "replied", "replied", "replied", "failed", "replied"]
    assert len(encoded) == 2  # frames 3 and 5, once each
    assert _ask(session, timeout_s=1.0) == []  # undeclared on exit
