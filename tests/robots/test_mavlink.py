"""``activeface mavlink`` against a flight controller played by MAVSDK (tests/mavlink_vehicle.py).

The integration tests run the real adapter (``python -P -m activeface mavlink``) on loopback
UDP: it listens (``udpin``), the MAVSDK vehicle sends to it, as PX4 SITL does to a companion
computer. The test is a Zenoh peer of the adapter: it publishes ``cmd`` and reads ``vehicle``;
what the adapter sent is what MAVSDK decoded on the vehicle's side. Every wait has a deadline;
each adapter is stopped with SIGTERM and must exit 0 with its JSON summary.

The unit tests check the geometry of the moves (:mod:`activeface.robots.mavlink_geometry`)
against facts independent of its formulas (chord lengths, the heading onto the person), and the
decoding of heartbeats, rangefinders and ``--connect`` URLs.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mavlink_vehicle import ARDUCOPTER_MODES, PX4_MODES, MavsdkVehicle, Setpoint
from pymavlink import mavutil
from zenoh_messages import rejected_commands

from activeface import protocol
from activeface.actions import Action
from activeface.config import options_from_args
from activeface.errors import CommandError
from activeface.process import ChildProcess, free_port, python_argv
from activeface.protocol import Command, MessageError, VehicleState
from activeface.robots.mavlink import POSITION_YAW_TYPE_MASK, link_device
from activeface.robots.mavlink import STREAM_INTERVALS_US as STREAMS
from activeface.robots.mavlink_geometry import NedPose, around_person, move, wrap_rad
from activeface.robots.mavlink_vehicle import (
    Vehicle,
    autopilot_kind,
    heartbeat_mode,
    rangefinder_m,
)
from activeface.robots.settings import MavlinkSettings
from activeface.zenoh_session import ZenohSettings, open_session

mavlink = mavutil.mavlink
DRONE = "mav1"
START_S = 30.0  # an adapter process up and a first vehicle message over Zenoh
WAIT_S = 10.0  # anything else that should happen within a few setpoint periods
MAV_FRAME_LOCAL_NED = 1
POSITION_TOLERANCE_M = 1e-4  # float32 on the wire
YAW_TOLERANCE_RAD = 1e-4


# -- the rig: an adapter process, a MAVSDK vehicle, a Zenoh session ------------------------------


def _udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class _Telemetry:
    """The adapter's latest ``vehicle`` message, as this test's session sees it."""

    def __init__(self, session: zenoh.Session) -> None:
        self._condition = threading.Condition()
        self.latest: VehicleState | None = None
        self.errors: list[MessageError] = []
        self._subscriber = session.declare_subscriber(
            protocol.key(DRONE, protocol.VEHICLE), self._on_vehicle
        )

    def _on_vehicle(self, sample: zenoh.Sample) -> None:
        try:
            state = protocol.decode_json(VehicleState, sample.payload.to_bytes())
        except MessageError as error:
            self.errors.append(error)
            return
        with self._condition:
            self.latest = state
            self._condition.notify_all()

    def wait(
        self, ok: Callable[[VehicleState], bool], what: str, adapter: ChildProcess
    ) -> VehicleState:
        deadline_s = time.monotonic() + (START_S if self.latest is None else WAIT_S)
        with self._condition:
            while self.latest is None or not ok(self.latest):
                assert not self.errors, f"a malformed vehicle message: {self.errors[0]}"
                assert adapter.returncode is None, f"the adapter exited; see {adapter.log_path}"
                remaining_s = deadline_s - time.monotonic()
                if remaining_s <= 0:
                    raise AssertionError(f"no vehicle message {what}; last {self.latest}")
                self._condition.wait(min(remaining_s, 0.2))
            return self.latest


class _Rig:
    def __init__(
        self,
        adapter: ChildProcess,
        vehicle: MavsdkVehicle,
        session: zenoh.Session,
        metrics_port: int,
    ) -> None:
        self.adapter = adapter
        self.vehicle = vehicle
        self.telemetry = _Telemetry(session)
        self.cmd = session.declare_publisher(
            protocol.key(DRONE, protocol.CMD), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._metrics_url = f"http://127.0.0.1:{metrics_port}/metrics"
        self._frame_id = 0

    def send(self, action: Action) -> None:
        self._frame_id += 1
        command = Command(frame_id=self._frame_id, action=int(action), action_name=action.label)
        self.cmd.put(command.to_json_bytes())

    def wait(self, ok: Callable[[VehicleState], bool], what: str) -> VehicleState:
        return self.telemetry.wait(ok, what, self.adapter)

    def wait_target(self, expected: Sequence[float], after: int, what: str) -> int:
        """The index of the first setpoint past ``after`` at ``expected`` (n, e, d, yaw)."""
        setpoints = self.vehicle.wait_setpoints(
            lambda s: any(_at(p, expected) for p in s[after + 1 :]), what, WAIT_S
        )
        return next(i for i in range(after + 1, len(setpoints)) if _at(setpoints[i], expected))

    def metric(self, name: str, **labels: str) -> float:
        """A series of the adapter's /metrics (0 when absent)."""
        text = httpx.get(self._metrics_url, timeout=5).text
        selector = ",".join(f'{k}="{v}"' for k, v in labels.items())
        series = re.escape(f"{name}{{{selector}}}" if selector else name)
        found = re.search(rf"^{series} (\S+)$", text, re.M)
        return float(found.group(1)) if found else 0.0

    def stop(self) -> dict[str, Any]:
        """SIGTERM the adapter: exit 0 and its summary line."""
        self.adapter.stop(grace_s=10)
        log_text = self.adapter.log_path.read_text()
        assert self.adapter.returncode == 0, f"exit {self.adapter.returncode}:\n{log_text}"
        for line in reversed(log_text.splitlines()):
            if line.startswith('{"mavlink"'):
                summary = json.loads(line)["mavlink"]
                assert isinstance(summary, dict)
                return summary
        raise AssertionError(f"no summary line:\n{log_text}")


