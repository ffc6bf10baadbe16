"""A video of a simulated person, flown by the edge to a MAVLink vehicle: all real processes.

The video (tests/robot_video.py) is the simulator's render of a person seen from a drone that
approaches and circles them, written by OpenCV's VideoWriter; four processes run as on a drone:
``activeface camera`` publishes the file as ``camera/rgb`` (and serves ``camera/hires``),
``activeface edge`` with the shipped setup-2 policy commands each frame, ``activeface mavlink``
turns each command into a setpoint, and the MAVSDK vehicle of tests/mavlink_vehicle.py decodes
them. The test reads the frames and commands on Zenoh and checks that every command answers a
published frame, in order, and that the vehicle saw one new setpoint per move the adapter
applied, in the order of the commands, of the kind each command asked for. (On a loaded machine
two frames may reach the edge back to back; the adapter applies one move per setpoint period
and refuses the other as ``rate``, which the test accepts and counts, and nothing else.)

The recognition service is left unreachable: a *stay* is then a hover, which the adapter holds.

Every process runs with its default drone id (no ``--drone``: one default for every process of
the Zenoh contract, so that they meet), and the edge with its default policy (the shipped one
of its default setup, 2).
"""

from __future__ import annotations

import itertools
import json
import math
import threading
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest
from mavlink_vehicle import MavsdkVehicle, Setpoint
from robot_video import VIDEO_PATH

from activeface import protocol
from activeface.actions import Action
from activeface.process import ChildProcess, free_port
from activeface.protocol import Command, VehicleState
from activeface.zenoh_session import DEFAULT_DRONE, ZenohSettings, open_session

pytestmark = pytest.mark.integration

DRONE = DEFAULT_DRONE
STEPS = 12
RANGE_M = 3.0
DEADLINE_S = 90.0


class _Observer:
    """The test's Zenoh view of the drone: published frame ids, commands, the last telemetry."""

    def __init__(self) -> None:
        self.frame_ids: list[int] = []
        self.commands: list[Command] = []
        self.vehicle: VehicleState | None = None
        self.changed = threading.Condition()

    def on_frame(self, sample: object) -> None:
        attachment = sample.attachment  # type: ignore[attr-defined]
        info = protocol.decode_json(protocol.FrameInfo, attachment.to_bytes())
        with self.changed:
            self.frame_ids.append(info.frame_id)

    def on_cmd(self, sample: object) -> None:
        payload = sample.payload.to_bytes()  # type: ignore[attr-defined]
        with self.changed:
            self.commands.append(protocol.decode_json(Command, payload))

    def on_vehicle(self, sample: object) -> None:
        payload = sample.payload.to_bytes()  # type: ignore[attr-defined]
        with self.changed:
            self.vehicle = protocol.decode_json(VehicleState, payload)
            self.changed.notify_all()

    def wait_moves(self, moves: int) -> VehicleState:
        with self.changed:
            self.changed.wait_for(
                lambda: (
                    self.vehicle is not None
                    and self.vehicle.moves_applied + self.vehicle.moves_refused >= moves
                ),
                DEADLINE_S,
            )
            assert self.vehicle is not None, "no vehicle telemetry"
            return self.vehicle


def _kind(before: Setpoint, after: Setpoint) -> Action:
    """The move from one target to the next, from geometry alone: a 0.1 m step along the
    heading (yaw unchanged), or an arc step (yaw turned, positive: the vehicle's own left)."""
    turn_deg = math.degrees(
        math.remainder(after.yaw_rad - before.yaw_rad, 2 * math.pi)
    )  # wrapped to [-180, 180]
    if abs(turn_deg) > 1.0:
        assert abs(abs(turn_deg) - 5.0) < 1e-3, turn_deg
        return Action.LEFT if turn_deg > 0 else Action.RIGHT
    along_m = (after.north_m - before.north_m) * math.cos(before.yaw_rad) + (
        after.east_m - before.east_m
    ) * math.sin(before.yaw_rad)
    step_m = math.dist((before.north_m, before.east_m), (after.north_m, after.east_m))
    assert abs(step_m - 0.1) < 1e-4 and abs(abs(along_m) - 0.1) < 1e-4, (before, after)
    return Action.FORWARD if along_m > 0 else Action.BACKWARD


def _is_subsequence(part: list[Action], whole: list[Action]) -> bool:
    remaining = iter(whole)
    return all(any(a == b for b in remaining) for a in part)


def _distinct(setpoints: list[Setpoint]) -> list[Setpoint]:
    targets: list[Setpoint] = []
    for setpoint in setpoints:
        if not targets or math.dist(setpoint.position, targets[-1].position) > 1e-6:
            targets.append(setpoint)
    return targets


