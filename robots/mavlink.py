"""``activeface mavlink``: the edge's commands (Zenoh ``cmd``) as MAVLink position setpoints for
a PX4 or ArduPilot flight controller, and the vehicle's telemetry back on ``vehicle``.

One thread owns the link (pymavlink) and every piece of state. It reads the vehicle's
messages (:class:`~activeface.robots.mavlink_vehicle.Vehicle`) and, on its own clocks:

- every setpoint period (``1 / max_setpoint_hz``): applies the commands queued since (at most
  one move; a second is refused as ``rate``), works out why it holds, if it does, and sends
  the current setpoint: ``SET_POSITION_TARGET_LOCAL_NED`` in ``MAV_FRAME_LOCAL_NED``, position
  and yaw (an absolute target, so re-sending it is a hold);
- every second: our HEARTBEAT (``MAV_TYPE_ONBOARD_CONTROLLER``);
- ``telemetry_hz`` times a second: a :class:`~activeface.protocol.VehicleState` on ``vehicle``.

Until the vehicle is armed in OFFBOARD (PX4) or GUIDED (ArduPilot) the setpoint follows the
vehicle's own measured position and heading (PX4 switches to OFFBOARD only while setpoints
stream; neither autopilot acts on them in another mode), and every move is refused. From the
moment it is, moves change the setpoint (:mod:`activeface.robots.mavlink_geometry`) from where
the vehicle was; it never arms the vehicle or changes its mode. The Zenoh callback only decodes
and queues commands.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Literal

from pymavlink import mavutil

from activeface import protocol
from activeface.actions import Action
from activeface.errors import ActivefaceError, CommandError
from activeface.metrics import LATENCY_BUCKETS_S, process_registry, serve_metrics
from activeface.protocol import Command, MessageError, VehicleState
from activeface.robots.mavlink_geometry import NedPose, move
from activeface.robots.mavlink_vehicle import Vehicle
from activeface.robots.settings import MavlinkSettings

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)
mavlink = mavutil.mavlink

#: Position and yaw taken; velocity, acceleration and yaw rate ignored (POSITION_TARGET_TYPEMASK).
POSITION_YAW_TYPE_MASK = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
HEARTBEAT_PERIOD_S = 1.0
#: Telemetry asked of the vehicle when it is found (MAV_CMD_SET_MESSAGE_INTERVAL): id -> us.
STREAM_INTERVALS_US = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 100_000,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 100_000,
    mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR: 100_000,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1_000_000,
}
#: A rangefinder reading older than this when the adapter takes control is not used.
RANGEFINDER_FRESH_S = 1.0
#: Commands waiting for the next setpoint period; more are refused as ``rate``.
MAX_QUEUED_COMMANDS = 64
#: Messages read in a row before the clocks are looked at again (a flooding link cannot
#: starve the setpoints).
MAX_MESSAGES_PER_READ = 256
#: A refusal for the same reason is logged at most this often (the edge commands at its
#: camera's frame rate).
REFUSAL_LOG_PERIOD_S = 5.0
DEFAULT_BAUD = 57_600

Refusal = Literal["no_heartbeat", "disarmed", "mode", "no_position", "rate", "range", "altitude"]
Hold = Literal["not_in_control", "heartbeat_lost", "cmd_timeout"]


class LinkClosed(ActivefaceError):
    """The vehicle closed (or reset) the TCP link."""


class _TcpLink(mavutil.mavtcp):  # type: ignore[misc]  # pymavlink is untyped
    """pymavlink's TCP link, ending on a closed connection: pymavlink's own reconnection would
    spin on the dead socket (its fd is polled again at once) and print to stdout."""

    def handle_eof(self) -> None:
        host, port = self.destination_addr
        raise LinkClosed(f"the vehicle closed the TCP link to {host}:{port}")

    def handle_disconnect(self) -> None:
        host, port = self.destination_addr
        raise LinkClosed(f"the vehicle reset the TCP link to {host}:{port}")


def link_device(url: str) -> tuple[str, int]:
    """pymavlink's device string and the baud rate for a ``--connect`` URL (its syntax checked
    by :data:`~activeface.robots.settings.MAVLINK_URL_PATTERN`)."""
    scheme, _, rest = url.partition("://")
    if scheme == "serial":
        device, colon, baud = rest.rpartition(":")
        return (device, int(baud)) if colon else (rest, DEFAULT_BAUD)
    host, _, port = rest.rpartition(":")
    if not 0 < int(port) < 65536:
        raise CommandError(f"bad port in --connect {url}: {port}")
    return f"{scheme}:{host}:{port}", DEFAULT_BAUD


def open_link(settings: MavlinkSettings) -> Any:
    """The pymavlink connection of ``--connect``; CommandError when it cannot be opened (a
    refused TCP connection, a missing serial device, a UDP address that cannot be bound)."""
    device, baud = link_device(settings.connect)
    ids = {"source_system": settings.system_id, "source_component": settings.component_id}
    try:
        if device.startswith("tcp:"):
            # One attempt: the exit status tells a supervisor to start it again.
            return _TcpLink(device.removeprefix("tcp:"), retries=0, **ids)
        return mavutil.mavlink_connection(device, baud=baud, **ids)
    except ImportError as error:  # pymavlink's serial links import pyserial
        raise CommandError(f"--connect {settings.connect} needs pyserial: {error}") from None
    except (OSError, ValueError) as error:
        raise CommandError(f"cannot open --connect {settings.connect}: {error}") from None


@dataclass
class Counts:
    """What the adapter did (the stop summary and the ``vehicle`` counters)."""

    commands: int = 0
    """Valid commands taken, stays included."""
    moves_applied: int = 0
    stays: int = 0
    malformed: int = 0
    setpoints: int = 0
    vehicle_heartbeats: int = 0
    refused: dict[str, int] = field(default_factory=dict)
    """Moves refused, by reason (:data:`Refusal`)."""
    holds: dict[str, int] = field(default_factory=dict)
    """Holds entered, by reason (:data:`Hold`)."""


class _Metrics:
    """The Prometheus series of one adapter process (its own registry)."""

    def __init__(self) -> None:
        from prometheus_client import Counter, Histogram

        self.registry = process_registry("mavlink")
        self.commands = Counter(
            "activeface_mavlink_commands", "Commands by outcome: applied, stay, refused, "
            "malformed", ["outcome"], registry=self.registry,
        )  # fmt: skip
        self.refusals = Counter(
            "activeface_mavlink_refusals", "Moves refused, by reason", ["reason"],
            registry=self.registry,
        )  # fmt: skip
        self.holds = Counter(
            "activeface_mavlink_holds", "Holds entered, by reason", ["reason"],
            registry=self.registry,
        )  # fmt: skip
        self.setpoints = Counter(
            "activeface_mavlink_setpoints", "SET_POSITION_TARGET_LOCAL_NED sent",
            registry=self.registry,
        )  # fmt: skip
        self.heartbeats = Counter(
            "activeface_mavlink_vehicle_heartbeats", "Vehicle HEARTBEATs received",
            registry=self.registry,
        )  # fmt: skip
        self.cmd_to_setpoint = Histogram(
            "activeface_mavlink_cmd_to_setpoint_seconds",
            "A move's command received to its setpoint sent",
            buckets=LATENCY_BUCKETS_S, registry=self.registry,
        )  # fmt: skip


def _next_due(due_s: float, period_s: float, now_s: float) -> float:
    """The next tick of a clock: one period on, or one period from now after a late tick (no
    burst to catch up)."""
    due_s += period_s
    return due_s if due_s > now_s else now_s + period_s


class MavlinkAdapter:
    """One vehicle's adapter: :meth:`wait_for_vehicle`, then :meth:`run` until :meth:`stop`.

    ``link``: a pymavlink connection (:func:`open_link`)."""

    def __init__(self, settings: MavlinkSettings, link: Any) -> None:
        self.settings = settings
        self.link = link
        self.vehicle = Vehicle(settings.heartbeat_timeout_s, link.probably_vehicle_heartbeat)
        self.metrics = _Metrics()
        self.counts = Counts()
        self._queue: deque[tuple[Command, float]] = deque()  # (command, received monotonic)
        self._lock = threading.Lock()  # the queue and ``counts.malformed`` (Zenoh's thread)
        self._stopping = threading.Event()
        self._started_s = time.monotonic()
        self._target: NedPose | None = None
        self._range_m = settings.range_m
        self._range_source: Literal["configured", "sensor"] = "configured"
        self._reading_used_s: float | None = None
        self._controlling = False
        self._connected = False
        self._hold: Hold | None = None
        self._last_command_s = self._started_s
        self._next_heartbeat_s = self._started_s  # one clock from the start: a steady 1 Hz
        self._refusal_logged_s: dict[str, float] = {}

    def stop(self) -> None:
        self._stopping.set()

    # -- Zenoh's thread ---------------------------------------------------------------------------

    def on_cmd(self, sample: zenoh.Sample) -> None:
        """Decode and queue a ``cmd``; a malformed one (or an action outside the list) is
        counted and dropped."""
        try:
            command = protocol.decode_payload(Command, sample.payload)
            Action(command.action)
        except (MessageError, ValueError) as error:
            with self._lock:
                self.counts.malformed += 1
                malformed = self.counts.malformed
            self.metrics.commands.labels("malformed").inc()
            log.warning("dropped a malformed command (%d so far): %s", malformed, error)
            return
        with self._lock:
            if len(self._queue) < MAX_QUEUED_COMMANDS:
                self._queue.append((command, time.monotonic()))
                return
        self._refuse("rate", "the command queue is full")

    # -- the link's thread ------------------------------------------------------------------------

    def wait_for_vehicle(self) -> bool:
        """Read the link until a vehicle heartbeat arrives (False: stopped first), sending ours
        every second (a vehicle on udpout/tcp/serial may wait to hear from us);
        CommandError after ``connect_timeout_s``."""
        deadline_s = time.monotonic() + self.settings.connect_timeout_s
        while not self._stopping.is_set():
            now_s = time.monotonic()
            if self.vehicle.found:
                return True
            if now_s >= deadline_s:
                raise CommandError(
                    f"no vehicle heartbeat on {self.settings.connect} within "
                    f"{self.settings.connect_timeout_s:g} s"
                )
            self._heartbeat_tick(now_s)
            self._receive(min(self._next_heartbeat_s, deadline_s) - now_s)
        return False

    def run(self, session: zenoh.Session) -> None:
        """Serve until :meth:`stop`: the loop of the module docstring."""
        drone = self.settings.drone
        subscriber = session.declare_subscriber(protocol.key(drone, protocol.CMD), self.on_cmd)
        publisher = session.declare_publisher(protocol.key(drone, protocol.VEHICLE))
        setpoint_period_s = 1.0 / self.settings.max_setpoint_hz
        telemetry_period_s = 1.0 / self.settings.telemetry_hz
        now_s = time.monotonic()
        next_setpoint_s = next_telemetry_s = now_s
        while not self._stopping.is_set():
            self._receive(min(next_setpoint_s, self._next_heartbeat_s, next_telemetry_s) - now_s)
            now_s = time.monotonic()
            self._heartbeat_tick(now_s)
            if now_s >= next_setpoint_s:
                self._setpoint_tick(now_s)
                next_setpoint_s = _next_due(next_setpoint_s, setpoint_period_s, now_s)
            if now_s >= next_telemetry_s:
                publisher.put(self.state(now_s).to_json_bytes())
                next_telemetry_s = _next_due(next_telemetry_s, telemetry_period_s, now_s)
            now_s = time.monotonic()
        del subscriber, publisher  # undeclared with the session

    def _receive(self, wait_s: float) -> None:
        """Handle the messages that arrive within ``wait_s`` (at least the waiting ones)."""
        message = self.link.recv_match(blocking=wait_s > 0, timeout=max(wait_s, 0.0))
        for _ in range(MAX_MESSAGES_PER_READ):
            if message is None:
                return
            if message.get_type() != "BAD_DATA":  # noise or a message of another dialect
                heartbeats = self.vehicle.heartbeats
                self.vehicle.handle(message, time.monotonic())
                if self.vehicle.heartbeats > heartbeats:
                    self.counts.vehicle_heartbeats += 1
                    self.metrics.heartbeats.inc()
            message = self.link.recv_match(blocking=False)

    def _setpoint_tick(self, now_s: float) -> None:
        with self._lock:
            commands = list(self._queue)
            self._queue.clear()
        if commands:
            self._last_command_s = commands[-1][1]
        self._update(now_s)
        moved_at_s: float | None = None
        for command, received_s in commands:
            if self._apply(command, moved=moved_at_s is not None, now_s=now_s):
                moved_at_s = received_s
        if self._target is None:
            return
        self._send_setpoint(self._target)
        if moved_at_s is not None:
            self.metrics.cmd_to_setpoint.observe(time.monotonic() - moved_at_s)

    def _update(self, now_s: float) -> None:
        """The link, control and range state at ``now_s``, and why the setpoint is held."""
        vehicle = self.vehicle
        connected = vehicle.connected(now_s)
        if connected != self._connected:
            self._connected = connected
            if connected:
                log.info("vehicle %s.%s: %s, mode %s, %s", vehicle.system_id,
                         vehicle.component_id, vehicle.autopilot, vehicle.mode,
                         "armed" if vehicle.armed else "disarmed")  # fmt: skip
                self._request_streams()
        self._take_range_reading()
        hold: Hold | None = "heartbeat_lost"
        if connected:
            control = vehicle.in_control(now_s)
            if control != self._controlling:
                self._controlling = control
                self._control_changed(now_s)
            if not control or self._target is None:
                # Until in control, the setpoint is where the vehicle is: its start on control.
                self._target = vehicle.pose()
            if not control:
                hold = "not_in_control"
            elif now_s - self._last_command_s >= self.settings.cmd_timeout_s:
                hold = "cmd_timeout"
            else:
                hold = None
        if hold != self._hold:
            self._hold = hold
            if hold is not None:
                self.counts.holds[hold] = self.counts.holds.get(hold, 0) + 1
                self.metrics.holds.labels(hold).inc()
                log.info("holding: %s", hold.replace("_", " "))
            else:
                log.info("following commands")

    def _control_changed(self, now_s: float) -> None:
        vehicle = self.vehicle
        if not self._controlling:
            log.info("not in control: mode %s, %s", vehicle.mode,
                     "armed" if vehicle.armed else "disarmed")  # fmt: skip
            return
        reading_s = vehicle.range_reading_s
        if reading_s is None or now_s - reading_s >= RANGEFINDER_FRESH_S:
            self._range_m, self._range_source = self.settings.range_m, "configured"
        log.info("in control (%s %s): range %.2f m (%s)", vehicle.autopilot, vehicle.mode,
                 self._range_m, self._range_source)  # fmt: skip

    def _take_range_reading(self) -> None:
        reading_s = self.vehicle.range_reading_s
        if reading_s is not None and reading_s != self._reading_used_s:
            assert self.vehicle.range_reading_m is not None
            self._reading_used_s = reading_s
            self._range_m, self._range_source = self.vehicle.range_reading_m, "sensor"

    def _apply(self, command: Command, moved: bool, now_s: float) -> bool:
        """Take one command; True when it moved the setpoint."""
        action = Action(command.action)
        self.counts.commands += 1
        if action is Action.STAY:
            self.counts.stays += 1
            self.metrics.commands.labels("stay").inc()
            return False
        refusal = self._refusal(moved, now_s)
        if refusal is not None:
            self._refuse(refusal, f"{action.label}: {refusal.replace('_', ' ')}")
            return False
        assert self._target is not None
        target, range_m = move(
            self._target, action, self._range_m, self.settings.step_m, self.settings.arc_step_deg
        )
        fence = self._outside_fence(target, range_m)
        if fence is not None:
            self._refuse(fence, f"{action.label} to range {range_m:.2f} m, altitude "
                         f"{target.altitude_m:.2f} m: outside the geofence")  # fmt: skip
            return False
        self._target, self._range_m = target, range_m
        self.counts.moves_applied += 1
        self.metrics.commands.labels("applied").inc()
        return True

    def _refusal(self, moved: bool, now_s: float) -> Refusal | None:
        vehicle = self.vehicle
        if not vehicle.connected(now_s):
            return "no_heartbeat"
        if not vehicle.armed:
            return "disarmed"
        if not vehicle.mode_allows_control:
            return "mode"
        if self._target is None:
            return "no_position"
        return "rate" if moved else None

    def _outside_fence(self, target: NedPose, range_m: float) -> Refusal | None:
        settings = self.settings
        if not settings.min_range_m <= range_m <= settings.max_range_m:
            return "range"
        if not settings.min_altitude_m <= target.altitude_m <= settings.max_altitude_m:
            return "altitude"
        return None

    def _refuse(self, reason: Refusal, detail: str) -> None:
        now_s = time.monotonic()
        with self._lock:  # "rate" can come from Zenoh's thread
            count = self.counts.refused[reason] = self.counts.refused.get(reason, 0) + 1
            logged_s = self._refusal_logged_s.get(reason)
            quiet = logged_s is not None and now_s - logged_s < REFUSAL_LOG_PERIOD_S
            if not quiet:
                self._refusal_logged_s[reason] = now_s
        self.metrics.refusals.labels(reason).inc()
        self.metrics.commands.labels("refused").inc()
        if not quiet:
            log.warning("refused a move, %s (%d refused for %s)", detail, count, reason)

    # -- MAVLink out ------------------------------------------------------------------------------

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._started_s) * 1000) & 0xFFFFFFFF

    def _heartbeat_tick(self, now_s: float) -> None:
        if now_s >= self._next_heartbeat_s:
            self._send_heartbeat()
            self._next_heartbeat_s = _next_due(self._next_heartbeat_s, HEARTBEAT_PERIOD_S, now_s)

    def _send_heartbeat(self) -> None:
        self.link.mav.heartbeat_send(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink.MAV_STATE_ACTIVE,
        )  # fmt: skip

    def _send_setpoint(self, target: NedPose) -> None:
        self.link.mav.set_position_target_local_ned_send(
            self._boot_ms(), self.vehicle.system_id, self.vehicle.component_id,
            mavlink.MAV_FRAME_LOCAL_NED, POSITION_YAW_TYPE_MASK,
            target.north_m, target.east_m, target.down_m,
            0, 0, 0,  # velocity, ignored
            0, 0, 0,  # acceleration, ignored
            target.yaw_rad, 0,
        )  # fmt: skip
        self.counts.setpoints += 1
        self.metrics.setpoints.inc()

    def _request_streams(self) -> None:
        for message_id, interval_us in STREAM_INTERVALS_US.items():
            self.link.mav.command_long_send(
                self.vehicle.system_id, self.vehicle.component_id,
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, message_id, interval_us, 0, 0, 0, 0, 0,
            )  # fmt: skip

    # -- reports ----------------------------------------------------------------------------------

    def state(self, now_s: float) -> VehicleState:
        """The ``vehicle`` message at ``now_s``."""
        vehicle = self.vehicle
        position = vehicle.position_ned_m or (None, None, None)
        attitude = vehicle.attitude_deg() or (None, None, None)
        target = self._target
        with self._lock:
            malformed = self.counts.malformed
            refused = sum(self.counts.refused.values())
        return VehicleState(
            stamp_ns=time.time_ns(),
            connected=vehicle.connected(now_s),
            autopilot=vehicle.autopilot,
            mode=vehicle.mode,
            armed=vehicle.armed,
            in_control=vehicle.in_control(now_s),
            hold=self._hold,
            north_m=position[0], east_m=position[1], down_m=position[2],
            roll_deg=attitude[0], pitch_deg=attitude[1], yaw_deg=attitude[2],
            battery_v=vehicle.battery_v,
            battery_pct=vehicle.battery_pct,
            range_m=round(self._range_m, 4),
            range_source=self._range_source,
            target_north_m=None if target is None else target.north_m,
            target_east_m=None if target is None else target.east_m,
            target_down_m=None if target is None else target.down_m,
            target_yaw_deg=None if target is None else round(math.degrees(target.yaw_rad), 6),
            moves_applied=self.counts.moves_applied,
            moves_refused=refused,
            commands_malformed=malformed,
        )  # fmt: skip

    def summary(self) -> dict[str, Any]:
        with self._lock:
            summary = asdict(self.counts)
        summary["wall_s"] = round(time.monotonic() - self._started_s, 3)
        return summary


def serve(settings: MavlinkSettings) -> dict[str, Any]:
    """Run the adapter until SIGINT/SIGTERM; its :meth:`MavlinkAdapter.summary`."""
    import signal

    from activeface.zenoh_session import open_session

    link = open_link(settings)
    try:
        adapter = MavlinkAdapter(settings, link)
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: adapter.stop())
        if settings.metrics_port:
            serve_metrics(settings.metrics_port, adapter.metrics.registry)
        if adapter.wait_for_vehicle():
            with open_session(settings) as session:
                adapter.run(session)
    finally:
        link.close()
    return adapter.summary()
