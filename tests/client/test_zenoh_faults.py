"""Zenoh faults (issue #10): a drone killed and restarted, a router restarted under its clients,
and malformed frames and commands (generated with hypothesis) published at running processes.

The drone and the edge are real processes (``python -P -m activeface sim|edge``): the point is
that none of them dies. The test itself is one more Zenoh participant; it watches ``state``,
where in lockstep the frame id only advances once the edge's command for the current frame has
reached the drone, so a rising frame id shows frames and commands flowing both ways.

The edge runs the static controller (every frame gets *stay*) against a closed port as its
recognition server: the first *stay* opens the circuit breaker for the rest of the test, so
later ones are hovers. The server-outage case itself is tested in test_edge.py.

Soak: ``ACTIVEFACE_SOAK_CYCLES=20 ACTIVEFACE_FUZZ_EXAMPLES=1000 pytest <this file>`` repeats
each restart 20 times and sends 1,000 hypothesis batches at each process (defaults: 1 and 40).
"""

from __future__ import annotations

import io
import json
import os
import queue
import re
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack
from functools import cache
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from activeface import protocol
from activeface.client.edge import FrameSlot
from activeface.process import ChildProcess, free_port
from activeface.protocol import Command, DroneState, MessageError
from activeface.zenoh_session import CLIENT_CONNECT_TIMEOUT_MS, ZenohSettings, open_session

DRONE = "zf1"
SETUP_1_ACTIONS = 3  # stay, forward, backward
INT64_MAX = 2**63 - 1
# A drone process start (PyBullet, the person's mesh) takes 2-8 s here, more under load.
START_S = 90.0
SOAK_CYCLES = int(os.environ.get("ACTIVEFACE_SOAK_CYCLES", "1"))
RESUME_S = 20.0  # zenoh retries a lost link every <= 2 s (zenoh_session.CONNECT_RETRY)