def _at(setpoint: Setpoint, expected: Sequence[float]) -> bool:
    north_m, east_m, down_m, yaw_rad = expected
    return (
        abs(setpoint.north_m - north_m) < POSITION_TOLERANCE_M
        and abs(setpoint.east_m - east_m) < POSITION_TOLERANCE_M
        and abs(setpoint.down_m - down_m) < POSITION_TOLERANCE_M
        and abs(wrap_rad(setpoint.yaw_rad - yaw_rad)) < YAW_TOLERANCE_RAD
    )


@pytest.fixture()
def rig(tmp_path: Path) -> Iterator[Callable[..., _Rig]]:
    """``rig(vehicle, *adapter_args)``: the vehicle started and an adapter connected to it."""
    with ExitStack() as stack:

        def start(vehicle: MavsdkVehicle, *adapter_args: str) -> _Rig:
            port, metrics_port = _udp_port(), free_port()
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            session = stack.enter_context(open_session(ZenohSettings(zenoh_listen=[endpoint])))
            adapter = ChildProcess(
                ["mavlink", "--drone", DRONE, "--connect", f"udpin://127.0.0.1:{port}",
                 "--zenoh-connect", endpoint, "--metrics-port", str(metrics_port),
                 "--telemetry-hz", "20", *adapter_args],
                tmp_path / "mavlink.log",
            )  # fmt: skip
            stack.enter_context(adapter)
            stack.enter_context(vehicle.start(port))
            rig = _Rig(adapter, vehicle, session, metrics_port)
            rig.wait(lambda s: s.target_north_m is not None, "with a setpoint")
            return rig

        yield start


# -- commands -> setpoints ----------------------------------------------------------------------


def _heading(pose: Sequence[float], distance_m: float) -> tuple[float, float, float, float]:
    north_m, east_m, down_m, yaw_rad = pose
    return (
        north_m + distance_m * math.cos(yaw_rad),
        east_m + distance_m * math.sin(yaw_rad),
        down_m,
        yaw_rad,
    )


def _assert_arc(before: Sequence[float], after: Setpoint, range_m: float, angle_deg: float) -> None:
    """``after`` is ``angle_deg`` (positive: the vehicle's own left) around the person
    ``range_m`` ahead of ``before``, facing them: checked from distances and headings only."""
    person = _heading(before, range_m)
    chord_m = math.dist(before[:2], (after.north_m, after.east_m))
    chord_expected_m = 2 * range_m * math.sin(math.radians(abs(angle_deg)) / 2)
    assert chord_m == pytest.approx(chord_expected_m, abs=1e-4)
    assert math.dist(person[:2], (after.north_m, after.east_m)) == pytest.approx(range_m, abs=1e-4)
    onto_person = math.atan2(person[1] - after.east_m, person[0] - after.north_m)
    assert wrap_rad(onto_person - after.yaw_rad) == pytest.approx(0, abs=1e-4)
    assert wrap_rad(after.yaw_rad - before[3]) == pytest.approx(math.radians(angle_deg), abs=1e-4)
    # The vehicle's own left is -y of its body frame: (sin yaw, -cos yaw) in north/east.
    left = (math.sin(before[3]), -math.cos(before[3]))
    sideways = (after.north_m - before[0]) * left[0] + (after.east_m - before[1]) * left[1]
    assert math.copysign(1, sideways) == math.copysign(1, angle_deg)


