"""The Zenoh message codecs against generated malformed input (strategies in
tests/zenoh_messages.py): every contract breach is a :class:`MessageError`, nothing else escapes,
valid frames and stale commands decode."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from zenoh_messages import (
    BOMB_WARNINGS,
    INT64_MAX,
    SETUP_1_ACTIONS,
    json_bytes,
    json_values,
    malformed_frames,
    rejected_commands,
    stale_commands,
    valid_frames,
)

from activeface import protocol
from activeface.protocol import Command, MessageError

# The codecs are cheap: many examples, no example database written into the working tree.
CODEC = settings(max_examples=300, deadline=None, database=None)


@BOMB_WARNINGS
@given(malformed_frames)
@CODEC
def test_every_malformed_frame_is_a_message_error(frame: tuple[bytes, bytes | None]) -> None:
    with pytest.raises(MessageError):
        protocol.decode_frame(*frame)


@given(valid_frames())
@CODEC
def test_valid_frames_decode_to_their_declared_size(frame: tuple[bytes, bytes, int]) -> None:
    payload, attachment, frame_id = frame
    image, info = protocol.decode_frame(payload, attachment)
    assert image.shape == (info.height, info.width, 3) and image.dtype == np.uint8
    assert info.frame_id == frame_id


@given(
    st.binary(max_size=256),
    st.none()
    | st.binary(max_size=128)
    | json_values.map(json_bytes)
    | valid_frames().map(lambda f: f[1]),
)
@CODEC
def test_only_message_errors_escape_decode_frame(payload: bytes, attachment: bytes | None) -> None:
    """Anything at all: a frame whose numbers fit the int64 every receiver uses, or a
    MessageError (nothing else: an exception in a Zenoh callback or the edge loop is a crash)."""
    try:
        image, info = protocol.decode_frame(payload, attachment)
    except MessageError:
        return
    assert image.shape == (info.height, info.width, 3)
    assert 0 <= info.frame_id <= INT64_MAX and 0 <= info.stamp_ns <= INT64_MAX


@given(rejected_commands)
@CODEC
def test_every_rejected_command_is_malformed_or_an_unknown_action(data: bytes) -> None:
    try:
        command = protocol.decode_json(Command, data)
    except MessageError:
        return
    assert not 0 <= command.action < SETUP_1_ACTIONS, command


@given(
    st.integers(0, INT64_MAX).flatmap(
        lambda current: stale_commands(current).map(lambda c: (current, c))
    )
)
@CODEC
def test_stale_commands_decode(current_and_command: tuple[int, bytes]) -> None:
    current, data = current_and_command
    command = protocol.decode_json(Command, data)
    assert command.frame_id != current and 0 <= command.action < SETUP_1_ACTIONS


@given(st.binary(max_size=256) | json_values.map(json_bytes))
@CODEC
def test_only_message_errors_escape_decode_json(data: bytes) -> None:
    try:
        command = protocol.decode_json(Command, data)
    except MessageError:
        return
    assert 0 <= command.frame_id <= INT64_MAX