@pytest.fixture()
def flight(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[tuple[_Observer, MavsdkVehicle, dict[str, Any]]]:
    """The vehicle, the adapter, the camera and the edge started with their default drone ids;
    yields once the edge has flown its mission (exit 0) and the adapter has taken every
    command and stopped (with its summary)."""
    for name in ("ACTIVEFACE_DRONE", "ACTIVEFACE_POLICY", "ACTIVEFACE_SETUP"):
        monkeypatch.delenv(name, raising=False)  # the defaults are under test
    observer = _Observer()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    udp_port = free_port()
    with ExitStack() as stack:
        session = stack.enter_context(open_session(ZenohSettings(zenoh_listen=[endpoint])))
        for topic, callback in (
            (protocol.CAMERA_RGB, observer.on_frame),
            (protocol.CMD, observer.on_cmd),
            (protocol.VEHICLE, observer.on_vehicle),
        ):
            stack.callback(
                session.declare_subscriber(protocol.key(DRONE, topic), callback).undeclare
            )
        vehicle = stack.enter_context(
            MavsdkVehicle("px4", pose=(0.0, 0.0, -1.5, 0.0)).start(udp_port)
        )
        zenoh_flags = ["--zenoh-connect", endpoint]  # and no --drone
        adapter_args = [
            "mavlink", *zenoh_flags, "--connect", f"udpin://127.0.0.1:{udp_port}",
            "--range-m", str(RANGE_M), "--telemetry-hz", "20",
        ]  # fmt: skip
        adapter = stack.enter_context(ChildProcess(adapter_args, tmp_path / "mavlink.log"))
        with observer.changed:
            assert observer.changed.wait_for(lambda: observer.vehicle is not None, DEADLINE_S), (
                adapter.log_path.read_text()
            )
        stack.enter_context(
            ChildProcess(
                ["camera", *zenoh_flags, "--source", str(VIDEO_PATH), "--loop"],
                tmp_path / "camera.log",
            )
        )
        edge = ChildProcess(
            ["edge", *zenoh_flags, "--max-steps", str(STEPS),
             "--server-url", f"http://127.0.0.1:{free_port()}", "--http-retries", "0",
             "--summary", str(tmp_path / "missions.jsonl")],
            tmp_path / "edge.log",
        )  # fmt: skip
        with edge:
            assert edge.wait(DEADLINE_S) == 0, edge.log_path.read_text()
        moves = sum(c.action != Action.STAY for c in observer.commands)
        observer.wait_moves(moves)
        adapter.stop(grace_s=10)
        log_text = adapter.log_path.read_text()
        assert adapter.returncode == 0, log_text
        (summary_line,) = [line for line in log_text.splitlines() if line.startswith('{"mavlink"')]
        yield observer, vehicle, json.loads(summary_line)["mavlink"]


def test_a_video_is_flown_to_mavlink_setpoints_one_per_move_in_order(
    flight: tuple[_Observer, MavsdkVehicle, dict[str, Any]], tmp_path: Path
) -> None:
    observer, vehicle, adapter_summary = flight
    mission = json.loads((tmp_path / "missions.jsonl").read_text().splitlines()[-1])
    assert mission["steps"] == STEPS
    commands = observer.commands
    assert len(commands) == STEPS
    # Every command answers a frame the camera published, each frame once, in order.
    frame_ids = [c.frame_id for c in commands]
    assert set(frame_ids) <= set(observer.frame_ids)
    assert frame_ids == sorted(set(frame_ids))

    state = observer.vehicle
    assert state is not None
    assert (state.in_control, state.commands_malformed) == (True, 0)
    moves = [Action(c.action) for c in commands if c.action != Action.STAY]
    refused = adapter_summary["refused"]
    assert set(refused) <= {"rate"}, refused
    assert (
        state.moves_applied
        == adapter_summary["moves_applied"]
        == len(moves) - sum(refused.values())
    )
    # The vehicle decoded the start target, then one new target per applied move, in command
    # order (every move, unless the rate limit refused one).
    targets = _distinct(vehicle.setpoints())
    assert len(targets) == state.moves_applied + 1, targets
    decoded = [_kind(a, b) for a, b in itertools.pairwise(targets)]
    assert decoded == moves if not refused else _is_subsequence(decoded, moves)


def test_every_process_of_the_zenoh_contract_has_the_same_default_drone() -> None:
    """Those that run above, and the simulated drone and the ROS 2 bridge, by their settings
    and the help their flags show."""
    from activeface.cli import build_parser
    from activeface.client.settings import EdgeSettings
    from activeface.robots.settings import CameraSettings, MavlinkSettings, Ros2Settings
    from activeface.sim.settings import DroneSettings

    for settings in (EdgeSettings, DroneSettings, CameraSettings, MavlinkSettings, Ros2Settings):
        assert settings.model_fields["drone"].default == DEFAULT_DRONE, settings
    subcommands = next(
        a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction"
    ).choices  # type: ignore[attr-defined]
    for command in ("edge", "sim", "camera", "mavlink", "ros2"):
        (flag,) = [a for a in subcommands[command]._actions if "--drone" in a.option_strings]
        assert f"(default: {DEFAULT_DRONE})" in flag.help, (command, flag.help)