@pytest.mark.integration
def test_each_move_becomes_one_setpoint_in_order(rig: Callable[..., _Rig]) -> None:
    """Forward, left, backward, right from a yawed start: each command is one new position
    target (LOCAL_NED, position and yaw), in order, at the geometry of docs/robots.md; between
    them the same target streams; the telemetry mirrors the vehicle; our HEARTBEAT is 1 Hz."""
    start = (2.0, -1.0, -1.5, math.radians(30.0))
    vehicle = MavsdkVehicle("px4", pose=(2.0, -1.0, -1.5, 30.0))
    r = rig(vehicle, "--range-m", "3.0")
    first = r.wait_target(start, -1, "at the start pose")

    r.send(Action.FORWARD)
    forward = _heading(start, 0.1)
    i_forward = r.wait_target(forward, first, "after forward")
    r.send(Action.LEFT)
    setpoints = vehicle.wait_setpoints(
        lambda s: any(not _at(p, forward) for p in s[i_forward:]), "after left", WAIT_S
    )
    i_left = next(i for i in range(i_forward, len(setpoints)) if not _at(setpoints[i], forward))
    left = setpoints[i_left]
    _assert_arc(forward, left, 2.9, 5.0)
    r.send(Action.BACKWARD)
    backward = _heading(left.position, -0.1)
    i_backward = r.wait_target(backward, i_left, "after backward")
    r.send(Action.RIGHT)
    setpoints = vehicle.wait_setpoints(
        lambda s: any(not _at(p, backward) for p in s[i_backward:]), "after right", WAIT_S
    )
    right = next(p for p in setpoints[i_backward:] if not _at(p, backward))
    _assert_arc(backward, right, 3.0, -5.0)

    # One new target per command, in order; every setpoint a LOCAL_NED position + yaw target
    # for the vehicle's system and component.
    distinct: list[Setpoint] = []
    for setpoint in setpoints:
        if not distinct or not _at(setpoint, distinct[-1].position):
            distinct.append(setpoint)
    expected = [start, forward, left.position, backward, right.position]
    assert len(distinct) == len(expected)
    assert all(_at(p, e) for p, e in zip(distinct, expected, strict=True)), distinct
    assert {(p.frame, p.type_mask) for p in setpoints} == {
        (MAV_FRAME_LOCAL_NED, POSITION_YAW_TYPE_MASK)
    }
    assert {(p.target_system, p.target_component) for p in setpoints} == {(1, 25)}

    state = r.wait(lambda s: s.moves_applied == 4, "after 4 moves")
    assert (state.autopilot, state.mode, state.armed, state.in_control) == (
        "px4", "OFFBOARD", True, True,
    )  # fmt: skip
    assert (state.battery_v, state.battery_pct, state.range_source) == (12.3, 80, "configured")
    assert state.range_m == pytest.approx(3.0)
    state = r.wait(
        lambda s: s.north_m is not None and abs(s.north_m - right.north_m) < 1e-4,
        "at the vehicle's new position",
    )
    assert (state.east_m, state.down_m) == pytest.approx((right.east_m, -1.5), abs=1e-4)
    assert math.radians(state.yaw_deg or 0) == pytest.approx(right.yaw_rad, abs=1e-4)

    heartbeats = vehicle.wait_messages("HEARTBEAT", 3, WAIT_S)
    assert {(f["type"], f["autopilot"]) for _, f in heartbeats} == {
        (mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID)
    }
    gaps_s = [b - a for (a, _), (b, _) in itertools.pairwise(heartbeats)]
    assert all(0.6 < gap_s < 1.4 for gap_s in gaps_s), gaps_s
    summary = r.stop()
    assert (summary["moves_applied"], summary["refused"], summary["malformed"]) == (4, {}, 0)


