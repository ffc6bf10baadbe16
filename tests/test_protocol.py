"""The Zenoh contract's codecs: frames round-trip; anything malformed is a MessageError."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image

from activeface import protocol
from activeface.protocol import Command, FrameInfo, MessageError, decode_frame, decode_json


def test_rgb8_frames_round_trip_with_their_attachment() -> None:
    image = np.random.default_rng(0).integers(0, 256, (30, 40, 3), dtype=np.uint8)
    payload, attachment = protocol.encode_frame(image, frame_id=7, stamp_ns=123, run_id=5)
    assert len(payload) == 30 * 40 * 3
    assert json.loads(attachment) == {
        "frame_id": 7, "width": 40, "height": 30, "encoding": "rgb8", "stamp_ns": 123, "run_id": 5,
    }  # fmt: skip
    decoded, info = protocol.decode_frame(payload, attachment)
    assert np.array_equal(decoded, image) and (info.frame_id, info.run_id) == (7, 5)


def test_jpeg_frames_decode_too() -> None:
    image = np.full((24, 32, 3), 128, dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG")
    info = FrameInfo(frame_id=1, width=32, height=24, encoding="jpeg", stamp_ns=0)
    decoded, _ = protocol.decode_frame(buffer.getvalue(), info.to_json_bytes())
    assert decoded.shape == (24, 32, 3)


@pytest.mark.parametrize(
    ("payload", "attachment"),
    [
        (b"\x00" * 10, None),  # no attachment
        (b"\x00" * 10, b"{not json"),
        (b"\x00" * 10, b'{"frame_id": 1, "width": 4, "height": 1, "stamp_ns": 0}'),  # size
        (b"\x00" * 12, b'{"frame_id": -1, "width": 4, "height": 1, "stamp_ns": 0}'),
        (
            b"\x00" * 12,
            b'{"frame_id": 1, "width": 4, "height": 1, "stamp_ns": 0, "encoding": "bgr8"}',
        ),
        (
            b"not a jpeg",
            b'{"frame_id": 1, "width": 4, "height": 1, "stamp_ns": 0, "encoding": "jpeg"}',
        ),
        (b"\x00" * 12, b"\xff\xfe"),  # not UTF-8
    ],
)
def test_malformed_frames_are_message_errors(payload: bytes, attachment: bytes | None) -> None:
    with pytest.raises(MessageError):
        protocol.decode_frame(payload, attachment)


def test_commands_decode_and_reject_garbage() -> None:
    command = protocol.decode_json(Command, b'{"frame_id": 3, "action": 1, "extra": true}')
    assert command.action == 1 and command.probs == []
    for bad in (b"", b"[]", b'{"action": 1}', b'{"frame_id": "x", "action": 1}', None):
        with pytest.raises(MessageError):
            protocol.decode_json(Command, bad)


def test_a_hover_is_written_recognize_and_read_in_either_spelling() -> None:
    hover = Command(frame_id=1, action=0, recognize=False)
    assert json.loads(hover.to_json_bytes())["recognize"] is False
    for key in ("recognize", "recognise"):  # the second: the release that added the field
        data = json.dumps({"frame_id": 1, "action": 0, key: False}).encode()
        assert protocol.decode_json(Command, data).recognize is False
    assert protocol.decode_json(Command, b'{"frame_id": 1, "action": 0}').recognize is True


def test_keys_follow_the_contract_and_refuse_wildcards() -> None:
    assert protocol.key("d1", protocol.CAMERA_RGB) == "activeface/d1/camera/rgb"
    for bad in ("", "a/b", "*", "x$y"):
        with pytest.raises(ValueError):
            protocol.key(bad, protocol.CMD)


@pytest.mark.parametrize("frame_id", ['"7"', "true", "7.0", "7.5", "null"])
def test_integer_fields_take_only_json_integers(frame_id: str) -> None:
    attachment = f'{{"frame_id": {frame_id}, "width": 2, "height": 1, "stamp_ns": 0}}'.encode()
    with pytest.raises(MessageError, match="frame_id"):
        decode_frame(b"\x00" * 6, attachment)
    with pytest.raises(MessageError, match="frame_id"):
        decode_json(Command, f'{{"frame_id": {frame_id}, "action": 0}}'.encode())


def test_float_fields_take_any_json_number() -> None:
    command = decode_json(Command, b'{"frame_id": 7, "action": 0, "policy_ms": 1, "probs": [1]}')
    assert (command.frame_id, command.policy_ms, command.probs) == (7, 1.0, [1.0])


def _jpeg_declaring(width: int, height: int) -> bytes:
    """A small real JPEG whose frame header (SOF0) is patched to claim width x height."""
    buffer = io.BytesIO()
    Image.new("RGB", (16, 16), (90, 90, 90)).save(buffer, format="JPEG", optimize=False)
    data = bytearray(buffer.getvalue())
    sof = data.index(b"\xff\xc0")
    data[sof + 5 : sof + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


def test_frames_over_the_pixel_limit_are_refused_before_decoding() -> None:
    limit = 3840 * 2160
    bomb = FrameInfo(frame_id=1, width=12000, height=12000, encoding="jpeg", stamp_ns=0)
    with pytest.raises(MessageError, match="over the limit"):
        decode_frame(_jpeg_declaring(12000, 12000), bomb.to_json_bytes(), limit)
    big = FrameInfo(frame_id=1, width=4096, height=4096, stamp_ns=0)
    with pytest.raises(MessageError, match="over the limit"):
        decode_frame(bytes(50 * 1024 * 1024), big.to_json_bytes(), limit)
    small = FrameInfo(frame_id=1, width=40, height=30, encoding="jpeg", stamp_ns=0)
    with pytest.raises(MessageError, match="payload"):
        decode_frame(bytes(limit * 3 + 1), small.to_json_bytes(), limit)
    uhd = FrameInfo(frame_id=1, width=3840, height=2160, stamp_ns=0)
    image, _ = decode_frame(bytes(3840 * 2160 * 3), uhd.to_json_bytes(), limit)
    assert image.shape == (2160, 3840, 3)  # a 4K camera is within the default


class _FakeLargePayload:
    """A fake transport payload of 50 MB whose bytes must never be copied out."""

    def __len__(self) -> int:
        return 50 * 1024 * 1024

    def to_bytes(self) -> bytes:
        raise AssertionError("copied out before its size was checked")


def test_json_messages_over_64_kib_are_malformed_before_they_are_copied() -> None:
    command = protocol.Command(frame_id=1, action=0)
    padded = command.model_dump_json()[:-1] + ', "pad": "' + "x" * protocol.MAX_JSON_BYTES + '"}'
    with pytest.raises(protocol.MessageError, match="over"):
        protocol.decode_json(protocol.Command, padded.encode())
    with pytest.raises(protocol.MessageError, match="over"):
        protocol.decode_payload(protocol.Command, _FakeLargePayload())
    assert protocol.decode_json(protocol.Command, command.to_json_bytes()) == command
