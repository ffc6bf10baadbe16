"""``activeface camera --drone ID --source SRC``: an OpenCV source on the Zenoh contract.

- **Sources** (:func:`parse_source`): a V4L2 device (``0``, ``/dev/video0``), a video file, an
  ``rtsp://`` / ``rtsps://`` / ``http://`` / ``https://`` URL (FFmpeg, with open and read
  timeouts), or ``gst:PIPELINE`` (OpenCV's GStreamer backend, where the build has one).
- **camera/rgb**: each frame fitted to the policy camera
  (:func:`~activeface.robots.frames.fit_frame`: centre crop, area resize), then RGB8, with a
  :class:`~activeface.protocol.FrameInfo` (frame ids from 0, one per published frame; ``run_id``
  the start time in ns; ``stamp_ns`` the capture time).
- **camera/hires**: one reply with the newest captured frame at the source's size (JPEG or
  RGB8), carrying the id of the last published policy frame
  (:class:`activeface.robots.frames.HiresQueryable`).
- **Latest frame**: a capture thread reads continuously into a one-frame slot
  (:class:`LatestFrame`); the publisher takes the newest frame, and a frame replaced before it
  was published is counted as dropped. A file is read at its own rate (or ``--fps``), a live
  source as fast as it delivers, published at most at ``--fps``.
- **Reconnection**: a live source whose read fails is reopened after an exponential back-off
  (:class:`Backoff`); a file ends the process after its last frame unless ``--loop``.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Literal
from urllib.parse import urlsplit

import cv2
import numpy as np
from numpy.typing import NDArray

from activeface import protocol
from activeface.errors import CommandError
from activeface.metrics import LATENCY_BUCKETS_S, process_registry, serve_metrics
from activeface.robots.frames import MAX_SIDE_PX, HiresFrame, HiresQueryable, fit_frame
from activeface.robots.settings import CameraSettings

if TYPE_CHECKING:
    import zenoh
    from prometheus_client import CollectorRegistry

log = logging.getLogger(__name__)

SourceKind = Literal["device", "file", "stream", "gstreamer"]

#: URL schemes read through FFmpeg as live streams (reconnected when they drop).
STREAM_SCHEMES = ("rtsp", "rtsps", "http", "https")
GSTREAMER_PREFIX = "gst:"
#: A live source reporting no rate (or a nonsense one: RTSP often says 90000) and no --fps.
DEFAULT_FPS = 30.0
MAX_FPS = 240.0
#: /dev/video0 to /dev/video255 (Linux gives V4L2 devices minors 0-255).
MAX_DEVICE_INDEX = 255


class SourceError(CommandError):
    """A source that cannot be opened or gives no frame (at start: exit status 2)."""


# -- sources ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Source:
    """A parsed ``--source``: ``target`` is what OpenCV opens (a device index or path, a file
    path, a URL or a pipeline); ``shown`` names it in messages (a URL's password hidden)."""

    kind: SourceKind
    target: int | str
    shown: str

    @property
    def live(self) -> bool:
        """A device, stream or pipeline: read as it delivers, reopened when it drops."""
        return self.kind != "file"


def _hide_password(url: str) -> str:
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@", 1)
    return parts._replace(netloc=netloc).geturl()


def parse_source(text: str) -> Source:
    """What ``--source`` names, by its form: ``gst:`` then a GStreamer pipeline; digits or a
    ``/dev/`` path, a V4L2 device; ``SCHEME://...`` with a scheme of :data:`STREAM_SCHEMES`, a
    stream; anything else, a video file (which must exist). A bad one is a
    :class:`CommandError`."""
    text = text.strip()
    if text.startswith(GSTREAMER_PREFIX):
        pipeline = text[len(GSTREAMER_PREFIX) :].strip()
        if "appsink" not in pipeline:
            raise CommandError(f"GStreamer source {text!r}: the pipeline must end in appsink")
        return Source("gstreamer", pipeline, text)
    if text.isascii() and text.isdigit():
        if int(text) > MAX_DEVICE_INDEX:
            raise CommandError(f"V4L2 device index {text}: 0 to {MAX_DEVICE_INDEX}")
        return Source("device", int(text), f"V4L2 device {text}")
    if text.startswith("/dev/"):
        if not Path(text).exists():
            raise CommandError(f"no such device: {text}")
        return Source("device", text, text)
    if "://" in text:
        scheme = text.split("://", 1)[0].lower()
        if scheme not in STREAM_SCHEMES:
            raise CommandError(
                f"unsupported URL scheme {scheme!r} in --source (use {', '.join(STREAM_SCHEMES)}"
                ", a device, a file or gst:PIPELINE)"
            )
        return Source("stream", text, _hide_password(text))
    if not Path(text).is_file():
        raise CommandError(f"no such file: {text}")
    return Source("file", text, text)


def gstreamer_available(build_information: str) -> bool:
    """Whether OpenCV's ``cv2.getBuildInformation()`` text lists GStreamer as built in."""
    for line in build_information.splitlines():
        name, _, value = line.partition(":")
        if name.strip() == "GStreamer":
            return value.strip().upper().startswith("YES")
    return False


def _quiet_opencv() -> None:
    """OpenCV's and FFmpeg's own messages off stderr (a bad source is one line there; the
    process logs its own warnings). Variables already set (to debug a source) are kept."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET
    if "OPENCV_LOG_LEVEL" not in os.environ:
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)


def _check_options(source: Source, settings: CameraSettings) -> None:
    device_only = {
        "capture_width_px": settings.capture_width_px,
        "capture_height_px": settings.capture_height_px,
        "capture_fourcc": settings.capture_fourcc,
    }
    given = [name for name, value in device_only.items() if value]
    if given and source.kind != "device":
        flags = ", ".join("--" + name.replace("_", "-") for name in given)
        raise CommandError(f"{flags}: only for a V4L2 device source, not {source.shown}")
    if settings.loop and source.kind != "file":
        raise CommandError(f"--loop: only for a video file source, not {source.shown}")
    if source.kind == "gstreamer" and not gstreamer_available(cv2.getBuildInformation()):
        raise CommandError(
            "this OpenCV has no GStreamer (the PyPI wheels have none): use a system OpenCV "
            "(e.g. python3-opencv, JetPack's) from a venv made with --system-site-packages"
        )


def open_capture(source: Source, settings: CameraSettings) -> cv2.VideoCapture:
    """``source`` opened with the backend of its kind; :class:`SourceError` when it does not
    open (a stream within ``open_timeout_s``; a stream's reads wait up to ``read_timeout_s``)."""
    timeouts = [
        cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, round(settings.open_timeout_s * 1000),
        cv2.CAP_PROP_READ_TIMEOUT_MSEC, round(settings.read_timeout_s * 1000),
    ]  # fmt: skip
    backends: dict[SourceKind, tuple[int, list[int]]] = {
        "device": (cv2.CAP_V4L2, []),
        "file": (cv2.CAP_FFMPEG, []),
        "stream": (cv2.CAP_FFMPEG, timeouts),
        # No parameters: a backend refuses an open with parameters it does not take, and
        # which ones OpenCV's GStreamer backend takes depends on its version.
        "gstreamer": (cv2.CAP_GSTREAMER, []),
    }
    backend, params = backends[source.kind]
    if source.kind == "device":
        # The V4L2 backend takes no read timeout parameter; it reads this variable (whole
        # seconds, default 10) when it first opens a device.
        timeout = str(math.ceil(settings.read_timeout_s))
        os.environ.setdefault("OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT", timeout)
    # The same call twice: OpenCV's overloads take an index or a name, not a value of either.
    if isinstance(source.target, int):
        capture = cv2.VideoCapture(source.target, backend, params)
    else:
        capture = cv2.VideoCapture(source.target, backend, params)
    if source.kind == "device" and capture.isOpened():
        _ask_device(capture, settings)
    if not capture.isOpened():
        capture.release()
        raise SourceError(f"cannot open {source.shown}")
    return capture


def _ask_device(capture: cv2.VideoCapture, settings: CameraSettings) -> None:
    """The pixel format and size asked of a V4L2 device (format first: a size may need it); a
    device that cannot do them keeps its own (logged)."""
    asked: list[tuple[int, float, str]] = []
    if settings.capture_fourcc:
        code = cv2.VideoWriter.fourcc(*settings.capture_fourcc)
        asked.append((cv2.CAP_PROP_FOURCC, float(code), settings.capture_fourcc))
    if settings.capture_width_px:
        asked.append((cv2.CAP_PROP_FRAME_WIDTH, settings.capture_width_px, "width"))
    if settings.capture_height_px:
        asked.append((cv2.CAP_PROP_FRAME_HEIGHT, settings.capture_height_px, "height"))
    for prop, value, name in asked:
        if not capture.set(prop, value):
            log.warning("the device refused %s %s; it keeps its own", name, value)


def source_fps(capture: cv2.VideoCapture) -> float | None:
    """The rate the source reports (CAP_PROP_FPS), or None when it reports none or nonsense."""
    fps = float(capture.get(cv2.CAP_PROP_FPS))
    return fps if math.isfinite(fps) and 0 < fps <= MAX_FPS else None


def read_frame(capture: cv2.VideoCapture) -> NDArray[np.uint8] | None:
    """The next frame, (H, W, 3) uint8 BGR, or None when the source gave none (a stream's
    within its read timeout)."""
    ok, image = capture.read()
    return np.asarray(image, dtype=np.uint8) if ok and image is not None else None


def first_frame(capture: cv2.VideoCapture, source: Source) -> NDArray[np.uint8]:
    """The source's first frame; :class:`SourceError` (and the capture released) when it gives
    none."""
    image = read_frame(capture)
    if image is None:
        capture.release()
        raise SourceError(f"{source.shown} opened but gave no frame")
    return image


def bgr_to_rgb(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """(H, W, 3) BGR as OpenCV reads it -> a new contiguous RGB array."""
    return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), dtype=np.uint8)


# -- fitting ------------------------------------------------------------------------------------


def policy_frame(
    image: NDArray[np.uint8], out_width_px: int, out_height_px: int
) -> NDArray[np.uint8]:
    """A camera/rgb frame from a captured one: ``image`` (H, W, 3) BGR fitted
    (:func:`~activeface.robots.frames.fit_frame`), then RGB (converted after the resize: 1/7 of
    the pixels at 1280x720)."""
    return bgr_to_rgb(fit_frame(image, out_width_px, out_height_px))


# -- the latest-frame slot ----------------------------------------------------------------------


@dataclass(frozen=True)
class Captured:
    """One captured frame: ``image`` (H, W, 3) uint8 BGR as OpenCV gives it; ``stamp_ns`` its
    capture time (ns since the epoch, for the frame info); ``captured_s`` the same instant on
    ``time.perf_counter`` (for the capture-to-publish latency)."""

    image: NDArray[np.uint8]
    stamp_ns: int
    captured_s: float


class LatestFrame:
    """The one-frame mailbox between the capture thread and the publisher.

    :meth:`put` replaces a frame the publisher has not taken yet: that frame is dropped (counted
    in :attr:`dropped`). :meth:`latest` is the newest frame whether taken or not (the hires
    reply's). :meth:`close` ends it: :meth:`take` returns a frame still waiting, then None."""

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self._waiting: Captured | None = None
        self._latest: Captured | None = None
        self._closed = False
        self.dropped = 0

    def put(self, frame: Captured) -> bool:
        """Store ``frame`` as the newest; True when it replaced one never taken (a drop)."""
        with self._condition:
            replaced = self._waiting is not None
            if replaced:
                self.dropped += 1
            self._waiting = self._latest = frame
            self._condition.notify_all()
        return replaced

    def discard(self) -> None:
        """Count a frame taken but never published (the camera stopped first) as dropped."""
        with self._condition:
            self.dropped += 1

    def take(self, timeout_s: float) -> Captured | None:
        """The frame waiting (it is then taken), waiting up to ``timeout_s`` for one; None after
        that, or at once when closed with none waiting."""
        deadline = time.monotonic() + timeout_s
        with self._condition:
            while self._waiting is None and not self._closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._condition.wait(remaining)
            frame, self._waiting = self._waiting, None
            return frame

    def latest(self) -> Captured | None:
        with self._condition:
            return self._latest

    def close(self) -> None:
        with self._condition:
            self._closed = True
            self._condition.notify_all()

    @property
    def closed(self) -> bool:
        with self._condition:
            return self._closed


# -- timing -------------------------------------------------------------------------------------


class Backoff:
    """Waits between reopen attempts: ``initial_s``, doubling up to ``max_s``; :meth:`reset`
    (after a frame was read again) starts over."""

    def __init__(self, initial_s: float, max_s: float) -> None:
        self.initial_s = initial_s
        self.max_s = max_s
        self._next_s = initial_s

    def next_delay_s(self) -> float:
        delay_s = self._next_s
        self._next_s = min(delay_s * 2, self.max_s)
        return delay_s

    def reset(self) -> None:
        self._next_s = self.initial_s


class Pacer:
    """Ticks every ``period_s`` on the monotonic clock: :meth:`wait` returns at the next tick
    (at once the first time). Behind by more than a period, it starts again from now instead of
    bursting to catch up."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._next_s: float | None = None

    def wait(self, stopping: threading.Event) -> None:
        """Sleep until the next tick, or until ``stopping`` is set."""
        now = time.monotonic()
        if self._next_s is None or now - self._next_s > self.period_s:
            self._next_s = now
        elif self._next_s > now:
            stopping.wait(self._next_s - now)
        self._next_s += self.period_s


# -- the node -----------------------------------------------------------------------------------


class CameraMetrics:
    """The camera's Prometheus series (its own registry, :func:`process_registry`)."""

    def __init__(self) -> None:
        from prometheus_client import Counter, Histogram

        self.registry: CollectorRegistry = process_registry("camera")

        def counter(name: str, help_text: str) -> Counter:
            return Counter(f"activeface_camera_{name}", help_text, registry=self.registry)

        self.captured = counter("frames_captured", "Frames read from the source")
        self.published = counter("frames_published", "Frames published on camera/rgb")
        self.dropped = counter("frames_dropped", "Frames replaced before they were published")
        self.reconnects = counter("reconnects", "Times a lost live source was opened again")
        self.hires = counter("hires_replies", "camera/hires queries answered with a frame")
        self.latency = Histogram(
            "activeface_camera_capture_to_publish_seconds",
            "Capture (read returned) to camera/rgb put returned",
            buckets=LATENCY_BUCKETS_S, registry=self.registry,
        )  # fmt: skip


@dataclass
class Rates:
    """How a source is read and published: a file is read one frame per ``read_period_s``
    (None: as a live source delivers); frames are published at most one per
    ``publish_period_s`` (None: each frame as it comes)."""

    read_period_s: float | None
    publish_period_s: float | None

    @classmethod
    def choose(cls, source: Source, reported_fps: float | None, fps: float | None) -> Rates:
        if not source.live:
            return cls(1.0 / (fps or reported_fps or DEFAULT_FPS), None)
        if fps is not None and (reported_fps is None or fps < reported_fps):
            return cls(None, 1.0 / fps)
        return cls(None, None)


class CameraNode:
    """One camera: :meth:`run` publishes until the file ends or :meth:`stop`.

    Threads: the capture thread owns the OpenCV capture (opened, reopened and released there);
    the hires thread answers ``camera/hires`` queries; :meth:`run`'s thread publishes."""

    def __init__(
        self,
        settings: CameraSettings,
        source: Source,
        capture: cv2.VideoCapture,
        first: NDArray[np.uint8],
        rates: Rates,
        metrics: CameraMetrics | None = None,
        stopping: threading.Event | None = None,
    ) -> None:
        """``capture``: opened by :func:`open_capture`, ``first`` its first frame
        (:func:`first_frame`); the node releases it."""
        self.settings = settings
        self.source = source
        self.rates = rates
        self.metrics = metrics if metrics is not None else CameraMetrics()
        self.slot = LatestFrame()
        self._capture = capture
        self._first: NDArray[np.uint8] | None = first
        self._stopping = stopping if stopping is not None else threading.Event()
        self._run_id = time.time_ns()  # frame ids restart with the process
        self._next_frame_id = 0
        self._published_id: int | None = None  # the hires replies' frame id
        self._failure: BaseException | None = None  # what ended the capture thread, if not EOF
        self.captured = 0
        self.published = 0
        self.reconnects = 0
        self.hires = 0

    def stop(self) -> None:
        self._stopping.set()
        self.slot.close()

    def summary(self) -> dict[str, int]:
        return {
            "captured": self.captured, "published": self.published,
            "dropped": self.slot.dropped, "reconnects": self.reconnects, "hires": self.hires,
        }  # fmt: skip

    # -- capture thread ---------------------------------------------------------------------

    def _capture_loop(self) -> None:
        try:
            self._read_until_end()
        except BaseException as error:  # handed to run(): a bug must not end silently
            self._failure = error
        finally:
            self._capture.release()
            self.slot.close()

    def _read_until_end(self) -> None:
        pacer = None if self.rates.read_period_s is None else Pacer(self.rates.read_period_s)
        backoff = Backoff(self.settings.reconnect_initial_s, self.settings.reconnect_max_s)
        image, self._first = self._first, None
        read_since_open = False
        while not self._stopping.is_set():
            if image is None:
                if pacer is not None:
                    # A file: each frame read at its time, like a camera's; its decoding then
                    # never competes with the publisher's work on the frame before.
                    pacer.wait(self._stopping)
                image = read_frame(self._capture)
            if image is not None:
                self._deliver(image)
                image = None
                if not read_since_open:
                    read_since_open = True
                    backoff.reset()
                continue
            self._capture.release()
            if not self.source.live:
                if not self.settings.loop or not read_since_open:
                    return  # the file's end (a pass without frames: it would spin)
                self._capture = open_capture(self.source, self.settings)
            elif not self._reopen(backoff):
                return
            read_since_open = False

    def _deliver(self, image: NDArray[np.uint8]) -> None:
        stamp_ns, captured_s = time.time_ns(), time.perf_counter()
        height, width = image.shape[:2]
        if max(width, height) > MAX_SIDE_PX:  # a stream renegotiated past what frames carry
            log.warning("skipped a %dx%d frame: over %d px a side", width, height, MAX_SIDE_PX)
            return
        self.captured += 1
        self.metrics.captured.inc()
        if self.slot.put(Captured(image, stamp_ns, captured_s)):
            self.metrics.dropped.inc()

    def _reopen(self, backoff: Backoff) -> bool:
        """Reopen the lost live source, waiting :class:`Backoff` delays between attempts; False
        when stopped first."""
        delay_s = backoff.next_delay_s()
        log.warning("%s: no frame; reopening in %.1f s", self.source.shown, delay_s)
        while not self._stopping.wait(delay_s):
            try:
                self._capture = open_capture(self.source, self.settings)
            except SourceError as error:
                delay_s = backoff.next_delay_s()
                log.warning("%s; retrying in %.1f s", error, delay_s)
                continue
            self.reconnects += 1
            self.metrics.reconnects.inc()
            log.info("%s: reopened (%d reconnects so far)", self.source.shown, self.reconnects)
            return True
        return False

    # -- publisher --------------------------------------------------------------------------

    def _publish(self, publisher: zenoh.Publisher, frame: Captured) -> None:
        rgb = policy_frame(
            frame.image, self.settings.policy_width_px, self.settings.policy_height_px
        )
        frame_id = self._next_frame_id
        payload, attachment = protocol.encode_frame(rgb, frame_id, frame.stamp_ns, self._run_id)
        # Before the put: a subscriber may ask for the hires frame as soon as it has this one,
        # and the reply must not carry an older id.
        self._published_id = frame_id
        publisher.put(payload, attachment=attachment)
        self.metrics.latency.observe(time.perf_counter() - frame.captured_s)
        self._next_frame_id += 1
        self.published += 1
        self.metrics.published.inc()

    def _publish_loop(self, publisher: zenoh.Publisher) -> None:
        period_s = self.rates.publish_period_s
        pacer = None if period_s is None else Pacer(period_s)
        while not self._stopping.is_set():
            if pacer is not None:
                pacer.wait(self._stopping)
            frame = self.slot.take(timeout_s=1.0)
            if frame is not None and not self._stopping.is_set():
                self._publish(publisher, frame)
            elif frame is not None:
                self._discard()  # taken as the camera stopped
            elif self.slot.closed:
                return
        # Every captured frame is published or dropped: one still waiting was never published.
        if self.slot.take(timeout_s=0.0) is not None:
            self._discard()

    def _discard(self) -> None:
        self.slot.discard()
        self.metrics.dropped.inc()

    # -- hires ------------------------------------------------------------------------------

    def _hires_frame(self) -> HiresFrame | None:
        """The newest captured frame with the last published frame's id; None before the
        first frame is published."""
        frame, frame_id = self.slot.latest(), self._published_id
        if frame is None or frame_id is None:
            return None
        return HiresFrame(frame_id, frame.stamp_ns, partial(bgr_to_rgb, frame.image))

    def _count_hires(self, outcome: str) -> None:
        if outcome == "replied":
            self.hires += 1
            self.metrics.hires.inc()

    # -- run --------------------------------------------------------------------------------

    def run(self, session: zenoh.Session) -> None:
        """Publish until the file ends or :meth:`stop`; re-raises what ended the capture thread
        other than the source's end."""
        settings = self.settings
        publisher = session.declare_publisher(protocol.key(settings.drone, protocol.CAMERA_RGB))
        hires = HiresQueryable(
            session, settings.drone, self._hires_frame, settings.hires_encoding,
            settings.jpeg_quality, self._run_id, self._count_hires,
        )  # fmt: skip
        capture = threading.Thread(target=self._capture_loop, name="camera-capture", daemon=True)
        with hires:
            capture.start()
            try:
                self._publish_loop(publisher)
            finally:
                self.stop()
                publisher.undeclare()  # type: ignore[no-untyped-call]
                # A stream read or reopen in progress ends within its timeouts.
                capture.join(settings.read_timeout_s + settings.open_timeout_s + 1.0)
        if self._failure is not None:
            raise self._failure


def serve(settings: CameraSettings) -> dict[str, int]:
    """Run a camera until its file ends or SIGINT/SIGTERM; returns :meth:`CameraNode.summary`.
    A bad option, or a source that does not open or gives no first frame, is a
    :class:`CommandError` before anything is published."""
    import signal

    from activeface.zenoh_session import open_session

    source = parse_source(settings.source)
    _check_options(source, settings)
    _quiet_opencv()
    stopping = threading.Event()
    node: CameraNode | None = None

    def on_signal(*_: object) -> None:
        stopping.set()
        if node is not None:
            node.stop()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    metrics = CameraMetrics()
    if settings.metrics_port:
        serve_metrics(settings.metrics_port, metrics.registry)
    capture = open_capture(source, settings)
    first = first_frame(capture, source)
    reported_fps = source_fps(capture)
    rates = Rates.choose(source, reported_fps, settings.fps)
    node = CameraNode(settings, source, capture, first, rates, metrics, stopping)
    if stopping.is_set():  # a signal while the source opened
        node.stop()
    with open_session(settings) as session:
        log.info(
            "camera %s: %s (%dx%d, %s fps reported) -> camera/rgb %dx%d",
            settings.drone, source.shown, first.shape[1], first.shape[0],
            "no" if reported_fps is None else f"{reported_fps:g}",
            settings.policy_width_px, settings.policy_height_px,
        )  # fmt: skip
        node.run(session)
    return node.summary()
