"""``activeface ros2 --drone ID``: a ROS 2 system, reached as CDR over Zenoh, on the contract.

ROS 2 topics are Zenoh keys as zenoh-bridge-ros2dds (1.x) routes them (docs/ros2.md): the topic
name without its leading slash, after the bridge's namespace; the payload is the message's CDR
with its 4-byte encapsulation header (:mod:`activeface.robots.ros2_cdr`).

- In: the camera topic (``sensor_msgs/msg/Image``, or ``CompressedImage`` holding a JPEG). Each
  image is fitted to the policy camera as ``activeface camera`` fits its frames (centre crop,
  area resize) and converted to RGB8 (:func:`activeface.robots.ros2_cdr.policy_frame`), then
  published on ``activeface/<drone>/camera/rgb`` with a frame info whose ``stamp_ns`` is the
  ROS header's. ``camera/hires`` answers with the last published frame's full image (JPEG or
  rgb8; :class:`activeface.robots.frames.HiresQueryable`). A Zenoh callback only checks an
  image's size and keeps its bytes; a worker thread decodes the newest one (an image replaced
  while waiting is counted, never decoded).
- Out: each ``cmd`` becomes one *step* (:class:`StepPlanner`): a ``geometry_msgs/msg/Twist`` on
  the command topic, repeated at ``cmd_rate_hz`` for ``step_s``, then a zero Twist
  (:class:`Pilot`). Images are held back while a step runs and for ``settle_s`` after it, and
  a command is only taken for a frame published since the last step, so the policy always
  decides on a frame taken at rest after its last step, as in the simulator; any other command
  (for a frame from before the last step, or one never published) is ``stale``. While no
  command arrives for ``cmd_timeout_s``, a zero Twist goes out every ``cmd_timeout_s``
  (safety), and one more when the process stops.
- Optionally ``recognition`` events are republished as ``std_msgs/msg/String`` JSON.

Malformed input (CDR, encodings, sizes, commands, events) is counted and dropped.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from activeface import protocol
from activeface.actions import Action
from activeface.errors import CommandError
from activeface.metrics import LATENCY_BUCKETS_S, process_registry, serve_metrics
from activeface.protocol import Command, MessageError, RecognitionEvent
from activeface.robots import ros2_cdr
from activeface.robots.frames import HiresFrame, HiresQueryable
from activeface.robots.settings import Ros2Settings

if TYPE_CHECKING:
    import zenoh
    from prometheus_client import CollectorRegistry

log = logging.getLogger(__name__)


def ros_key(topic: str, namespace: str = "/") -> str:
    """The Zenoh key zenoh-bridge-ros2dds routes the ROS 2 ``topic`` on: the topic without its
    leading slash, after the bridge's ``namespace`` (also without): ``/cmd_vel`` is
    ``cmd_vel``, or ``bot1/cmd_vel`` with namespace ``/bot1``."""
    return topic[1:] if namespace == "/" else f"{namespace[1:]}/{topic[1:]}"


# -- actions to motion ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Velocity:
    """A body-frame Twist (REP 103): ``forward_mps`` is linear.x, ``left_mps`` linear.y and
    ``yaw_radps`` angular.z (counter-clockwise seen from above); the rest is zero."""

    forward_mps: float = 0.0
    left_mps: float = 0.0
    yaw_radps: float = 0.0


STOP = Velocity()


@dataclass(frozen=True)
class Step:
    """``velocity`` held for ``duration_s`` (0: a stay, one zero Twist)."""

    velocity: Velocity
    duration_s: float


STAY = Step(STOP, 0.0)


class StepPlanner:
    """Each action as a step, with the range to the person estimated by dead reckoning.

    The camera looks along the body's +x at the person, ``range_m`` ahead. Forward and backward
    move ``step_m`` along x at ``step_m / step_s``. Left and right move the body along the
    circle of radius ``range_m`` around the person by ``arc_step_deg``, to its own left or right,
    turning to keep the camera on the person: a constant body-frame lateral speed
    ``range_m * w`` with a yaw rate ``w = arc_step / step_s`` the other way (a body with lateral
    speed v and yaw rate -v/r turns about the point r ahead of it). A forward step that would
    bring the estimate below ``min_range_m``, or a backward one beyond ``max_range_m``, is
    refused (:meth:`plan` gives None)."""

    def __init__(
        self,
        step_m: float,
        arc_step_deg: float,
        step_s: float,
        start_range_m: float,
        min_range_m: float,
        max_range_m: float,
    ) -> None:
        self.step_m = step_m
        self.arc_step_rad = math.radians(arc_step_deg)
        self.step_s = step_s
        self.range_m = start_range_m
        self.min_range_m = min_range_m
        self.max_range_m = max_range_m

    def _range_after(self, action: Action) -> float:
        if action is Action.FORWARD:
            return self.range_m - self.step_m
        if action is Action.BACKWARD:
            return self.range_m + self.step_m
        return self.range_m

    def plan(self, action: Action) -> Step | None:
        """The step of ``action`` from the current range; None when the range limits refuse it.
        Changes nothing (:meth:`commit` does, once the step runs)."""
        if action is Action.STAY:
            return STAY
        # The tolerance keeps a range made of 0.1 m steps from failing its limit by 1e-16 m.
        if not self.min_range_m - 1e-9 <= self._range_after(action) <= self.max_range_m + 1e-9:
            return None
        if action in (Action.FORWARD, Action.BACKWARD):
            speed_mps = self.step_m / self.step_s
            return Step(
                Velocity(speed_mps if action is Action.FORWARD else -speed_mps), self.step_s
            )
        yaw_radps = self.arc_step_rad / self.step_s
        left = 1.0 if action is Action.LEFT else -1.0
        return Step(
            Velocity(left_mps=left * self.range_m * yaw_radps, yaw_radps=-left * yaw_radps),
            self.step_s,
        )

    def commit(self, action: Action) -> None:
        """Update the range estimate for a step of ``action`` that was started."""
        self.range_m = self._range_after(action)


class Pilot:
    """Sends the Twists: a step's velocity at once and then every ``1 / rate_hz`` s until its
    ``duration_s`` is over, then one zero Twist; while no step starts for ``timeout_s``, a zero
    Twist every ``timeout_s``. ``publish(velocity, reason)`` is called under the pilot's lock,
    so Twists go out in order; reason: step, stay, end, timeout or exit.

    :meth:`run` (its own thread) serves until :meth:`stop`."""

    def __init__(
        self,
        publish: Callable[[Velocity, str], None],
        rate_hz: float,
        timeout_s: float,
        settle_s: float,
    ) -> None:
        self._publish = publish
        self._period_s = 1.0 / rate_hz
        self._timeout_s = timeout_s
        self._settle_s = settle_s
        self._condition = threading.Condition()
        self._step: Step | None = None  # the step running
        self._step_end = -math.inf  # monotonic s; the last step's end
        self._next_repeat = math.inf
        self._next_timeout = time.monotonic() + timeout_s
        self._stopping = False

    def settled(self) -> bool:
        """No step runs, and the last one ended ``settle_s`` ago or more."""
        with self._condition:
            return self._step is None and time.monotonic() >= self._step_end + self._settle_s

    def start(self, step: Step, reason: str = "step") -> None:
        """Start ``step``: its first Twist goes out now. Only called once :meth:`settled` (the
        bridge takes a command only for a frame published since then), so no step is running."""
        with self._condition:
            now = time.monotonic()
            self._publish(step.velocity, reason)
            if step.duration_s > 0:
                self._step = step
                self._step_end = now + step.duration_s
                self._next_repeat = now + self._period_s
            self._next_timeout = now + self._timeout_s
            self._condition.notify()

    def _tick(self, now: float) -> float:
        """Publish what is due at ``now``; the time of the next thing due."""
        if self._step is not None and now >= self._step_end:
            self._step = None
            self._next_repeat = math.inf
            self._publish(STOP, "end")
        elif self._step is not None and now >= self._next_repeat:
            self._publish(self._step.velocity, "step")
            self._next_repeat = max(self._next_repeat + self._period_s, now)
        if self._step is None and now >= self._next_timeout:
            self._publish(STOP, "timeout")
            self._next_timeout = now + self._timeout_s
        step_end = self._step_end if self._step is not None else math.inf
        return min(step_end, self._next_repeat, self._next_timeout)

    def run(self) -> None:
        with self._condition:
            while not self._stopping:
                now = time.monotonic()
                self._condition.wait(max(0.0, self._tick(now) - now))

    def stop(self) -> None:
        """End :meth:`run` and send one zero Twist (whatever ran is stopped)."""
        with self._condition:
            self._stopping = True
            self._step = None
            self._publish(STOP, "exit")
            self._condition.notify()


# -- the bridge ----------------------------------------------------------------------------------


class Tally:
    """Counts by outcome: kept for the exit summary and exported as one Prometheus counter
    ``<name>_total{<label>}``."""

    def __init__(
        self, name: str, documentation: str, label: str, registry: CollectorRegistry
    ) -> None:
        from prometheus_client import Counter

        self._counter = Counter(name, documentation, [label], registry=registry)
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}

    def add(self, outcome: str) -> None:
        with self._lock:
            self.counts[outcome] = self.counts.get(outcome, 0) + 1
        self._counter.labels(outcome).inc()

    def get(self, outcome: str) -> int:
        with self._lock:
            return self.counts.get(outcome, 0)


class _Mailbox:
    """The newest ROS image payload waiting for the worker; ``put`` says whether it replaced
    one (which is then never decoded)."""

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self._item: tuple[bytes, float] | None = None  # payload, arrival (perf_counter s)

    def put(self, payload: bytes, arrived_s: float) -> bool:
        with self._condition:
            replaced = self._item is not None
            self._item = (payload, arrived_s)
            self._condition.notify()
            return replaced

    def take(self, timeout_s: float) -> tuple[bytes, float] | None:
        with self._condition:
            if self._item is None:
                self._condition.wait(timeout_s)
            item, self._item = self._item, None
            return item

    def wake(self) -> None:
        with self._condition:
            self._condition.notify_all()


class Ros2Bridge:
    """One drone's bridge; :meth:`run` serves on a session until :meth:`stop`."""

    def __init__(self, settings: Ros2Settings, registry: CollectorRegistry) -> None:
        from prometheus_client import Histogram

        self.settings = settings
        self.run_id = time.time_ns()
        self.images = Tally(
            "activeface_ros2_images",
            "ROS images: received, published, replaced (a newer one came first), held (the "
            "robot was moving) or malformed",
            "outcome",
            registry,
        )
        self.commands = Tally(
            "activeface_ros2_commands",
            "activeface commands: applied, limited (range limits: a stay), stale, malformed",
            "outcome",
            registry,
        )
        self.twists = Tally("activeface_ros2_twists", "Twists sent, by reason", "reason", registry)
        self.hires = Tally("activeface_ros2_hires", "camera/hires queries", "outcome", registry)
        self.recognitions = Tally(
            "activeface_ros2_recognitions", "Recognition events", "outcome", registry
        )
        self.image_seconds = Histogram(
            "activeface_ros2_image_seconds",
            "A ROS image's decode, crop, resize and camera/rgb publication",
            buckets=LATENCY_BUCKETS_S,
            registry=registry,
        )
        self.planner = StepPlanner(
            settings.step_m, settings.arc_step_deg, settings.step_s,
            settings.start_range_m, settings.min_range_m, settings.max_range_m,
        )  # fmt: skip
        self.pilot = Pilot(
            self._send_twist, settings.cmd_rate_hz, settings.cmd_timeout_s, settings.settle_s
        )
        self._decode = (
            ros2_cdr.decode_image
            if settings.image_format == "raw"
            else ros2_cdr.decode_compressed_image
        )
        self._max_payload_bytes = ros2_cdr.max_payload_bytes(settings.max_image_pixels)
        self._mailbox = _Mailbox()
        self._lock = threading.Lock()  # frame ids, the rest frame, the last frame; before pilot's
        self._next_frame_id = 0
        self._rest_frame_id: int | None = None  # first frame published since the last step
        self._last: HiresFrame | None = None  # the last published frame, at full size
        self._twist_out: zenoh.Publisher | None = None
        self._events_out: zenoh.Publisher | None = None
        self._stopping = threading.Event()

    def stop(self) -> None:
        self._stopping.set()
        self._mailbox.wake()

    # -- images in, camera/rgb and camera/hires out

    def _on_image(self, sample: zenoh.Sample) -> None:
        self.images.add("received")
        if len(sample.payload) > self._max_payload_bytes:  # before it is copied out of zenoh
            self._drop_image(MessageError(f"{len(sample.payload)} bytes is over the limit"))
            return
        if not self.pilot.settled():
            self.images.add("held")
            return
        if self._mailbox.put(sample.payload.to_bytes(), time.perf_counter()):
            self.images.add("replaced")

    def _drop_image(self, error: MessageError) -> None:
        self.images.add("malformed")
        log.warning("dropped a malformed ROS image (%d so far): %s",
                    self.images.get("malformed"), error)  # fmt: skip

    def _forward_images(self, rgb_out: zenoh.Publisher) -> None:
        """The worker: decode the newest image, publish it on camera/rgb (until stopped)."""
        settings = self.settings
        width_px, height_px = settings.policy_width_px, settings.policy_height_px
        while not self._stopping.is_set():
            item = self._mailbox.take(timeout_s=0.5)
            if item is None:
                continue
            payload, arrived_s = item
            try:
                image = self._decode(payload, settings.max_image_pixels)
                policy = ros2_cdr.policy_frame(image, width_px, height_px)
            except MessageError as error:
                self._drop_image(error)
                continue
            with self._lock:
                if not self.pilot.settled():  # a step started while this one was decoded
                    self.images.add("held")
                    continue
                frame_id = self._next_frame_id
                self._next_frame_id += 1
                if self._rest_frame_id is None:
                    self._rest_frame_id = frame_id
                self._last = HiresFrame(frame_id, image.stamp_ns, image.rgb)
            payload, info = protocol.encode_frame(policy, frame_id, image.stamp_ns, self.run_id)
            rgb_out.put(payload, attachment=info)
            self.images.add("published")
            self.image_seconds.observe(time.perf_counter() - arrived_s)

    def _hires_frame(self) -> HiresFrame | None:
        with self._lock:
            return self._last

    # -- commands in, Twists out

    def _send_twist(self, velocity: Velocity, reason: str) -> None:
        if self._twist_out is not None:
            self._twist_out.put(
                ros2_cdr.encode_twist(velocity.forward_mps, velocity.left_mps, velocity.yaw_radps)
            )
            self.twists.add(reason)

    def _command(self, payload: protocol.Payload) -> tuple[Command, Action] | None:
        try:
            command = protocol.decode_payload(Command, payload)
            return command, Action(command.action)
        except (MessageError, ValueError) as error:  # ValueError: an action outside the list
            self.commands.add("malformed")
            log.warning("dropped a malformed command: %s", error)
            return None

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        decoded = self._command(sample.payload)
        if decoded is None:
            return
        command, action = decoded
        with self._lock:
            rest, last = self._rest_frame_id, self._next_frame_id - 1
            if rest is None or not rest <= command.frame_id <= last:
                # From before the last step (during a step every command is), or never published.
                self.commands.add("stale")
                return
            step = self.planner.plan(action)
            if step is None:
                self.pilot.start(STAY, "stay")
                self.commands.add("limited")
                return
            self.pilot.start(step, "stay" if step is STAY else "step")
            self.planner.commit(action)
            if step.duration_s > 0:
                self._rest_frame_id = None  # the next frame published starts the next rest
        self.commands.add("applied")

    # -- recognition events out

    def _on_recognition(self, sample: zenoh.Sample) -> None:
        try:
            event = protocol.decode_payload(RecognitionEvent, sample.payload)
        except MessageError as error:
            self.recognitions.add("malformed")
            log.warning("dropped a malformed recognition event: %s", error)
            return
        if self._events_out is not None:
            self._events_out.put(ros2_cdr.encode_string(event.model_dump_json()))
            self.recognitions.add("republished")

    # -- serving

    def run(self, session: zenoh.Session) -> None:
        """Declare everything on ``session``, serve until :meth:`stop`, undeclare."""
        import zenoh

        settings, drone = self.settings, self.settings.drone
        self._twist_out = session.declare_publisher(
            ros_key(settings.cmd_topic, settings.ros_namespace),
            # A zero Twist must never be dropped on a congested link, nor wait for a batch.
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )
        declared: list[Any] = [
            session.declare_subscriber(
                ros_key(settings.image_topic, settings.ros_namespace), self._on_image
            ),
            session.declare_subscriber(protocol.key(drone, protocol.CMD), self._on_cmd),
        ]
        if settings.recognition_topic:
            self._events_out = session.declare_publisher(
                ros_key(settings.recognition_topic, settings.ros_namespace)
            )
            declared.append(
                session.declare_subscriber(
                    protocol.key(drone, protocol.RECOGNITION), self._on_recognition
                )
            )
        rgb_out = session.declare_publisher(protocol.key(drone, protocol.CAMERA_RGB))
        threads = [
            threading.Thread(target=self._forward_images, args=(rgb_out,), name="ros2-images"),
            threading.Thread(target=self.pilot.run, name="ros2-pilot"),
        ]
        for thread in threads:
            thread.start()
        hires = HiresQueryable(
            session, drone, self._hires_frame, settings.hires_encoding, settings.jpeg_quality,
            self.run_id, self.hires.add,
        )  # fmt: skip
        with hires:
            log.info(
                "ros2 bridge for drone %s up: %s -> camera/rgb, cmd -> %s",
                drone, ros_key(settings.image_topic, settings.ros_namespace),
                ros_key(settings.cmd_topic, settings.ros_namespace),
            )  # fmt: skip
            self._stopping.wait()
        self.pilot.stop()
        for thread in threads:
            thread.join()
        del declared

    def summary(self) -> dict[str, Any]:
        """What the bridge did: counts by outcome and the final range estimate."""
        return {
            "drone": self.settings.drone,
            "images": dict(self.images.counts),
            "commands": dict(self.commands.counts),
            "twists": dict(self.twists.counts),
            "hires": dict(self.hires.counts),
            "recognitions": dict(self.recognitions.counts),
            "range_m": round(self.planner.range_m, 6),
        }


def serve(settings: Ros2Settings) -> dict[str, Any]:
    """Run the bridge until SIGINT/SIGTERM; its :meth:`Ros2Bridge.summary`. A bad drone id, a
    metrics port that cannot be bound or a Zenoh session that cannot open is a CommandError."""
    import signal

    import zenoh

    from activeface.zenoh_session import open_session

    try:
        protocol.key(settings.drone, protocol.CMD)
    except ValueError as error:
        raise CommandError(str(error)) from None
    registry = process_registry("ros2")
    bridge = Ros2Bridge(settings, registry)
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: bridge.stop())
    if settings.metrics_port:
        serve_metrics(settings.metrics_port, registry)
    try:
        session = open_session(settings)
    except zenoh.ZError as error:
        raise CommandError(f"cannot open the Zenoh session: {error}") from None
    with session:
        bridge.run(session)
    summary = bridge.summary()
    log.info("ros2 bridge for drone %s stopped: %s", settings.drone, summary)
    return summary