@pytest.mark.integration
@pytest.mark.parametrize(("autopilot", "other_mode"), [("px4", "POSCTL"), ("ardupilot", "LOITER")])
def test_no_move_while_disarmed_or_in_another_mode(
    rig: Callable[..., _Rig], autopilot: str, other_mode: str
) -> None:
    """Disarmed, then armed in a manual mode: moves are refused and the setpoint is the
    vehicle's own position, wherever its pilot flies it. Armed in OFFBOARD / GUIDED: the next
    move starts from there. The adapter never arms the vehicle or changes its mode."""
    vehicle = MavsdkVehicle(autopilot, armed=False)  # type: ignore[arg-type]
    r = rig(vehicle)
    r.wait(lambda s: s.hold == "not_in_control" and s.autopilot == autopilot, "disarmed")
    r.send(Action.FORWARD)
    r.wait(lambda s: s.moves_refused == 1, "after a refused forward")

    vehicle.set_pose(1.0, 1.0, -2.0, 90.0)  # flown there by its pilot
    vehicle.set_mode(other_mode)
    vehicle.set_armed(True)
    flown = (1.0, 1.0, -2.0, math.radians(90.0))
    i_flown = r.wait_target(flown, -1, "following the vehicle")
    r.wait(lambda s: s.armed and s.mode == other_mode, f"armed in {other_mode}")
    r.send(Action.BACKWARD)
    r.wait(lambda s: s.moves_refused == 2, "after a refused backward")
    held = vehicle.setpoints()
    assert all(not p.armed or p.mode == other_mode for p in held)
    assert all(_at(p, flown) for p in held[i_flown:])

    vehicle.set_mode("OFFBOARD" if autopilot == "px4" else "GUIDED")
    r.wait(lambda s: s.in_control, "in control")
    r.send(Action.FORWARD)
    r.wait_target(_heading(flown, 0.1), i_flown, "after forward in control")
    assert r.metric("activeface_mavlink_refusals_total", reason="disarmed") == 1
    assert r.metric("activeface_mavlink_refusals_total", reason="mode") == 1

    sent = vehicle.message_names()
    assert not sent & {"SET_MODE", "COMMAND_INT"}, sent
    commands = {f["command"] for _, f in vehicle.messages("COMMAND_LONG")}
    assert commands == {mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}  # never arm or set a mode
    summary = r.stop()
    assert summary["refused"] == {"disarmed": 1, "mode": 1}
    assert summary["moves_applied"] == 1


@pytest.mark.integration
def test_holds_after_the_command_timeout_and_resumes(rig: Callable[..., _Rig]) -> None:
    """No command for --cmd-timeout-s: the adapter reports a hold (a position target needs no
    more to hold: the last one streams on) and the next command moves again."""
    r = rig(MavsdkVehicle("px4"), "--cmd-timeout-s", "1.0")
    r.wait(lambda s: s.hold == "cmd_timeout", "holding: no command yet")
    start = r.vehicle.pose()
    r.send(Action.FORWARD)
    forward = _heading(start, 0.1)
    i_forward = r.wait_target(forward, -1, "after forward")
    applied_s = r.vehicle.setpoints()[i_forward].received_s
    r.wait(lambda s: s.hold is None, "following commands")
    r.wait(lambda s: s.hold == "cmd_timeout", "holding on the command timeout")
    held_s = time.monotonic()
    assert 0.8 < held_s - applied_s < 2.5
    # The hold is the last setpoint, streamed on.
    setpoints = r.vehicle.wait_setpoints(
        lambda s: sum(p.received_s > held_s for p in s) >= 3, "streamed while holding", WAIT_S
    )
    assert all(_at(p, forward) for p in setpoints[i_forward:])
    r.send(Action.FORWARD)
    r.wait_target(_heading(forward, 0.1), i_forward, "after forward again")
    r.wait(lambda s: s.hold is None, "following commands again")
    summary = r.stop()
    assert summary["holds"]["cmd_timeout"] >= 2  # from the start, after the first forward
    assert summary["moves_applied"] == 2


