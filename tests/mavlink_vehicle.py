"""A flight controller for tests, played by MAVSDK: the other MAVLink implementation (the
adapter under test, ``activeface mavlink``, speaks pymavlink), over loopback UDP.

The vehicle sends what PX4 or ArduPilot send a companion computer: HEARTBEAT (its mode and
arming, with that autopilot's mode numbers), LOCAL_POSITION_NED, ATTITUDE, SYS_STATUS and, when
given a range, a forward DISTANCE_SENSOR. It decodes, with MAVSDK's MavlinkDirectServer, every
message the adapter sends (:meth:`MavsdkVehicle.messages`), keeps each
SET_POSITION_TARGET_LOCAL_NED as a :class:`Setpoint`, and, like an ideal autopilot, jumps to a
position setpoint while it is armed in OFFBOARD / GUIDED (``follow``).

Component id: MAVSDK's server component sends a HEARTBEAT of its own once it hears another
system. As component 1 it says MAV_AUTOPILOT_GENERIC with base_mode 0, which would contradict
the autopilot's every second; as any other component (25 here, MAV_COMP_ID_USER1) it says
MAV_AUTOPILOT_INVALID, which pymavlink, and so the adapter, take for a non-vehicle component and
ignore. The autopilot's HEARTBEAT is sent through MavlinkDirectServer from that component.

Use::

    with MavsdkVehicle("px4").start(port) as vehicle:   # the adapter listens on udpin://...:port
        vehicle.wait_setpoints(lambda s: len(s) > 3, "a setpoint stream", 20)
        vehicle.set_armed(False); vehicle.set_mode("POSCTL"); vehicle.stop_heartbeat()
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal

from mavsdk import Configuration, Mavsdk, log_subscribe
from mavsdk.plugins.mavlink_direct_server import MavlinkDirectServer, MavlinkMessage

log = logging.getLogger(__name__)

VEHICLE_SYSTEM_ID = 1
VEHICLE_COMPONENT_ID = 25  # see the module docstring
MAV_FRAME_LOCAL_NED = 1
MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT = {"px4": 12, "ardupilot": 3}  # MAV_AUTOPILOT_PX4, MAV_AUTOPILOT_ARDUPILOTMEGA
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_ACTIVE = 4
#: PX4's (main mode, sub mode) of px4_custom_mode.h.
PX4_MODES = {"MANUAL": (1, 0), "POSCTL": (3, 0), "LOITER": (4, 3), "OFFBOARD": (6, 0)}
#: ArduCopter's mode numbers.
ARDUCOPTER_MODES = {"STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "POSHOLD": 16}
#: The mode in which each autopilot follows position setpoints.
CONTROL_MODE = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}

Autopilot = Literal["px4", "ardupilot"]


@dataclass(frozen=True)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED as MAVSDK decoded it, and the vehicle's state when it
    arrived (``received_s``: time.monotonic())."""

    received_s: float
    frame: int
    type_mask: int
    north_m: float
    east_m: float
    down_m: float
    yaw_rad: float
    target_system: int
    target_component: int
    armed: bool
    mode: str

    @property
    def position(self) -> tuple[float, float, float, float]:
        """(north_m, east_m, down_m, yaw_rad)."""
        return self.north_m, self.east_m, self.down_m, self.yaw_rad


