"""Hypothesis strategies for messages that break the Zenoh contract in known ways, shared by the
codec tests (tests/client/test_zenoh_codecs.py) and the process-level fault tests
(tests/client/test_zenoh_faults.py)."""

from __future__ import annotations

import io
import json
from functools import cache

import numpy as np
import pytest
from hypothesis import strategies as st
from PIL import Image

# Each strategy below makes only messages that break the contract in a known way (so each must
# be counted exactly once); the decode-level tests check that they do, and the process-level
# tests send them at the real processes.

SETUP_1_ACTIONS = 3  # stay, forward, backward
INT64_MAX = 2**63 - 1

_VALID_INFO: dict[str, object] = {
    "frame_id": 1, "width": 4, "height": 3, "encoding": "rgb8", "stamp_ns": 0,
}  # fmt: skip
_REQUIRED_INFO = ("frame_id", "width", "height", "stamp_ns")
_RGB8_4X3 = bytes(4 * 3 * 3)
_VALID_COMMAND: dict[str, object] = {"frame_id": 0, "action": 0}


def json_bytes(value: object) -> bytes:
    return json.dumps(value).encode()


def _not_a_json_object(data: bytes) -> bool:
    try:
        return not isinstance(json.loads(data), dict)
    except (ValueError, UnicodeDecodeError):
        return True


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=4), children, max_size=3)
    ),
    max_leaves=8,
)
_not_json_objects = st.one_of(
    st.binary(max_size=48).filter(_not_a_json_object),
    json_values.filter(lambda value: not isinstance(value, dict)).map(json_bytes),
)
# Never an integer to pydantic (its lax mode takes "12" and 12.0, and true as 1: none of those).
_not_an_int = st.one_of(
    st.none(),
    st.lists(st.integers(), max_size=2),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
    st.text(alphabet="abcdxyz_- ", max_size=8),
    st.floats(-1e9, 1e9).filter(lambda x: not x.is_integer()),
)
_huge = st.integers(min_value=INT64_MAX + 1) | st.just(10**400)
_below_zero = st.integers(max_value=-1)
_dims = st.tuples(st.integers(1, 24), st.integers(1, 24))


@cache
def _jpeg(width: int, height: int) -> bytes:
    rng = np.random.default_rng(width * 100 + height)
    buffer = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, (height, width, 3), dtype=np.uint8)).save(buffer, "JPEG")
    return buffer.getvalue()


def _jpeg_claiming(width: int, height: int, claimed: tuple[int, int]) -> bytes:
    """A small JPEG whose header (SOF0) claims ``claimed`` pixels: a decompression bomb."""
    data = bytearray(_jpeg(width, height))
    sof = data.index(b"\xff\xc0")
    # SOF0 of an 8-bit, 3-component baseline JPEG: length 17, precision 8, then height, width
    assert data[sof + 2 : sof + 5] == b"\x00\x11\x08"
    assert data[sof + 5 : sof + 9] == height.to_bytes(2, "big") + width.to_bytes(2, "big")
    data[sof + 5 : sof + 7] = claimed[1].to_bytes(2, "big")
    data[sof + 7 : sof + 9] = claimed[0].to_bytes(2, "big")
    return bytes(data)


def _png(width: int, height: int) -> bytes:
    buffer = io.BytesIO()
    Image.new("RGB", (width, height)).save(buffer, "PNG")
    return buffer.getvalue()


def _info(width: int, height: int, encoding: str = "rgb8", **fields: object) -> bytes:
    return json_bytes(
        {**_VALID_INFO, "width": width, "height": height, "encoding": encoding, **fields}
    )


_out_of_range_info = {
    "frame_id": _below_zero | _huge,
    "width": st.integers(max_value=0) | st.integers(min_value=16385),
    "height": st.integers(max_value=0) | st.integers(min_value=16385),
    "stamp_ns": _below_zero | _huge,
}