# The codec tests are cheap: many examples. A process-level run drives long-lived processes: no
# deadline per example. Neither writes an example database into the working tree.
CODEC = settings(max_examples=300, deadline=None, database=None)
FUZZ = settings(
    max_examples=int(os.environ.get("ACTIVEFACE_FUZZ_EXAMPLES", "40")),
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


# -- processes ----------------------------------------------------------------------------------


def _sim(person: Path, log_path: Path, *zenoh_args: str) -> ChildProcess:
    """``activeface sim`` in lockstep, setup 1, small cameras, re-sending an unanswered frame
    every 0.2 s."""
    return ChildProcess(
        ["sim", "--drone", DRONE, "--human", str(person), "--setup", "1", "--distance-m", "1.0",
         *zenoh_args],
        log_path,
        env={
            "ACTIVEFACE_POLICY_WIDTH_PX": "80", "ACTIVEFACE_POLICY_HEIGHT_PX": "60",
            "ACTIVEFACE_HIRES_WIDTH_PX": "160", "ACTIVEFACE_HIRES_HEIGHT_PX": "120",
            "ACTIVEFACE_RESEND_S": "0.2",
        },
    )  # fmt: skip


def _edge(log_path: Path, *extra_args: str) -> ChildProcess:
    """``activeface edge`` with the static controller and an unreachable recognition server."""
    return ChildProcess(
        ["edge", "--drone", DRONE, "--controller", "static", "--setup", "1",
         "--server", f"http://127.0.0.1:{free_port()}", "--max-steps", "1000000000",
         "--missions", "1", *extra_args],
        log_path,
        env={
            "ACTIVEFACE_FRAME_TIMEOUT_S": "1", "ACTIVEFACE_HTTP_RETRIES": "0",
            "ACTIVEFACE_BREAKER_FAILURES": "1", "ACTIVEFACE_BREAKER_RESET_S": "3600",
        },
    )  # fmt: skip


def _assert_alive(processes: Sequence[ChildProcess]) -> None:
    for process in processes:
        assert process.returncode is None, (
            f"{process.log_path.stem} exited with {process.returncode}; see {process.log_path}"
        )


def _stop_edge(edge: ChildProcess) -> dict[str, object]:
    """SIGTERM the edge; it must end its mission cleanly. Returns that mission's summary."""
    edge.stop(grace_s=20)
    assert edge.returncode == 0, f"the edge exited with {edge.returncode}; see {edge.log_path}"
    for line in reversed(edge.log_path.read_text().splitlines()):
        if line.startswith('{"missions"'):
            (summary,) = json.loads(line)["missions"]
            assert isinstance(summary, dict)
            return summary
    raise AssertionError(f"the edge printed no mission summary; see {edge.log_path}")


def _drone_counters(sim: ChildProcess) -> dict[str, int]:
    """SIGTERM the drone and read the counters it logs on the way out."""
    sim.stop(grace_s=20)
    assert sim.returncode == 0, f"the drone exited with {sim.returncode}; see {sim.log_path}"
    found = re.search(
        r"stopped: (\d+) frames, (\d+) actions, (\d+) rejected, (\d+) stale",
        sim.log_path.read_text(),
    )
    assert found, f"the drone logged no counters; see {sim.log_path}"
    return dict(
        zip(("frames", "applied", "rejected", "stale"), map(int, found.groups()), strict=True)
    )


class _States:
    """The latest ``state`` of the drone, as one test session sees it."""

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self.latest: DroneState | None = None

    def subscribe(self, session: zenoh.Session) -> zenoh.Subscriber[None]:
        return session.declare_subscriber(protocol.key(DRONE, protocol.STATE), self._on_state)

    def _on_state(self, sample: zenoh.Sample) -> None:
        state = protocol.decode_json(DroneState, sample.payload.to_bytes())
        with self._condition:
            self.latest = state
            self._condition.notify_all()

    def clear(self) -> None:
        with self._condition:
            self.latest = None

    def wait(
        self,
        ok: Callable[[DroneState], bool],
        what: str,
        timeout_s: float,
        alive: Sequence[ChildProcess],
    ) -> DroneState:
        """The first state that is ``ok``; fails at once if a process in ``alive`` exits."""
        deadline = time.monotonic() + timeout_s
        with self._condition:
            while self.latest is None or not ok(self.latest):
                _assert_alive(alive)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(
                        f"no state {what} within {timeout_s} s; last {self.latest}"
                    )
                self._condition.wait(min(remaining, 0.5))
            return self.latest


# -- restarts -----------------------------------------------------------------------------------


def test_the_edge_resumes_with_a_restarted_drone(people: list[Path], tmp_path: Path) -> None:
    """Peer mode: the drone listens, the edge connects. The drone is SIGKILLed mid-mission and
    a new one (another person, so its states are told apart) starts on the same endpoint; its
    frame ids start again at 0, below the ones the edge has commanded so far."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    states = _States()
    edge = _edge(tmp_path / "edge.log", "--zenoh-connect", endpoint)
    with ExitStack() as stack:
        drone = stack.enter_context(
            _sim(people[0], tmp_path / "sim-0.log", "--zenoh-listen", endpoint)
        )
        stack.enter_context(edge)
        session = stack.enter_context(open_session(ZenohSettings(zenoh_connect=[endpoint])))
        subscriber = states.subscribe(session)
        reached = states.wait(
            lambda s: s.frame_id >= 10, "past frame 10 of the first drone", START_S, [drone, edge]
        ).frame_id
        for cycle in range(1, SOAK_CYCLES + 1):
            drone.kill()
            person = people[cycle % len(people)]  # never the one just killed
            log_path = tmp_path / f"sim-{cycle}.log"
            drone = stack.enter_context(_sim(person, log_path, "--zenoh-listen", endpoint))
            after = states.wait(
                lambda s, name=person.name: s.person == name and s.frame_id >= 10,
                f"past frame 10 of restarted drone {cycle}",
                START_S,
                [drone, edge],
            )
            assert after.actions_applied >= 10
            reached += after.frame_id
        summary = _stop_edge(edge)
        del subscriber
    # The edge sent a command for every frame each drone moved past.
    assert isinstance(summary["steps"], int) and summary["steps"] >= reached
    assert summary["frames_malformed"] == 0


def test_clients_survive_a_router_restart(people: list[Path], tmp_path: Path) -> None:
    """Client mode: a Python session in router mode stands in for zenohd. It is closed with
    the drone and the edge connected, and reopened on the same endpoint: frames, commands and
    the hires queryable work again within a bounded time, and no process exits meanwhile."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ["--zenoh-mode", "client", "--zenoh-connect", endpoint]
    router_settings = ZenohSettings(zenoh_mode="router", zenoh_listen=[endpoint])
    states = _States()
    router = open_session(router_settings)
    try:
        sim = _sim(people[0], tmp_path / "sim.log", *client)
        edge = _edge(tmp_path / "edge.log", *client)
        with sim, edge:
            subscriber = states.subscribe(router)
            states.wait(lambda s: s.frame_id >= 10, "past frame 10", START_S, [sim, edge])
            for cycle in range(1, SOAK_CYCLES + 1):
                del subscriber
                router.close()
                # The outage: both clients lose their router and keep running, retrying the link.
                outage_ends = time.monotonic() + 2.0
                while time.monotonic() < outage_ends:
                    _assert_alive([sim, edge])
                    time.sleep(0.1)
                router = open_session(router_settings)
                states.clear()
                subscriber = states.subscribe(router)
                # Only states published after the reopening reach the new subscriber.
                resumed = states.wait(
                    lambda s: True, f"after router restart {cycle}", RESUME_S, [sim, edge]
                )
                states.wait(
                    lambda s, first=resumed.frame_id: s.frame_id >= first + 10,
                    f"10 frames past router restart {cycle}",
                    RESUME_S,
                    [sim, edge],
                )
                replies = list(router.get(protocol.key(DRONE, protocol.CAMERA_HIRES), timeout=10))
                assert len(replies) == 1 and replies[0].ok is not None, f"no hires reply, {cycle}"
            del subscriber
            _stop_edge(edge)
    finally:
        router.close()


def test_the_frame_slot_takes_resent_and_restarted_frames() -> None:
    """What the edge's mailbox does with the two cases above: a lockstep re-send of the waiting
    frame is no drop and keeps its first arrival; a restarted drone's frame 0 after frame 8 is
    simply the latest frame (it replaces the waiting one, which counts as dropped)."""
    slot = FrameSlot()

    def put(frame_id: int) -> None:
        slot.put_sample(*protocol.encode_frame(np.zeros((3, 4, 3), np.uint8), frame_id, 0))

    put(7)
    between = time.perf_counter()
    put(7)
    taken = slot.take(0.0)
    assert taken is not None and taken[1].frame_id == 7 and taken[2] < between
    assert (slot.received, slot.dropped) == (2, 0)
    put(8)
    put(0)
    taken = slot.take(0.0)
    assert taken is not None and taken[1].frame_id == 0
    assert (slot.dropped, slot.take(0.0)) == (1, None)


def test_a_client_started_before_its_router_waits_for_it() -> None:
    """In-process, as it is zenoh_session's setting: zenoh's own default fails at once."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    opened: queue.Queue[zenoh.Session] = queue.Queue()
    opener = threading.Thread(
        target=lambda: opened.put(
            open_session(ZenohSettings(zenoh_mode="client", zenoh_connect=[endpoint]))
        ),
        daemon=True,
    )
    opener.start()
    time.sleep(1.0)  # the router comes up a second later than its client
    assert opened.empty(), "the client opened without its router"
    with open_session(ZenohSettings(zenoh_mode="router", zenoh_listen=[endpoint])) as router:
        try:
            session = opened.get(timeout=CLIENT_CONNECT_TIMEOUT_MS / 1000)
        except queue.Empty:
            pytest.fail("the client did not open once its router was up")
        try:
            received: queue.Queue[bytes] = queue.Queue()
            subscriber = router.declare_subscriber("zf/ping", lambda s: received.put(b"1"))
            deadline = time.monotonic() + RESUME_S
            while received.empty():
                assert time.monotonic() < deadline, "nothing from the client through its router"
                session.put("zf/ping", b"1")
                time.sleep(0.05)
            del subscriber
        finally:
            session.close()


# -- malformed input: strategies ------------------------------------------------------------------
#
# Each strategy below makes only messages that break the contract in a known way (so each must
# be counted exactly once); the decode-level tests check that they do, and the process-level
# tests send them at the real processes.

_VALID_INFO: dict[str, object] = {
    "frame_id": 1, "width": 4, "height": 3, "encoding": "rgb8", "stamp_ns": 0,
}  # fmt: skip
_REQUIRED_INFO = ("frame_id", "width", "height", "stamp_ns")
_RGB8_4X3 = bytes(4 * 3 * 3)
_VALID_COMMAND: dict[str, object] = {"frame_id": 0, "action": 0}


def _json(value: object) -> bytes:
    return json.dumps(value).encode()


def _not_a_json_object(data: bytes) -> bool:
    try:
        return not isinstance(json.loads(data), dict)
    except (ValueError, UnicodeDecodeError):
        return True


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=4), children, max_size=3)
    ),
    max_leaves=8,
)
_not_json_objects = st.one_of(
    st.binary(max_size=48).filter(_not_a_json_object),
    _json_values.filter(lambda value: not isinstance(value, dict)).map(_json),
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
    return _json({**_VALID_INFO, "width": width, "height": height, "encoding": encoding, **fields})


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
    st.integers(0, len(_json(_VALID_INFO)) - 1).map(lambda n: (_RGB8_4X3, _json(_VALID_INFO)[:n])),
    # fields: missing, of the wrong type, out of range; an unknown encoding
    st.sampled_from(_REQUIRED_INFO).map(
        lambda field: (_RGB8_4X3, _json({k: v for k, v in _VALID_INFO.items() if k != field}))
    ),
    st.tuples(st.sampled_from(_REQUIRED_INFO), _not_an_int).map(
        lambda fv: (_RGB8_4X3, _json({**_VALID_INFO, fv[0]: fv[1]}))
    ),
    st.sampled_from(_REQUIRED_INFO).flatmap(
        lambda field: _out_of_range_info[field].map(
            lambda value: (_RGB8_4X3, _json({**_VALID_INFO, field: value}))
        )
    ),
    st.one_of(st.none(), st.integers(), st.text(max_size=8))
    .filter(lambda encoding: encoding not in ("rgb8", "jpeg"))
    .map(lambda encoding: (_RGB8_4X3, _json({**_VALID_INFO, "encoding": encoding}))),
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
    st.integers(0, len(_json(_VALID_COMMAND)) - 1).map(lambda n: _json(_VALID_COMMAND)[:n]),
    st.sampled_from(_command_fields).map(
        lambda field: _json({k: v for k, v in _VALID_COMMAND.items() if k != field})
    ),
    st.tuples(st.sampled_from(_command_fields), _not_an_int).map(
        lambda fv: _json({**_VALID_COMMAND, fv[0]: fv[1]})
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
    ).map(lambda fv: _json({**_VALID_COMMAND, fv[0]: fv[1]})),
    # a frame id outside [0, 2^63)
    (_below_zero | _huge).map(lambda frame_id: _json({"frame_id": frame_id, "action": 0})),
    # an action outside setup 1's three, for any frame
    st.tuples(st.integers(0, INT64_MAX), _below_zero | st.integers(min_value=SETUP_1_ACTIONS)).map(
        lambda fa: _json({"frame_id": fa[0], "action": fa[1]})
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
    return _json({
        "frame_id": frame_id,
        "action": action,
        "action_name": draw(st.text(max_size=16)),
        "probs": draw(st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=5)),
        "policy_ms": draw(st.floats(allow_nan=False, allow_infinity=False)),
    })  # fmt: skip


# -- malformed input: the codecs ------------------------------------------------------------------


# Bomb headers make Pillow warn (and refuse the largest) before the size check rejects them.
_BOMB_WARNINGS = pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")


@_BOMB_WARNINGS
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
    | _json_values.map(_json)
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


@given(st.binary(max_size=256) | _json_values.map(_json))
@CODEC
def test_only_message_errors_escape_decode_json(data: bytes) -> None:
    try:
        command = protocol.decode_json(Command, data)
    except MessageError:
        return
    assert 0 <= command.frame_id <= INT64_MAX


# -- malformed input: the real processes ----------------------------------------------------------


class _EdgeTarget:
    """The drone's side of a running edge process: publishes frames, collects its commands."""

    def __init__(self, session: zenoh.Session, edge: ChildProcess, metrics_port: int) -> None:
        self.edge = edge
        self._metrics_url = f"http://127.0.0.1:{metrics_port}/metrics"
        # BLOCK: a burst is never dropped on the way out, so the counts below are exact.
        self.rgb = session.declare_publisher(
            protocol.key(DRONE, protocol.CAMERA_RGB),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self.commands: queue.Queue[Command] = queue.Queue()
        self._subscriber = session.declare_subscriber(
            protocol.key(DRONE, protocol.CMD),
            lambda s: self.commands.put(protocol.decode_json(Command, s.payload.to_bytes())),
        )

    def warm_up(self) -> None:
        """Publish frame 0 until the edge, once subscribed, commands one."""
        payload, attachment = protocol.encode_frame(np.zeros((3, 4, 3), np.uint8), 0, 0)
        deadline = time.monotonic() + START_S
        while time.monotonic() < deadline:
            self.rgb.put(payload, attachment=attachment)
            try:
                self.commands.get(timeout=0.5)
                return
            except queue.Empty:
                _assert_alive([self.edge])
        raise AssertionError(f"the edge commanded no frame within {START_S} s")

    def command_for(self, payload: bytes, attachment: bytes, frame_id: int) -> None:
        """Publish a valid frame; the next command must be for it (none for malformed ones)."""
        assert frame_id != 0
        self.rgb.put(payload, attachment=attachment)
        while True:
            try:
                command = self.commands.get(timeout=10)
            except queue.Empty:
                _assert_alive([self.edge])
                raise AssertionError(f"no command for frame {frame_id}") from None
            if command.frame_id != 0:  # not a late answer to a warm-up frame
                break
        assert command.frame_id == frame_id, f"a command for frame {command.frame_id}"

    def frames(self, outcome: str) -> float:
        """The edge's own count of frames by outcome, from its Prometheus endpoint."""
        text = httpx.get(self._metrics_url, timeout=5).text
        found = re.search(
            rf'^activeface_edge_frames_total\{{outcome="{outcome}"\}} (\S+)$', text, re.M
        )
        return float(found.group(1)) if found else 0.0


@pytest.fixture()
def edge_target(tmp_path: Path) -> Iterator[_EdgeTarget]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    metrics_port = free_port()
    with open_session(ZenohSettings(zenoh_listen=[endpoint])) as session:
        edge = _edge(tmp_path / "edge.log", "--zenoh-connect", endpoint,
                     "--metrics-port", str(metrics_port))  # fmt: skip
        with edge:
            target = _EdgeTarget(session, edge, metrics_port)
            target.warm_up()
            yield target


@_BOMB_WARNINGS
def test_malformed_frames_are_counted_and_dropped_by_a_running_edge(
    edge_target: _EdgeTarget,
) -> None:
    sent = runs = checkable = 0

    @given(st.lists(malformed_frames, min_size=1, max_size=6), valid_frames())
    @FUZZ
    def fire(batch: list[tuple[bytes, bytes | None]], valid: tuple[bytes, bytes, int]) -> None:
        nonlocal sent, runs, checkable
        for payload, attachment in batch:
            edge_target.rgb.put(payload, attachment=attachment)
        sent += len(batch)
        checkable += sum(1 for frame in batch if _fails_its_check(*frame))
        # Each valid frame as a new drone run: the same frame id again would be a repeat.
        runs += 1
        payload, attachment, frame_id = valid
        info = {**json.loads(attachment), "run_id": runs}
        edge_target.command_for(payload, json.dumps(info).encode(), frame_id)
        # A frame whose only fault is in its pixels is found malformed when the edge loop
        # decodes it; one that a newer frame replaced first was never decoded: it counts as
        # dropped. Every malformed frame is one or the other, and no valid frame is either.
        assert edge_target.frames("malformed") + edge_target.frames("dropped") == sent
        # Faults the callback's check sees (info, sizes, JPEG header) are never just drops.
        assert edge_target.frames("malformed") >= checkable

    fire()
    assert sent > 0
    summary = _stop_edge(edge_target.edge)
    assert summary["frames_malformed"] + summary["frames_dropped"] == sent


def _fails_its_check(payload: bytes, attachment: bytes | None) -> bool:
    """Whether :func:`protocol.check_frame` (what the edge's callback runs) refuses the frame."""
    try:
        protocol.check_frame(payload, attachment, 3840 * 2160)
    except protocol.MessageError:
        return True
    return False


class _DroneTarget:
    """The edge's side of a running drone process: publishes commands, watches its state."""

    def __init__(self, session: zenoh.Session, sim: ChildProcess) -> None:
        self.sim = sim
        self.cmd = session.declare_publisher(
            protocol.key(DRONE, protocol.CMD), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.states = _States()
        self._subscriber = self.states.subscribe(session)


@pytest.fixture()
def drone_target(people: list[Path], tmp_path: Path) -> Iterator[_DroneTarget]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim = _sim(people[0], tmp_path / "sim.log", "--zenoh-listen", endpoint)
    with sim, open_session(ZenohSettings(zenoh_connect=[endpoint])) as session:
        target = _DroneTarget(session, sim)
        target.states.wait(lambda s: True, "of frame 0", START_S, [sim])  # re-sent until then
        yield target


def test_malformed_commands_are_counted_and_dropped_by_a_running_drone(
    drone_target: _DroneTarget,
) -> None:
    rejected = stale = applied = 0

    @given(st.data())
    @FUZZ
    def fire(data: st.DataObject) -> None:
        nonlocal rejected, stale, applied
        state = drone_target.states.latest
        assert state is not None
        current = state.frame_id
        for _ in range(data.draw(st.integers(1, 6), label="batch")):
            if data.draw(st.booleans(), label="stale"):
                drone_target.cmd.put(data.draw(stale_commands(current)))
                stale += 1
            else:
                drone_target.cmd.put(data.draw(rejected_commands))
                rejected += 1
        # A valid command for the current frame still moves the drone on; the state it then
        # publishes counts every rejected command before it.
        drone_target.cmd.put(Command(frame_id=current, action=0).to_json_bytes())
        applied += 1
        after = drone_target.states.wait(
            lambda s: s.frame_id > current, f"after frame {current}", 10, [drone_target.sim]
        )
        assert after.frame_id == current + 1
        assert (after.actions_rejected, after.actions_applied) == (rejected, applied)

    fire()
    assert rejected > 0 and stale > 0
    counters = _drone_counters(drone_target.sim)
    assert (counters["rejected"], counters["stale"], counters["applied"]) == (
        rejected,
        stale,
        applied,
    )