class MavsdkVehicle:
    """The vehicle; :meth:`start` connects it to an adapter listening on a UDP port."""

    def __init__(
        self,
        autopilot: Autopilot = "px4",
        *,
        armed: bool = True,
        mode: str | None = None,
        pose: tuple[float, float, float, float] = (0.0, 0.0, -1.5, 0.0),
        heartbeat_hz: float = 1.0,
        telemetry_hz: float = 10.0,
        follow: bool = True,
    ) -> None:
        """``mode``: a name of :data:`PX4_MODES` or :data:`ARDUCOPTER_MODES` (default: the
        autopilot's offboard mode); ``pose``: north, east, down (m) and yaw (deg)."""
        self.autopilot = autopilot
        self.follow = follow
        self._heartbeat_period_s = 1.0 / heartbeat_hz
        self._telemetry_period_s = 1.0 / telemetry_hz
        self._condition = threading.Condition()
        self._armed = armed
        self._mode = mode or CONTROL_MODE[autopilot]
        self._custom_mode(self._mode)  # a bad name fails here
        north_m, east_m, down_m, yaw_deg = pose
        self._pose = (north_m, east_m, down_m, math.radians(yaw_deg))
        self._range_m: float | None = None
        self._heartbeat_on = True
        self._battery = (12.3, 80)  # volts, percent
        self._setpoints: list[Setpoint] = []
        self._messages: list[tuple[float, str, dict[str, Any]]] = []
        self._stopping = threading.Event()
        self._sdk: Mavsdk | None = None
        self._server: MavlinkDirectServer | None = None
        self._sender: threading.Thread | None = None
        self._started_s = time.monotonic()

    # -- lifecycle --------------------------------------------------------------------------------

    def start(self, port: int, transport: Literal["udp", "tcp"] = "udp") -> MavsdkVehicle:
        """udp: send to (and hear from) an adapter on ``udpin://127.0.0.1:port``, as PX4 SITL
        does; tcp: listen on ``127.0.0.1:port`` for an adapter's ``tcp://``, as ArduPilot SITL
        does."""
        log_subscribe(_to_python_logging)
        sdk = Mavsdk(Configuration.create_manual(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID, False))
        self._sdk = sdk
        url = f"{'udpout' if transport == 'udp' else 'tcpin'}://127.0.0.1:{port}"
        result = sdk.add_any_connection(url)
        if int(result) != 0:  # ConnectionResult.SUCCESS
            raise RuntimeError(f"MAVSDK could not open {url}: {result!r}")
        self._server = MavlinkDirectServer(sdk.server_component_by_id(VEHICLE_COMPONENT_ID))
        self._server.subscribe_message("", self._on_message)
        self._sender = threading.Thread(target=self._send_loop, name="vehicle", daemon=True)
        self._sender.start()
        return self

    def stop(self) -> None:
        self._stopping.set()
        if self._sender is not None:
            self._sender.join(timeout=5)
        if self._sdk is not None:
            self._sdk.destroy()
            self._sdk = None

    def __enter__(self) -> MavsdkVehicle:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- what the vehicle does --------------------------------------------------------------------

    def set_armed(self, armed: bool) -> None:
        with self._condition:
            self._armed = armed

    def set_mode(self, mode: str) -> None:
        """A mode of the vehicle's autopilot (:data:`PX4_MODES`, :data:`ARDUCOPTER_MODES`)."""
        self._custom_mode(mode)
        with self._condition:
            self._mode = mode

    def stop_heartbeat(self) -> None:
        """Stop sending HEARTBEAT (telemetry goes on: the autopilot's heartbeat is lost)."""
        with self._condition:
            self._heartbeat_on = False

    def start_heartbeat(self) -> None:
        with self._condition:
            self._heartbeat_on = True

    def set_pose(self, north_m: float, east_m: float, down_m: float, yaw_deg: float) -> None:
        """Where the vehicle is (as if flown there by its pilot)."""
        with self._condition:
            self._pose = (north_m, east_m, down_m, math.radians(yaw_deg))

    def set_range(self, range_m: float | None) -> None:
        """Report a forward rangefinder reading (m) from now on; None: no rangefinder."""
        with self._condition:
            self._range_m = range_m

    def pose(self) -> tuple[float, float, float, float]:
        """(north_m, east_m, down_m, yaw_rad) now."""
        with self._condition:
            return self._pose

    # -- what the adapter sent --------------------------------------------------------------------

    def setpoints(self) -> list[Setpoint]:
        with self._condition:
            return list(self._setpoints)

    def messages(self, name: str) -> list[tuple[float, dict[str, Any]]]:
        """Every message called ``name`` (e.g. "HEARTBEAT") received from other systems or
        components: (time.monotonic(), its fields)."""
        with self._condition:
            return [(at_s, fields) for at_s, kind, fields in self._messages if kind == name]

    def wait_messages(
        self, name: str, count: int, timeout_s: float
    ) -> list[tuple[float, dict[str, Any]]]:
        """:meth:`messages` of ``name`` once there are ``count``; AssertionError after
        ``timeout_s``."""
        deadline_s = time.monotonic() + timeout_s
        with self._condition:
            while len(found := self.messages(name)) < count:
                remaining_s = deadline_s - time.monotonic()
                if remaining_s <= 0:
                    raise AssertionError(f"{len(found)} of {count} {name} within {timeout_s} s")
                self._condition.wait(min(remaining_s, 0.2))
            return found

    def message_names(self) -> set[str]:
        with self._condition:
            return {kind for _, kind, _ in self._messages}

    def wait_setpoints(
        self, ok: Callable[[list[Setpoint]], bool], what: str, timeout_s: float
    ) -> list[Setpoint]:
        """The setpoints so far, once ``ok`` holds for them; AssertionError after
        ``timeout_s``."""
        deadline_s = time.monotonic() + timeout_s
        with self._condition:
            while not ok(self._setpoints):
                remaining_s = deadline_s - time.monotonic()
                if remaining_s <= 0:
                    last = self._setpoints[-1] if self._setpoints else None
                    raise AssertionError(
                        f"no {what} within {timeout_s} s ({len(self._setpoints)} setpoints, "
                        f"last {last})"
                    )
                self._condition.wait(min(remaining_s, 0.2))
            return list(self._setpoints)

    # -- MAVLink ----------------------------------------------------------------------------------

    def _on_message(self, message: MavlinkMessage, _user_data: Any) -> None:
        if (message.system_id, message.component_id) == (VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID):
            return
        fields = json.loads(message.fields_json)
        now_s = time.monotonic()
        with self._condition:
            self._messages.append((now_s, message.message_name, fields))
            if message.message_name == "SET_POSITION_TARGET_LOCAL_NED":
                self._setpoint(fields, now_s)
            self._condition.notify_all()

    def _setpoint(self, fields: dict[str, Any], now_s: float) -> None:
        setpoint = Setpoint(
            received_s=now_s,
            frame=int(fields["coordinate_frame"]),
            type_mask=int(fields["type_mask"]),
            north_m=float(fields["x"]),
            east_m=float(fields["y"]),
            down_m=float(fields["z"]),
            yaw_rad=float(fields["yaw"]),
            target_system=int(fields["target_system"]),
            target_component=int(fields["target_component"]),
            armed=self._armed,
            mode=self._mode,
        )
        self._setpoints.append(setpoint)
        in_control = self._armed and self._mode == CONTROL_MODE[self.autopilot]
        if self.follow and in_control and setpoint.frame == MAV_FRAME_LOCAL_NED:
            self._pose = setpoint.position

    def _custom_mode(self, mode: str) -> int:
        if self.autopilot == "px4":
            main_mode, sub_mode = PX4_MODES[mode]
            return main_mode << 16 | sub_mode << 24
        return ARDUCOPTER_MODES[mode]

    def _send(self, name: str, **fields: Any) -> None:
        assert self._server is not None
        self._server.send_message(
            MavlinkMessage(name, VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID, 0, 0, json.dumps(fields))
        )

    def _send_loop(self) -> None:
        next_heartbeat_s = next_telemetry_s = time.monotonic()
        while not self._stopping.is_set():
            now_s = time.monotonic()
            if now_s >= next_heartbeat_s:
                self._send_heartbeat()
                next_heartbeat_s = now_s + self._heartbeat_period_s
            if now_s >= next_telemetry_s:
                self._send_telemetry(now_s)
                next_telemetry_s = now_s + self._telemetry_period_s
            self._stopping.wait(max(0.0, min(next_heartbeat_s, next_telemetry_s) - now_s))

    def _send_heartbeat(self) -> None:
        with self._condition:
            if not self._heartbeat_on:
                return
            base_mode = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if self._armed:
                base_mode |= MAV_MODE_FLAG_SAFETY_ARMED
            custom_mode = self._custom_mode(self._mode)
        self._send(
            "HEARTBEAT", type=MAV_TYPE_QUADROTOR, autopilot=MAV_AUTOPILOT[self.autopilot],
            base_mode=base_mode, custom_mode=custom_mode, system_status=MAV_STATE_ACTIVE,
            mavlink_version=3,
        )  # fmt: skip

    def _send_telemetry(self, now_s: float) -> None:
        with self._condition:
            north_m, east_m, down_m, yaw_rad = self._pose
            range_m = self._range_m
            volts, percent = self._battery
        boot_ms = int((now_s - self._started_s) * 1000)
        self._send(
            "LOCAL_POSITION_NED", time_boot_ms=boot_ms, x=north_m, y=east_m, z=down_m,
            vx=0.0, vy=0.0, vz=0.0,
        )  # fmt: skip
        self._send(
            "ATTITUDE", time_boot_ms=boot_ms, roll=0.0, pitch=0.0, yaw=yaw_rad, rollspeed=0.0,
            pitchspeed=0.0, yawspeed=0.0,
        )  # fmt: skip
        self._send(
            "SYS_STATUS", voltage_battery=round(volts * 1000), current_battery=-1,
            battery_remaining=percent,
        )  # fmt: skip
        if range_m is not None:
            self._send(
                "DISTANCE_SENSOR", time_boot_ms=boot_ms, min_distance=20, max_distance=4000,
                current_distance=round(range_m * 100), type=0, id=0, orientation=0,
                covariance=255,
            )  # fmt: skip


def _to_python_logging(level: Any, message: str, file: str | None, line: int) -> bool:
    """MAVSDK's log lines to this module's logger at debug level (not on stdout)."""
    log.debug("mavsdk %s: %s", getattr(level, "name", level), message)
    return True