@pytest.mark.integration
def test_holds_while_the_heartbeat_is_lost(rig: Callable[..., _Rig]) -> None:
    vehicle = MavsdkVehicle("px4", heartbeat_hz=5)
    r = rig(vehicle, "--heartbeat-timeout-s", "1.0", "--cmd-timeout-s", "60")
    start = vehicle.pose()
    requests = len(STREAMS)
    vehicle.wait_messages("COMMAND_LONG", requests, WAIT_S)
    vehicle.stop_heartbeat()
    r.wait(lambda s: not s.connected and s.hold == "heartbeat_lost", "with the heartbeat lost")
    lost_s = time.monotonic()
    r.send(Action.FORWARD)
    r.wait(lambda s: s.moves_refused == 1, "after a refused forward")
    setpoints = vehicle.wait_setpoints(
        lambda s: sum(p.received_s > lost_s for p in s) >= 3, "streamed while lost", WAIT_S
    )
    assert all(_at(p, start) for p in setpoints)

    vehicle.start_heartbeat()
    r.wait(lambda s: s.connected and s.hold is None, "with the heartbeat back")
    r.send(Action.FORWARD)
    r.wait_target(_heading(start, 0.1), len(setpoints) - 1, "after forward")
    # The telemetry streams are asked for again (an autopilot that rebooted forgot them).
    asked = vehicle.wait_messages("COMMAND_LONG", 2 * requests, WAIT_S)
    assert [f["param1"] for _, f in asked] == 2 * list(STREAMS)
    assert r.metric("activeface_mavlink_holds_total", reason="heartbeat_lost") == 1
    summary = r.stop()
    assert summary["refused"] == {"no_heartbeat": 1}
    assert summary["moves_applied"] == 1


@pytest.mark.integration
def test_the_geofence_refuses_moves_out_of_range_or_altitude(rig: Callable[..., _Rig]) -> None:
    vehicle = MavsdkVehicle("ardupilot")
    r = rig(vehicle, "--range-m", "1.0", "--min-range-m", "0.95", "--max-range-m", "1.15",
            "--min-altitude-m", "1.0", "--max-altitude-m", "3.0")  # fmt: skip
    start = vehicle.pose()
    r.send(Action.FORWARD)  # to 0.9 m
    r.wait(lambda s: s.moves_refused == 1, "after forward past the nearest range")
    r.send(Action.BACKWARD)  # to 1.1 m
    back = _heading(start, -0.1)
    i_back = r.wait_target(back, -1, "after backward")
    r.send(Action.BACKWARD)  # to 1.2 m
    r.wait(lambda s: s.moves_refused == 2, "after backward past the farthest range")
    assert r.wait(lambda s: True, "").range_m == pytest.approx(1.1)

    vehicle.set_armed(False)  # its pilot takes over, climbs above the fence, arms again
    vehicle.set_pose(0.0, 0.0, -3.5, 0.0)
    high = (0.0, 0.0, -3.5, 0.0)
    i_high = r.wait_target(high, i_back, "following the vehicle up")
    r.wait(lambda s: not s.armed and s.target_down_m == pytest.approx(-3.5), "disarmed, up")
    vehicle.set_armed(True)
    r.wait(lambda s: s.in_control, "in control")
    r.send(Action.LEFT)
    r.wait(lambda s: s.moves_refused == 3, "after a left above the fence")
    assert all(_at(p, high) for p in vehicle.setpoints()[i_high:])
    assert r.metric("activeface_mavlink_refusals_total", reason="range") == 2
    assert r.metric("activeface_mavlink_refusals_total", reason="altitude") == 1
    summary = r.stop()
    assert summary["refused"] == {"range": 2, "altitude": 1}
    assert summary["moves_applied"] == 1


@pytest.mark.integration
def test_arcs_use_the_rangefinder_range(rig: Callable[..., _Rig]) -> None:
    vehicle = MavsdkVehicle("px4")
    vehicle.set_range(2.0)
    r = rig(vehicle, "--range-m", "3.0")
    r.wait(lambda s: s.range_source == "sensor" and s.range_m == 2.0, "with the sensor's range")
    start = vehicle.pose()
    r.send(Action.RIGHT)
    setpoints = vehicle.wait_setpoints(
        lambda s: any(not _at(p, start) for p in s), "after right", WAIT_S
    )
    _assert_arc(start, next(p for p in setpoints if not _at(p, start)), 2.0, -5.0)
    r.stop()


