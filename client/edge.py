"""``activeface edge``: Zenoh frames in, controller, commands out; recognition only on *stay*.

Loop (one thread; Zenoh callbacks only fill the frame slot):

1. take the latest frame (a frame arriving while the controller runs replaces the waiting one;
   replaced frames are counted as dropped; malformed ones are counted and dropped);
2. the controller picks an action; publish ``cmd`` with that frame's ``frame_id``;
3. on *stay*: fetch ``camera/hires`` (falling back to the frame itself), send it as a JPEG
   fitted to the limits the service advertises in ``/readyz`` to ``POST /v1/identify``
   through the typed client behind a circuit breaker, publish ``recognition``.
   While the service is down the edge keeps commanding (a *stay* is then a hover without
   recognition), reports the outage in the events and retries when the breaker half-opens.
   A service that refuses the key (401/403) is no outage: the edge says so once, stops
   uploading until the key file changes or a backoff expires (:mod:`.refusals`), and flies on;
4. with ``dashboard`` on, commands, recognitions and the latest frame go to the server's live
   dashboard from a background thread (:mod:`activeface.client.telemetry`);
5. a mission ends when the target identity is recognised at ``target_confidence``, after
   ``max_steps`` commands, or when no frame came for ``frame_timeout_s`` (given up); its JSON
   summary, with the reason it ended (``end_reason``), is logged and appended to
   ``summary_path``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from activeface import protocol
from activeface.actions import Action
from activeface.client.controllers import Box, Controller
from activeface.client.http import (
    RecognitionClient,
    ServiceError,
    ServiceUnavailable,
    UploadDoesNotFit,
    fitted_upload,
)
from activeface.client.refusals import KeyFileWatch, KeyRefusals, refuses_key
from activeface.client.settings import EdgeSettings
from activeface.client.telemetry import TelemetryPoster
from activeface.errors import CommandError
from activeface.machine import peak_rss_mb
from activeface.protocol import Command, FrameInfo, MessageError, RecognitionEvent
from activeface.server.schemas import UploadLimits

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

#: ``activeface edge``'s exit status when a mission gave up because no frame came for
#: ``frame_timeout_s`` (no drone, or no link to it); 0 when every mission ended otherwise.
NO_FRAMES_EXIT_CODE = 3

EndReason = Literal["target_recognized", "max_steps", "frame_timeout", "stopped"]
"""Why a mission ended: its target recognised, ``max_steps`` commands sent, no frame for
``frame_timeout_s`` (given up), or the edge stopped (SIGINT/SIGTERM)."""


class FrameSlot:
    """Latest-frame mailbox between the Zenoh callback and the edge loop.

    The callback only checks a frame (its info, and its size against ``max_pixels``, from the
    attachment and the JPEG header: :func:`activeface.protocol.check_frame`) and keeps its
    bytes; pixels are decoded in :meth:`take`, on the edge loop, so that a large frame never
    holds up Zenoh's delivery thread and a frame replaced while waiting is never decoded.

    A frame whose id was already taken in the drone's current run (``run_id``) is a repeat: a
    lockstep drone re-sends a frame nobody answered, or a link duplicated it. Repeats are
    counted and never reach the controller; ``on_repeat(frame_id)`` lets the edge answer one
    again with the command it already sent (a lost command must not stall a lockstep drone)."""

    def __init__(
        self,
        count: Callable[[str], None] = lambda outcome: None,
        on_repeat: Callable[[FrameInfo], None] = lambda info: None,
        max_pixels: int | None = None,
    ) -> None:
        self.max_pixels = max_pixels
        self._count = count  # outcome in {"received", "dropped", "malformed", "repeated"}
        self._on_repeat = on_repeat
        self._condition = threading.Condition()
        self._frame: tuple[bytes, FrameInfo, float] | None = None  # payload, info, arrival
        self._taken: tuple[int, int] | None = None  # (run_id, frame_id) last handed out
        self.received = 0
        self.dropped = 0
        self.malformed = 0
        self.repeated = 0

    def _is_repeat(self, info: FrameInfo) -> bool:
        if self._taken is None or info.run_id != self._taken[0]:
            return False
        if info.run_id == 0 and info.frame_id == 0:
            return False  # a drone without run ids restarted
        return info.frame_id <= self._taken[1]

    def reject(self, error: MessageError) -> None:
        """Count and log a frame found malformed before it reached :meth:`put_sample`."""
        with self._condition:
            self.malformed += 1
        self._count("malformed")
        log.warning("dropped a malformed frame (%d so far): %s", self.malformed, error)

    def put_sample(self, payload: bytes, attachment: bytes | None) -> None:
        arrived = time.perf_counter()
        try:
            info = protocol.check_frame(payload, attachment, self.max_pixels)
        except MessageError as error:
            self.reject(error)
            return
        with self._condition:
            repeat = self._is_repeat(info)
            if repeat:
                self.repeated += 1
        if repeat:
            self._count("repeated")
            self._on_repeat(info)
            return
        with self._condition:
            self.received += 1
            waiting = self._frame
            # A lockstep drone re-sends an unanswered frame: that copy is no loss, and the
            # waiting frame keeps its first arrival time.
            if waiting is None or waiting[1].frame_id != info.frame_id:
                if waiting is not None:
                    self.dropped += 1
                    self._count("dropped")
                self._frame = (payload, info, arrived)
                self._condition.notify()
        self._count("received")

    def wake(self) -> None:
        """Return a waiting :meth:`take` at once (used when stopping)."""
        with self._condition:
            self._condition.notify_all()

    def take(self, timeout_s: float) -> tuple[NDArray[np.uint8], FrameInfo, float] | None:
        """The waiting frame (image, info, arrival perf_counter), or None after ``timeout_s``
        (or when woken). A frame whose pixels do not decode is counted malformed and skipped."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._condition:
                if self._frame is None:
                    self._condition.wait(max(0.0, deadline - time.monotonic()))
                frame, self._frame = self._frame, None
                if frame is None:
                    return None
                payload, info, arrived = frame
                # Taken now, so that a copy arriving while it decodes is a repeat.
                taken_before, self._taken = self._taken, (info.run_id, info.frame_id)
            try:
                return protocol.decode_pixels(payload, info), info, arrived
            except MessageError as error:
                with self._condition:
                    if self._taken == (info.run_id, info.frame_id):
                        self._taken = taken_before
                self.reject(error)