malformed_frames: st.SearchStrategy[tuple[bytes, bytes | None]] = st.one_of(
    # attachment: missing, not JSON, cut short, not an object
    st.binary(max_size=48).map(lambda payload: (payload, None)),
    _not_json_objects.map(lambda attachment: (_RGB8_4X3, attachment)),
    st.integers(0, len(json_bytes(_VALID_INFO)) - 1).map(
        lambda n: (_RGB8_4X3, json_bytes(_VALID_INFO)[:n])
    ),
    # fields: missing, of the wrong type, out of range; an unknown encoding
    st.sampled_from(_REQUIRED_INFO).map(
        lambda field: (_RGB8_4X3, json_bytes({k: v for k, v in _VALID_INFO.items() if k != field}))
    ),
    st.tuples(st.sampled_from(_REQUIRED_INFO), _not_an_int).map(
        lambda fv: (_RGB8_4X3, json_bytes({**_VALID_INFO, fv[0]: fv[1]}))
    ),
    st.sampled_from(_REQUIRED_INFO).flatmap(
        lambda field: _out_of_range_info[field].map(
            lambda value: (_RGB8_4X3, json_bytes({**_VALID_INFO, field: value}))
        )
    ),
    st.one_of(st.none(), st.integers(), st.text(max_size=8))
    .filter(lambda encoding: encoding not in ("rgb8", "jpeg"))
    .map(lambda encoding: (_RGB8_4X3, json_bytes({**_VALID_INFO, "encoding": encoding}))),
    # rgb8: the wrong number of bytes; huge declared dimensions with a small payload
    _dims.flatmap(
        lambda wh: (
            st.integers(0, 6 * wh[0] * wh[1])
            .filter(lambda n: n != 3 * wh[0] * wh[1])
            .map(lambda n: (bytes(n), _info(*wh)))
        )
    ),
    st.tuples(st.integers(1000, 16384), st.integers(1000, 16384), st.binary(max_size=64)).map(
        lambda whp: (whp[2], _info(whp[0], whp[1]))
    ),
    # jpeg: not a JPEG at all, cut short, another size than declared, a bomb header, a PNG
    st.tuples(_dims, st.binary(max_size=64).filter(lambda b: not b.startswith(b"\xff\xd8"))).map(
        lambda dp: (dp[1], _info(*dp[0], encoding="jpeg"))
    ),
    st.tuples(_dims, st.floats(0.0, 0.99)).map(
        lambda df: (_jpeg(*df[0])[: int(len(_jpeg(*df[0])) * df[1])], _info(*df[0], "jpeg"))
    ),
    st.tuples(_dims, _dims)
    .filter(lambda dd: dd[0] != dd[1])
    .map(lambda dd: (_jpeg(*dd[0]), _info(*dd[1], encoding="jpeg"))),
    st.tuples(_dims, st.tuples(st.integers(1, 65535), st.integers(1, 65535)))
    .filter(lambda dc: dc[0] != dc[1])
    .map(lambda dc: (_jpeg_claiming(*dc[0], claimed=dc[1]), _info(*dc[0], encoding="jpeg"))),
    _dims.map(lambda wh: (_png(*wh), _info(*wh, encoding="jpeg"))),
)


@st.composite
def valid_frames(draw: st.DrawFn) -> tuple[bytes, bytes, int]:
    """(payload, attachment, frame_id) of a frame that follows the contract, extremes included."""
    width, height = draw(_dims)
    frame_id = draw(st.integers(1, INT64_MAX))  # 0 is the edge tests' warm-up frame
    stamp_ns = draw(st.integers(0, INT64_MAX))
    encoding = draw(st.sampled_from(["rgb8", "jpeg"]))
    payload = _jpeg(width, height) if encoding == "jpeg" else bytes(width * height * 3)
    return payload, _info(width, height, encoding, frame_id=frame_id, stamp_ns=stamp_ns), frame_id


_command_fields = ("frame_id", "action")
rejected_commands: st.SearchStrategy[bytes] = st.one_of(
    _not_json_objects,
    st.integers(0, len(json_bytes(_VALID_COMMAND)) - 1).map(
        lambda n: json_bytes(_VALID_COMMAND)[:n]
    ),
    st.sampled_from(_command_fields).map(
        lambda field: json_bytes({k: v for k, v in _VALID_COMMAND.items() if k != field})
    ),
    st.tuples(st.sampled_from(_command_fields), _not_an_int).map(
        lambda fv: json_bytes({**_VALID_COMMAND, fv[0]: fv[1]})
    ),
    st.one_of(
        st.tuples(st.just("action_name"), st.none() | st.integers() | st.lists(st.text())),
        st.tuples(
            st.just("probs"),
            st.text(max_size=4)
            | st.integers()
            | st.lists(st.text(min_size=1, alphabet="xyz"), min_size=1),
        ),
        st.tuples(st.just("policy_ms"), st.none() | st.text(alphabet="xyz", max_size=4)),
    ).map(lambda fv: json_bytes({**_VALID_COMMAND, fv[0]: fv[1]})),
    # a frame id outside [0, 2^63)
    (_below_zero | _huge).map(lambda frame_id: json_bytes({"frame_id": frame_id, "action": 0})),
    # an action outside setup 1's three, for any frame
    st.tuples(st.integers(0, INT64_MAX), _below_zero | st.integers(min_value=SETUP_1_ACTIONS)).map(
        lambda fa: json_bytes({"frame_id": fa[0], "action": fa[1]})
    ),
)


@st.composite
def stale_commands(draw: st.DrawFn, current: int) -> bytes:
    """A valid command, extremes in its optional fields, for any frame but ``current``."""
    frame_id = (current + draw(st.integers(1, INT64_MAX))) % (INT64_MAX + 1)
    action = draw(st.integers(0, SETUP_1_ACTIONS - 1))
    if draw(st.booleans()):  # numbers no float holds, and the NaN that Python's json writes
        return (
            b'{"frame_id": %d, "action": %d, "probs": [1e400, -1e400, NaN], "policy_ms": 1e400}'
            % (
                frame_id,
                action,
            )
        )
    return json_bytes({
        "frame_id": frame_id,
        "action": action,
        "action_name": draw(st.text(max_size=16)),
        "probs": draw(st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=5)),
        "policy_ms": draw(st.floats(allow_nan=False, allow_infinity=False)),
    })  # fmt: skip


# Bomb headers make Pillow warn (and refuse the largest) before the size check rejects them.
BOMB_WARNINGS = pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")