@pytest.mark.integration
def test_malformed_commands_are_counted_and_dropped(rig: Callable[..., _Rig]) -> None:
    """Hypothesis batches of commands that break the contract (an action outside setup 2's
    five included), then one of over 64 KiB: each counted once; a valid move still applies."""
    r = rig(MavsdkVehicle("px4"))
    sent = 0

    @given(st.lists(rejected_commands.filter(_not_a_setup2_command), min_size=1, max_size=5))
    @settings(
        max_examples=15,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    )
    def fire(batch: list[bytes]) -> None:
        nonlocal sent
        for payload in batch:
            r.cmd.put(payload)
        sent += len(batch)
        r.wait(lambda s: s.commands_malformed == sent, f"counting {sent} malformed")

    fire()
    r.cmd.put(json.dumps({"frame_id": 1, "action": 1, "action_name": "x" * 70_000}).encode())
    sent += 1
    r.wait(lambda s: s.commands_malformed == sent, "counting an oversized command")
    start = r.vehicle.pose()
    r.send(Action.FORWARD)
    r.wait_target(_heading(start, 0.1), -1, "after a valid forward")
    assert r.metric("activeface_mavlink_commands_total", outcome="malformed") == sent
    summary = r.stop()
    assert (summary["malformed"], summary["commands"], summary["moves_applied"]) == (sent, 1, 1)


def _not_a_setup2_command(payload: bytes) -> bool:
    """zenoh_messages' rejected commands are setup 1's: actions 3 and 4 are valid here."""
    try:
        return protocol.decode_json(Command, payload).action not in range(len(Action))
    except MessageError:
        return True


@pytest.mark.integration
def test_setpoints_are_rate_limited(rig: Callable[..., _Rig]) -> None:
    """At 4 Hz a burst of 6 moves applies at most one per setpoint period (the rest are
    refused as rate), and the stream never exceeds 4 setpoints a second."""
    r = rig(MavsdkVehicle("px4"), "--max-setpoint-hz", "4")
    burst_s = time.monotonic()
    for _ in range(6):
        r.send(Action.FORWARD)
    state = r.wait(lambda s: s.moves_applied + s.moves_refused == 6, "after the burst")
    assert 1 <= state.moves_applied <= 2
    window_s = 2.0
    setpoints = r.vehicle.wait_setpoints(
        lambda s: s[-1].received_s - burst_s > window_s, f"{window_s} s of setpoints", WAIT_S
    )
    in_window = [p for p in setpoints if burst_s <= p.received_s <= burst_s + window_s]
    assert len(in_window) <= 4 * window_s + 1
    summary = r.stop()
    assert summary["refused"] == {"rate": 6 - state.moves_applied}


@pytest.mark.integration
def test_over_tcp_a_closed_link_ends_the_adapter(tmp_path: Path) -> None:
    """ArduPilot SITL's way: the vehicle listens on TCP, the adapter connects. Setpoints flow;
    when the vehicle closes the link the adapter ends with one line and exit 2 (for its
    supervisor to restart it) instead of spinning on the dead socket."""
    port = free_port()
    with MavsdkVehicle("ardupilot").start(port, "tcp") as vehicle:
        adapter = ChildProcess(
            ["mavlink", "--drone", DRONE, "--connect", f"tcp://127.0.0.1:{port}"],
            tmp_path / "mavlink.log",
        )
        with adapter:
            vehicle.wait_setpoints(lambda s: len(s) >= 3, "setpoints over TCP", START_S)
            vehicle.stop()
            assert adapter.wait(timeout_s=WAIT_S) == 2
        errors = [line for line in adapter.log_path.read_text().splitlines() if "error" in line]
    assert len(errors) == 1 and "closed the TCP link" in errors[0], errors