class CircuitBreaker:
    """Closed -> open after ``failures`` in a row; one trial call after ``reset_s``."""

    def __init__(self, failures: int, reset_s: float) -> None:
        self.failures = failures
        self.reset_s = reset_s
        self._count = 0
        self._opened_at: float | None = None

    @property
    def open(self) -> bool:
        return self._opened_at is not None

    def allow(self) -> bool:
        if self._opened_at is None:
            return True
        return time.monotonic() - self._opened_at >= self.reset_s  # half-open: one trial

    def success(self) -> None:
        self._count = 0
        self._opened_at = None

    def failure(self) -> None:
        self._count += 1
        if self._count >= self.failures:
            self._opened_at = time.monotonic()


@dataclass
class MissionSummary:
    mission: int
    controller: str
    end_reason: EndReason = "stopped"
    steps: int = 0
    recognizer_calls: int = 0
    recognitions_skipped: int = 0
    """*Stay*s flown as hovers without asking: the service down (breaker open) or the key
    refused (waiting for a new key or the backoff)."""
    best_confidence: float = 0.0
    identity: str | None = None
    success: bool = False
    frames_dropped: int = 0
    frames_malformed: int = 0
    frames_repeated: int = 0
    service_outages: int = 0
    request_errors: int = 0
    """Recognitions the service refused (4xx other than 401/403/429: e.g. 413, 422); the
    service is up."""
    key_refusals: int = 0
    """Recognitions the service answered 401/403: it refuses the key (client/refusals.py)."""
    wall_s: float = 0.0
    frame_to_cmd_ms_p50: float | None = None
    frame_to_cmd_ms_p99: float | None = None
    controller_ms_mean: float | None = None
    recognition_ms_p50: float | None = None
    peak_rss_mb: float = 0.0
    """The edge process's peak resident memory so far (MiB)."""


