"""What ``activeface mavlink`` knows of the flight controller, from the MAVLink it receives.

The vehicle is the sender of the first *vehicle* heartbeat (pymavlink's
``probably_vehicle_heartbeat``: not a GCS, gimbal, ADS-B receiver or onboard controller, and an
autopilot other than ``MAV_AUTOPILOT_INVALID``); from then on only that system and component are
listened to. Its mode and arming come from each of its HEARTBEATs:

- armed: ``base_mode & MAV_MODE_FLAG_SAFETY_ARMED``;
- mode: pymavlink's ``mode_string_v10``: for ``MAV_AUTOPILOT_PX4`` the main/sub mode in bytes
  2/3 of ``custom_mode`` (OFFBOARD: main mode 6); for ``MAV_AUTOPILOT_ARDUPILOTMEGA`` the mode
  number in ``custom_mode``, named by the vehicle type (Copter: GUIDED is 4), when
  ``base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``;
- in control (moves allowed): armed and in OFFBOARD (PX4) or GUIDED (ArduPilot); any other
  autopilot never is.

Telemetry: ``LOCAL_POSITION_NED`` (position), ``ATTITUDE`` (roll, pitch, yaw), ``SYS_STATUS``
(battery voltage and charge) and a forward-facing ``DISTANCE_SENSOR`` (orientation
``MAV_SENSOR_ROTATION_NONE``, a reading within the sensor's own min/max: the range to the
person).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

from pymavlink import mavutil

from activeface.robots.mavlink_geometry import NedPose

mavlink = mavutil.mavlink

AutopilotKind = Literal["px4", "ardupilot", "other"]

#: The mode in which each autopilot follows external position setpoints.
CONTROL_MODE: dict[AutopilotKind, str] = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}

_AUTOPILOTS: dict[int, AutopilotKind] = {
    mavlink.MAV_AUTOPILOT_PX4: "px4",
    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot",
}


def autopilot_kind(autopilot: int) -> AutopilotKind:
    """``HEARTBEAT.autopilot`` (a ``MAV_AUTOPILOT``) as px4, ardupilot or other."""
    return _AUTOPILOTS.get(autopilot, "other")


def heartbeat_mode(heartbeat: Any) -> str:
    """The flight mode's name in a HEARTBEAT (e.g. OFFBOARD, POSCTL, GUIDED, LOITER); for an
    autopilot other than PX4 and ArduPilot, ``Mode(<custom_mode>)`` (pymavlink would name it
    with ArduPilot's numbers)."""
    if autopilot_kind(heartbeat.autopilot) == "other":
        return f"Mode({heartbeat.custom_mode})"
    return str(mavutil.mode_string_v10(heartbeat))


def heartbeat_armed(heartbeat: Any) -> bool:
    return bool(heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def rangefinder_m(message: Any) -> float | None:
    """A forward-facing DISTANCE_SENSOR's reading in metres; None for another orientation or a
    reading outside the sensor's own range (no return)."""
    if message.orientation != mavlink.MAV_SENSOR_ROTATION_NONE:
        return None
    if not message.min_distance <= message.current_distance <= message.max_distance:
        return None
    return float(message.current_distance) / 100.0  # cm on the wire


class Vehicle:
    """The flight controller's latest state; fed every received message by :meth:`handle`.

    ``is_vehicle``: whether a HEARTBEAT is a vehicle's (the link's pymavlink
    ``probably_vehicle_heartbeat``). Times are ``time.monotonic()`` seconds, given by the
    caller."""

    def __init__(self, heartbeat_timeout_s: float, is_vehicle: Callable[[Any], bool]) -> None:
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self._is_vehicle = is_vehicle
        self.system_id: int | None = None
        self.component_id: int | None = None
        self.autopilot: AutopilotKind = "other"
        self.mode = ""
        self.armed = False
        self.heartbeats = 0
        self.last_heartbeat_s: float | None = None
        self.position_ned_m: tuple[float, float, float] | None = None
        self.attitude_rad: tuple[float, float, float] | None = None  # roll, pitch, yaw
        self.battery_v: float | None = None
        self.battery_pct: float | None = None
        self.range_reading_m: float | None = None
        self.range_reading_s: float | None = None

    def handle(self, message: Any, now_s: float) -> None:
        """Take in one received message (others than the vehicle's are ignored)."""
        kind = message.get_type()
        if kind == "HEARTBEAT":
            self._heartbeat(message, now_s)
            return
        if (message.get_srcSystem(), message.get_srcComponent()) != (
            self.system_id,
            self.component_id,
        ):
            return
        if kind == "LOCAL_POSITION_NED":
            self.position_ned_m = (float(message.x), float(message.y), float(message.z))
        elif kind == "ATTITUDE":
            self.attitude_rad = (float(message.roll), float(message.pitch), float(message.yaw))
        elif kind == "SYS_STATUS":
            # UINT16_MAX mV and -1 % mean unknown on the wire.
            volts = message.voltage_battery
            self.battery_v = None if volts == 65535 else volts / 1000.0
            self.battery_pct = None if message.battery_remaining < 0 else message.battery_remaining
        elif kind == "DISTANCE_SENSOR":
            reading_m = rangefinder_m(message)
            if reading_m is not None:
                self.range_reading_m, self.range_reading_s = reading_m, now_s

    def _heartbeat(self, message: Any, now_s: float) -> None:
        source = (message.get_srcSystem(), message.get_srcComponent())
        if self.system_id is None:
            if not self._is_vehicle(message):
                return
            self.system_id, self.component_id = source
        if source != (self.system_id, self.component_id) or not self._is_vehicle(message):
            return  # another component of the vehicle's system (a camera, ourselves)
        self.heartbeats += 1
        self.last_heartbeat_s = now_s
        self.autopilot = autopilot_kind(message.autopilot)
        self.mode = heartbeat_mode(message)
        self.armed = heartbeat_armed(message)

    @property
    def found(self) -> bool:
        """Whether a vehicle heartbeat has arrived."""
        return self.system_id is not None

    def connected(self, now_s: float) -> bool:
        """A vehicle heartbeat within the heartbeat timeout."""
        last = self.last_heartbeat_s
        return last is not None and now_s - last < self.heartbeat_timeout_s

    @property
    def mode_allows_control(self) -> bool:
        return self.autopilot in CONTROL_MODE and self.mode == CONTROL_MODE[self.autopilot]

    def in_control(self, now_s: float) -> bool:
        """Connected, armed and in the autopilot's offboard mode: moves may be sent."""
        return self.connected(now_s) and self.armed and self.mode_allows_control

    def pose(self) -> NedPose | None:
        """The measured position and heading; None until both have arrived."""
        if self.position_ned_m is None or self.attitude_rad is None:
            return None
        return NedPose(*self.position_ned_m, yaw_rad=self.attitude_rad[2])

    def attitude_deg(self) -> tuple[float, float, float] | None:
        if self.attitude_rad is None:
            return None
        roll, pitch, yaw = (math.degrees(angle) for angle in self.attitude_rad)
        return roll, pitch, yaw