@pytest.mark.integration
@pytest.mark.parametrize(
    ("connect", "named"),
    [
        ("udpin://127.0.0.1:{udp}", "no vehicle heartbeat"),  # nobody sends to it
        ("tcp://127.0.0.1:{tcp}", "cannot open"),  # nobody listens
        ("udpin://127.0.0.1:70000", "port"),
        ("mavlink://somewhere", "connect"),
    ],
)
def test_an_unusable_connect_url_is_one_line_and_exit_2(connect: str, named: str) -> None:
    url = connect.format(udp=_udp_port(), tcp=free_port())
    done = subprocess.run(
        python_argv("-m", "activeface", "mavlink", "--connect", url,
                    "--connect-timeout-s", "0.5"),
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and named in lines[0], done.stderr


# -- unit tests ---------------------------------------------------------------------------------


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, -135.0, 179.0])
@pytest.mark.parametrize(("range_m", "step_deg"), [(4.0, 5.0), (0.5, 5.0), (3.0, 15.0)])
def test_an_arc_step_is_a_chord_of_the_circle_around_the_person(
    yaw_deg: float, range_m: float, step_deg: float
) -> None:
    pose = NedPose(1.0, -2.0, -1.5, math.radians(yaw_deg))
    left = around_person(pose, range_m, step_deg)
    right = around_person(pose, range_m, -step_deg)
    person = _heading((pose.north_m, pose.east_m, pose.down_m, pose.yaw_rad), range_m)
    for moved, sign in ((left, 1), (right, -1)):
        chord_m = math.dist((pose.north_m, pose.east_m), (moved.north_m, moved.east_m))
        assert chord_m == pytest.approx(2 * range_m * math.sin(math.radians(step_deg) / 2))
        assert math.dist(person[:2], (moved.north_m, moved.east_m)) == pytest.approx(range_m)
        onto_person = math.atan2(person[1] - moved.east_m, person[0] - moved.north_m)
        assert wrap_rad(onto_person - moved.yaw_rad) == pytest.approx(0, abs=1e-12)
        turned = wrap_rad(moved.yaw_rad - pose.yaw_rad)
        assert turned == pytest.approx(sign * math.radians(step_deg))
        assert moved.down_m == pose.down_m


def test_left_from_facing_north_goes_west_and_a_full_circle_returns() -> None:
    pose = NedPose(0.0, 0.0, -1.5, 0.0)
    left = around_person(pose, 4.0, 5.0)
    assert left.east_m < 0 and left.yaw_rad > 0  # west; turned clockwise, onto the person
    # 5 deg at 4 m: 0.3490 m of chord, 4 (1 - cos 5 deg) = 0.0152 m closer to the person's line.
    assert (left.north_m, left.east_m) == pytest.approx((0.015221, -0.348623), abs=1e-6)
    circled = pose
    for _ in range(72):
        circled, range_m = move(circled, Action.LEFT, 4.0, 0.1, 5.0)
        assert range_m == 4.0
    assert (circled.north_m, circled.east_m, circled.yaw_rad) == pytest.approx((0, 0, 0), abs=1e-9)


def test_forward_and_backward_move_along_the_heading() -> None:
    pose = NedPose(1.0, 1.0, -2.0, math.radians(90.0))  # facing east
    forward, range_m = move(pose, Action.FORWARD, 3.0, 0.1, 5.0)
    assert (forward.north_m, forward.east_m, forward.down_m) == pytest.approx((1.0, 1.1, -2.0))
    assert range_m == pytest.approx(2.9)
    backward, range_m = move(forward, Action.BACKWARD, range_m, 0.1, 5.0)
    assert (backward.north_m, backward.east_m) == pytest.approx((1.0, 1.0))
    assert range_m == pytest.approx(3.0)
    assert move(pose, Action.STAY, 3.0, 0.1, 5.0) == (pose, 3.0)
    assert wrap_rad(math.radians(190.0)) == pytest.approx(math.radians(-170.0))
    assert wrap_rad(-math.pi) == math.pi


def _received(message: Any, system_id: int = 1, component_id: int = 1) -> Any:
    """``message`` as a receiver decodes it from ``system_id``/``component_id``."""
    sender = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    return mavlink.MAVLink(None).decode(bytearray(message.pack(sender)))


def _heartbeat(autopilot: int, custom_mode: int, armed: bool = True, kind: int = 2) -> Any:
    base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
    return mavlink.MAVLink_heartbeat_message(kind, autopilot, base_mode, custom_mode, 4, 3)


@pytest.mark.parametrize(
    ("autopilot", "custom_mode", "mode", "control"),
    [
        (mavlink.MAV_AUTOPILOT_PX4, 6 << 16, "OFFBOARD", True),
        (mavlink.MAV_AUTOPILOT_PX4, 3 << 16, "POSCTL", False),
        (mavlink.MAV_AUTOPILOT_PX4, 4 << 16 | 3 << 24, "LOITER", False),
        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 4, "GUIDED", True),
        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 5, "LOITER", False),
        (mavlink.MAV_AUTOPILOT_GENERIC, 4, "Mode(4)", False),  # whose numbers are unknown
    ],
)
def test_the_mode_and_control_come_from_the_heartbeat(
    autopilot: int, custom_mode: int, mode: str, control: bool
) -> None:
    assert heartbeat_mode(_heartbeat(autopilot, custom_mode)) == mode
    link = mavutil.mavlink_connection("udpin:127.0.0.1:0")
    try:
        vehicle = Vehicle(3.0, link.probably_vehicle_heartbeat)
        vehicle.handle(_received(_heartbeat(autopilot, custom_mode)), now_s=10.0)
        assert vehicle.mode == mode and vehicle.in_control(10.0) is control
        assert not vehicle.in_control(13.0)  # the heartbeat timed out
        vehicle.handle(_received(_heartbeat(autopilot, custom_mode, armed=False)), now_s=11.0)
        assert not vehicle.in_control(11.0)
    finally:
        link.close()
    assert PX4_MODES["OFFBOARD"] == (6, 0) and ARDUCOPTER_MODES["GUIDED"] == 4  # the vehicle's