class _Metrics:
    """Prometheus series of one edge process (its own registry, durations in seconds)."""

    def __init__(self) -> None:
        from prometheus_client import Counter, Histogram

        from activeface.metrics import LATENCY_BUCKETS_S, process_registry

        self.registry = process_registry("edge")

        def seconds(name: str, help_text: str) -> Histogram:
            return Histogram(name, help_text, buckets=LATENCY_BUCKETS_S, registry=self.registry)

        self.frame_age = seconds(
            "activeface_edge_frame_age_seconds", "Frame age on arrival (stamp to receipt)."
        )
        self.policy = seconds("activeface_edge_policy_seconds", "Controller latency.")
        self.frame_to_cmd = seconds(
            "activeface_edge_frame_to_cmd_seconds", "Frame arrival to command published."
        )
        self.recognition = seconds(
            "activeface_edge_recognition_seconds", "hires fetch + identify round trip."
        )
        self.frames = Counter(
            "activeface_edge_frames", "Frames by outcome", ["outcome"], registry=self.registry
        )
        self.commands = Counter(
            "activeface_edge_commands", "Commands by action", ["action"], registry=self.registry
        )
        self.key_refusals = Counter(
            "activeface_edge_key_refusals",
            "Requests the service refused the key of (401/403), by its error code.",
            ["code"],
            registry=self.registry,
        )