def test_the_vehicle_is_the_first_autopilot_heartbeat_and_only_it_is_read() -> None:
    link = mavutil.mavlink_connection("udpin:127.0.0.1:0")
    try:
        vehicle = Vehicle(3.0, link.probably_vehicle_heartbeat)
        camera = _heartbeat(mavlink.MAV_AUTOPILOT_INVALID, 0, kind=mavlink.MAV_TYPE_CAMERA)
        vehicle.handle(_received(camera, 1, 100), now_s=1.0)
        assert not vehicle.found
        vehicle.handle(_received(_heartbeat(mavlink.MAV_AUTOPILOT_PX4, 6 << 16), 1, 1), 1.0)
        position = mavlink.MAVLink_local_position_ned_message(0, 1.0, 2.0, -3.0, 0, 0, 0)
        vehicle.handle(_received(position, 2, 1), now_s=1.0)  # another system's
        assert vehicle.position_ned_m is None
        vehicle.handle(_received(position, 1, 1), now_s=1.0)
        assert vehicle.position_ned_m == (1.0, 2.0, -3.0) and vehicle.pose() is None
        vehicle.handle(_received(mavlink.MAVLink_attitude_message(0, 0, 0, 0.5, 0, 0, 0)), 1.0)
        pose = vehicle.pose()
        assert pose is not None and (pose.north_m, pose.yaw_rad) == pytest.approx((1.0, 0.5))
        assert vehicle.autopilot == "px4"
        assert autopilot_kind(mavlink.MAV_AUTOPILOT_GENERIC) == "other"
    finally:
        link.close()


@pytest.mark.parametrize(
    ("orientation", "distance_cm", "expected_m"),
    [
        (mavlink.MAV_SENSOR_ROTATION_NONE, 250, 2.5),
        (mavlink.MAV_SENSOR_ROTATION_PITCH_270, 250, None),  # a downward rangefinder
        (mavlink.MAV_SENSOR_ROTATION_NONE, 5000, None),  # past its maximum: no return
    ],
)
def test_only_a_forward_rangefinder_reading_is_a_range(
    orientation: int, distance_cm: int, expected_m: float | None
) -> None:
    reading = mavlink.MAVLink_distance_sensor_message(
        0, 20, 4000, distance_cm, 0, 0, orientation, 0
    )
    assert rangefinder_m(reading) == expected_m


@pytest.mark.parametrize(
    ("url", "device"),
    [
        ("udpin://0.0.0.0:14540", ("udpin:0.0.0.0:14540", 57600)),
        ("udpout://10.0.0.2:14550", ("udpout:10.0.0.2:14550", 57600)),
        ("tcp://127.0.0.1:5760", ("tcp:127.0.0.1:5760", 57600)),
        ("serial:///dev/ttyACM0:921600", ("/dev/ttyACM0", 921600)),
        ("serial:///dev/ttyUSB0", ("/dev/ttyUSB0", 57600)),
    ],
)
def test_connect_urls_become_pymavlink_devices(url: str, device: tuple[str, int]) -> None:
    assert link_device(url) == device


@pytest.mark.parametrize(
    "flags",
    [
        ["--connect", "udp://0.0.0.0:14540"],
        ["--connect", "tcp://host"],
        ["--min-range-m", "5", "--range-m", "3"],
        ["--min-altitude-m", "4", "--max-altitude-m", "2"],
        ["--max-setpoint-hz", "1"],  # PX4 leaves OFFBOARD below 2 Hz
    ],
)
def test_bad_settings_are_refused(flags: list[str]) -> None:
    from activeface.cli import build_parser

    args = build_parser().parse_args(["mavlink", *flags])
    with pytest.raises(CommandError):
        options_from_args(MavlinkSettings, args)