class HiresCamera:
    """The drone's recognition camera: its frame at the current pose, asked for on
    ``camera/hires`` (docs/protocol.md) through the session the edge runs on. Without a session
    or an answer within ``hires_timeout_s`` (a drone with one camera), the policy frame."""

    def __init__(self, settings: EdgeSettings) -> None:
        self.settings = settings
        self.session: zenoh.Session | None = None

    def view(self, frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
        if self.session is None:
            return frame
        key = protocol.key(self.settings.drone, protocol.CAMERA_HIRES)
        try:
            for reply in self.session.get(key, timeout=self.settings.hires_timeout_s):
                sample = reply.ok
                if sample is None:
                    continue
                attachment = sample.attachment.to_bytes() if sample.attachment else None
                image, _ = protocol.decode_frame(
                    sample.payload.to_bytes(), attachment, self.settings.max_frame_pixels
                )
                return image
        except MessageError as error:
            log.warning("bad hires reply, using the policy frame: %s", error)
        return frame


class EdgeNode:
    """One drone's edge loop. :meth:`run` performs ``settings.missions`` missions."""

    def __init__(
        self,
        settings: EdgeSettings,
        controller: Controller,
        client: RecognitionClient,
        telemetry: TelemetryPoster | None = None,
        refusals: KeyRefusals | None = None,
        camera: HiresCamera | None = None,
    ) -> None:
        self.settings = settings
        self.controller = controller
        # Shared with a rule controller that looks through it (build_controller).
        self.camera = camera or HiresCamera(settings)
        self.client = client
        self.telemetry = telemetry
        self.metrics = _Metrics()
        # Shared with the controller's detect calls and the telemetry (serve() makes one).
        self.refusals = refusals or KeyRefusals(
            settings.refusal_backoff_s, settings.refusal_backoff_max_s
        )
        self.refusals.counted = lambda code: self.metrics.key_refusals.labels(code).inc()
        self.slot = FrameSlot(
            lambda outcome: self.metrics.frames.labels(outcome).inc(),
            self._answer_repeat,
            settings.max_frame_pixels,
        )
        self._cmd: zenoh.Publisher | None = None
        self._last_command: tuple[int, int, bytes] | None = None  # run_id, frame_id, payload
        self.breaker = CircuitBreaker(settings.breaker_failures, settings.breaker_reset_s)
        self._limits: UploadLimits | None = None
        self._stopping = threading.Event()
        self.summaries: list[MissionSummary] = []

    def stop(self) -> None:
        self._stopping.set()
        self.slot.wake()

    def _answer_repeat(self, info: FrameInfo) -> None:
        """Send the command already chosen for a repeated frame again (nothing is re-run)."""
        last, cmd = self._last_command, self._cmd
        if last is not None and cmd is not None and last[:2] == (info.run_id, info.frame_id):
            cmd.put(last[2])

    def _on_frame(self, sample: zenoh.Sample) -> None:
        if self.slot.max_pixels is not None:
            try:  # before the payload is copied out of Zenoh: a 50 MB frame costs nothing more
                protocol.check_payload_size(len(sample.payload), self.slot.max_pixels)
            except MessageError as error:
                self.slot.reject(error)
                return
        attachment = sample.attachment.to_bytes() if sample.attachment else None
        self.slot.put_sample(sample.payload.to_bytes(), attachment)

    def check_key(self) -> None:
        """Ask the service whether the key may recognize (``GET /v1/access/recognize``: no
        image, no model work) and say in one line when it may not; a refusal counts as the
        first one (:mod:`.refusals`), so no image is sent before the backoff or a new key."""
        try:
            access = self.client.check_access()
        except ServiceError as error:
            if refuses_key(error):
                self.refusals.note_refusal(error, "GET /v1/access/recognize")
            else:  # e.g. 404 from a server older than the check: identify will tell
                log.warning("could not check the API key: %s", error)
        except ServiceUnavailable as error:
            log.warning("could not check the API key, the service is not answering: %s", error)
        else:
            log.info("the service accepts this edge's key %r (scope %s)", access.key, access.scope)

    def run(self, session: zenoh.Session) -> list[MissionSummary]:
        self.check_key()
        self.camera.session = session
        drone = self.settings.drone
        subscriber = session.declare_subscriber(
            protocol.key(drone, protocol.CAMERA_RGB), self._on_frame
        )
        cmd = session.declare_publisher(protocol.key(drone, protocol.CMD))
        self._cmd = cmd
        recognition = session.declare_publisher(protocol.key(drone, protocol.RECOGNITION))
        mission = 0
        while not self._stopping.is_set():
            if self.settings.missions and mission >= self.settings.missions:
                break
            summary = self._mission(mission, cmd, recognition)
            self.summaries.append(summary)
            self._report(summary)
            mission += 1
        self._cmd = None
        self.camera.session = None
        del subscriber
        return self.summaries

    def _mission(self, index: int, cmd: zenoh.Publisher, events: zenoh.Publisher) -> MissionSummary:
        summary = MissionSummary(index, self.controller.name)
        self.controller.reset()
        dropped0, malformed0, repeated0 = self.slot.dropped, self.slot.malformed, self.slot.repeated
        latencies: list[float] = []
        controller_ms: list[float] = []
        recognition_ms: list[float] = []
        started = time.perf_counter()
        while not self._stopping.is_set():
            if summary.steps >= self.settings.max_steps:
                summary.end_reason = "max_steps"
                break
            taken = self.slot.take(self.settings.frame_timeout_s)
            if taken is None:
                if self._stopping.is_set():
                    break
                # As documented: no drone (or no link) is no reason to wait forever.
                summary.end_reason = "frame_timeout"
                log.warning("no frame for %.1f s from drone %s: mission %d given up",
                            self.settings.frame_timeout_s, self.settings.drone, index)  # fmt: skip
                break
            frame, info, arrived = taken
            self.metrics.frame_age.observe(max(0.0, (time.time_ns() - info.stamp_ns) / 1e9))
            decision = self.controller.decide(frame)
            command = Command(
                frame_id=info.frame_id,
                action=int(decision.action),
                action_name=decision.action.label,
                probs=decision.probs,
                policy_ms=round(decision.policy_ms, 3),
                recognize=decision.recognize,
            )
            payload = command.to_json_bytes()
            cmd.put(payload)
            self._last_command = (info.run_id, info.frame_id, payload)
            latency_ms = (time.perf_counter() - arrived) * 1000
            latencies.append(latency_ms)
            controller_ms.append(decision.policy_ms)
            self.metrics.policy.observe(decision.policy_ms / 1000)
            self.metrics.frame_to_cmd.observe(latency_ms / 1000)
            self.metrics.commands.labels(decision.action.label).inc()
            if self.telemetry is not None:
                self.telemetry.command(
                    info.frame_id, decision.action.label, decision.policy_ms, latency_ms, frame
                )
            summary.steps += 1
            if decision.action is not Action.STAY or not decision.recognize:
                continue
            event = self._recognize(frame, info, summary)
            if event is None:
                continue
            events.put(event.to_json_bytes())
            if self.telemetry is not None:
                self.telemetry.recognition(event)
            if event.error is None:
                recognition_ms.append(event.latency_ms)
            self.controller.recognized(event.confidence)
            if event.confidence > summary.best_confidence:
                summary.best_confidence = event.confidence
                summary.identity = event.identity
            if self._mission_done(event):
                summary.success = True
                summary.end_reason = "target_recognized"
                break
        summary.frames_dropped = self.slot.dropped - dropped0
        summary.frames_malformed = self.slot.malformed - malformed0
        summary.frames_repeated = self.slot.repeated - repeated0
        summary.wall_s = round(time.perf_counter() - started, 3)
        summary.peak_rss_mb = round(peak_rss_mb(), 1)
        if latencies:
            summary.frame_to_cmd_ms_p50 = round(float(np.percentile(latencies, 50)), 3)
            summary.frame_to_cmd_ms_p99 = round(float(np.percentile(latencies, 99)), 3)
            summary.controller_ms_mean = round(float(np.mean(controller_ms)), 4)
        if recognition_ms:
            summary.recognition_ms_p50 = round(float(np.percentile(recognition_ms, 50)), 3)
        return summary

    def _mission_done(self, event: RecognitionEvent) -> bool:
        if event.identity is None or event.confidence < self.settings.target_confidence:
            return False
        return self.settings.target is None or event.identity == self.settings.target

    def _recognize(
        self,
        frame: NDArray[np.uint8],
        info: FrameInfo,
        summary: MissionSummary,
    ) -> RecognitionEvent | None:
        if not self.breaker.allow() or not self.refusals.allow():
            # A hover: the service is known to be down, or to refuse this key.
            summary.recognitions_skipped += 1
            return None
        start = time.perf_counter()
        image = self.camera.view(frame)
        summary.recognizer_calls += 1
        try:
            if self._limits is None:  # the service's own, so that a 4K frame is never a 413
                self._limits = self.client.ready().limits
            upload = fitted_upload(
                image,
                self._limits,
                self.settings.upload_encoding,
                self.settings.upload_jpeg_quality,
            )
            response = self.client.identify(upload)
        except (ServiceUnavailable, ServiceError, UploadDoesNotFit) as error:
            refused = isinstance(error, UploadDoesNotFit) or (
                isinstance(error, ServiceError) and _refused(error.status)
            )
            if isinstance(error, ServiceError) and refuses_key(error):
                # The service is up (the breaker closes) and will refuse this key again: no
                # retry, no new look at its limits, until the key file changes or the backoff.
                self.breaker.success()
                summary.key_refusals += 1
                self.refusals.note_refusal(error, "POST /v1/identify")
            elif refused:
                summary.request_errors += 1
                self._limits = None  # a refused request may mean the limits changed: ask again
                log.warning("the service refused a recognition request: %s", error)
            else:
                was_open = self.breaker.open
                self.breaker.failure()
                if self.breaker.open and not was_open:
                    summary.service_outages += 1
                    log.warning("recognition service unavailable: %s", error)
            return RecognitionEvent(
                frame_id=info.frame_id, identity=None, distance=None, confidence=0.0,
                latency_ms=round((time.perf_counter() - start) * 1000, 3), error=str(error),
            )  # fmt: skip
        if self.breaker.open:
            log.info("recognition service is back")
        self.breaker.success()
        self.refusals.note_accepted()
        latency_ms = (time.perf_counter() - start) * 1000
        self.metrics.recognition.observe(latency_ms / 1000)
        face = response.faces[0] if response.faces else None
        return RecognitionEvent(
            frame_id=info.frame_id,
            identity=face.identity if face else None,
            distance=face.distance if face else None,
            confidence=face.confidence if face else 0.0,
            latency_ms=round(latency_ms, 3),
            faces=len(response.faces),
        )

    def _report(self, summary: MissionSummary) -> None:
        line = json.dumps(asdict(summary))
        log.info("mission: %s", line)
        if self.settings.summary_path is not None:
            with self.settings.summary_path.open("a") as handle:
                handle.write(line + "\n")


def _refused(status: int) -> bool:
    """A 4xx that says this request was wrong, not that the service is busy or down (429) or
    that it refuses the key (401/403: :mod:`.refusals`)."""
    return 400 <= status < 500 and status not in (401, 403, 429)


def _policy_frame(frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return frame


def build_controller(
    settings: EdgeSettings,
    client: RecognitionClient,
    refusals: KeyRefusals | None = None,
    camera: HiresCamera | None = None,
) -> Controller:
    """The controller of ``settings``; the rule-based ones detect faces through ``client``, in
    the frames of ``camera`` (the node's, so that it asks on the node's session) with
    ``rule_camera: recognition``, and ask no more while ``refusals`` says the service refuses
    the key."""
    from activeface.client.controllers import (
        OnnxPolicy,
        PolicyController,
        RuleController,
        StaticController,
        fractions,
    )
    from activeface.policies import shipped_policy

    if settings.controller == "policy":
        # No --policy: the shipped one of --setup; the setup then comes from its model card.
        policy = settings.policy or shipped_policy(f"setup{settings.setup}")
        return PolicyController(
            OnnxPolicy(policy, settings.onnx_threads, settings.onnx_providers or None)
        )
    if settings.controller == "static":
        return StaticController(settings.setup)
    if settings.rule_camera == "recognition" and camera is None:
        raise ValueError("a rule controller on the recognition camera needs the node's camera")
    look = camera.view if settings.rule_camera == "recognition" and camera else _policy_frame

    def detect(frame: NDArray[np.uint8]) -> list[Box]:
        if refusals is not None and not refusals.allow():
            return []  # no face seen: the rule searches or hovers, as with no service
        image = look(frame)
        try:
            faces = client.detect(image).faces
        except ServiceError as error:
            if refusals is not None and refuses_key(error):
                refusals.note_refusal(error, "POST /v1/detect")
            return []
        except ServiceUnavailable:
            return []
        if refusals is not None:
            refusals.note_accepted()
        height_px, width_px = image.shape[:2]
        return fractions([face.box for face in faces], width_px, height_px)

    return RuleController(detect, settings.setup, search=settings.controller == "rule")


def serve(settings: EdgeSettings) -> list[dict[str, Any]]:
    """Run the edge until its missions are done or SIGINT/SIGTERM."""
    import signal

    from activeface.zenoh_session import open_session

    # A key of scope recognize: identify, detect and telemetry all need one. A key file named
    # but missing or unreadable stops here in one line (exit 2); "no key" is for the service
    # to say, and check_key says it in one line.
    api_key = settings.resolve_api_key()
    client = RecognitionClient(
        settings.server_url,
        api_key=api_key,
        timeout_s=settings.http_timeout_s,
        retries=settings.http_retries,
    )
    with ExitStack() as stack:
        stack.callback(client.close)
        clients = [client]

        def use_key(key: str) -> None:  # a key read from the changed key file
            for each in clients:
                each.set_api_key(key)

        key_path = settings.api_key_path  # watched, also while absent: a key may appear there
        refusals = KeyRefusals(
            settings.refusal_backoff_s,
            settings.refusal_backoff_max_s,
            KeyFileWatch(key_path) if key_path is not None else None,
            use_key,
        )
        telemetry = None
        if settings.dashboard:
            if api_key is None:
                raise CommandError(
                    "--dashboard needs a recognize key: ACTIVEFACE_API_KEY or a file"
                )
            # Its own client, no retries: a slow dashboard must never delay identify calls.
            feed = stack.enter_context(
                RecognitionClient(settings.server_url, api_key=api_key, timeout_s=2.0, retries=0)
            )
            clients.append(feed)
            telemetry = stack.enter_context(TelemetryPoster(feed, settings.drone, refusals))
        camera = HiresCamera(settings)
        controller = build_controller(settings, client, refusals, camera)
        node = EdgeNode(settings, controller, client, telemetry, refusals, camera)
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: node.stop())
        if settings.metrics_port:
            from prometheus_client import start_http_server

            start_http_server(settings.metrics_port, registry=node.metrics.registry)
        with open_session(settings) as session:
            summaries = node.run(session)
    return [asdict(s) for s in summaries]
