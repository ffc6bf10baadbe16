"""``activeface camera``: OpenCV sources (a video file written by OpenCV, an MJPEG stream served
over loopback HTTP) through a real ``activeface camera`` process to a Zenoh session in the test;
bad sources; and the pieces (fitting, the latest-frame slot, back-off, source parsing).

The video frames carry their index as six black or white blocks (bits, most significant first)
above a solid colour, between blue bars at the sides of a 16:9 frame: lossy codecs keep both,
the colour shows the channel order and the bars show the crop (a squashed frame would put blue
at the edges of the policy frame)."""

from __future__ import annotations

import itertools
import re
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
import zenoh
from numpy.typing import NDArray
from pydantic import ValidationError

from activeface import protocol
from activeface.errors import CommandError
from activeface.frames import resize_frame
from activeface.process import ChildProcess, free_port, python_argv
from activeface.protocol import FrameInfo
from activeface.robots.bench_camera import camera_summary
from activeface.robots.camera import (
    Backoff,
    Captured,
    LatestFrame,
    Pacer,
    Rates,
    Source,
    gstreamer_available,
    parse_source,
    serve,
)
from activeface.robots.frames import fit_frame
from activeface.robots.settings import CameraSettings
from activeface.zenoh_session import ZenohSettings, open_session

DRONE = "cam1"
START_S = 60.0  # a camera process start (Python, OpenCV, Zenoh) takes 1-3 s here, more loaded
COLOUR_RGB = (200, 128, 50)
AFTER_RECONNECT_RGB = (50, 128, 200)
BLUE_RGB = (0, 0, 255)
BITS = 6
BAR_PX = 160  # each side of a 1280x720 frame: what the centre crop to 4:3 takes away
TOLERANCE = 12  # codec error on a solid area


# -- video frames -------------------------------------------------------------------------------


def _frame_bgr(index: int, colour_rgb: tuple[int, int, int] = COLOUR_RGB) -> NDArray[np.uint8]:
    """1280x720 BGR: blue bars, then in the 960 px between them the index's bits in the top half
    and ``colour_rgb`` in the bottom half."""
    frame = np.empty((720, 1280, 3), np.uint8)
    frame[:] = BLUE_RGB[::-1]
    centre = frame[:, BAR_PX : 1280 - BAR_PX]
    centre[360:] = colour_rgb[::-1]
    block_px = centre.shape[1] // BITS
    for bit in range(BITS):
        on = (index >> (BITS - 1 - bit)) & 1
        centre[:360, bit * block_px : (bit + 1) * block_px] = 255 * on
    return frame


def _write_video(path: Path, frames: int, fps: float) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (1280, 720))
    assert writer.isOpened()
    for index in range(frames):
        writer.write(_frame_bgr(index))
    writer.release()
    return path


def _index(rgb: NDArray[np.uint8], left: int, width: int) -> int:
    """The index in the bit blocks of an RGB frame whose 4:3 picture spans columns
    [left, left + width)."""
    block = width / BITS
    row = rgb.shape[0] // 4
    value = 0
    for bit in range(BITS):
        x = round(left + (bit + 0.5) * block)
        value = value * 2 + int(rgb[row - 2 : row + 3, x - 2 : x + 3].mean() > 128)
    return value


def _near(pixels: NDArray[np.uint8], rgb: tuple[int, int, int]) -> bool:
    return bool(np.abs(pixels.reshape(-1, 3).astype(int) - rgb).max() <= TOLERANCE)


# -- the test's side of Zenoh -------------------------------------------------------------------


@dataclass(frozen=True)
class _Received:
    info: FrameInfo
    index: int  # read from the bit blocks (meaningless for the MJPEG stream's plain frames)
    # The expected colour the bottom third is, edge to edge (channel order and crop), or None.
    colour: tuple[int, int, int] | None


class _Frames:
    """camera/rgb as the test's session receives it."""

    def __init__(self, colours: tuple[tuple[int, int, int], ...] = (COLOUR_RGB,)) -> None:
        self._condition = threading.Condition()
        self._colours = colours
        self.received: list[_Received] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment else None
        image, info = protocol.decode_frame(sample.payload.to_bytes(), attachment)
        bottom = image[image.shape[0] * 2 // 3 :]
        colour = next((c for c in self._colours if _near(bottom, c)), None)
        received = _Received(info, _index(image, 0, image.shape[1]), colour)
        with self._condition:
            self.received.append(received)
            self._condition.notify_all()

    def wait(
        self,
        ok: Callable[[list[_Received]], bool],
        what: str,
        camera: ChildProcess,
        *,
        running: bool = True,
    ) -> None:
        """Until ``ok(received)``; fails after START_S, or (``running``) when the camera exits."""
        deadline = time.monotonic() + START_S
        with self._condition:
            while not ok(self.received):
                assert not running or camera.returncode is None, (
                    f"the camera exited with {camera.returncode} before {what}; "
                    f"see {camera.log_path}"
                )
                remaining = deadline - time.monotonic()
                assert remaining > 0, f"no {what} within {START_S} s; see {camera.log_path}"
                self._condition.wait(min(remaining, 0.5))

    def snapshot(self) -> list[_Received]:
        with self._condition:
            return list(self.received)


@pytest.fixture
def zenoh_endpoint() -> Iterator[tuple[str, zenoh.Session]]:
    """A listening session of the test (the camera connects to it) and its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohSettings(zenoh_listen=[endpoint])) as session:
        yield endpoint, session


def _camera(tmp_path: Path, endpoint: str, *args: str) -> ChildProcess:
    return ChildProcess(
        ["camera", "--drone", DRONE, "--zenoh-connect", endpoint, *args], tmp_path / "camera.log"
    )


def _hires(session: zenoh.Session) -> tuple[NDArray[np.uint8], FrameInfo]:
    key = protocol.key(DRONE, protocol.CAMERA_HIRES)
    replies = list(session.get(key, timeout=10))
    assert len(replies) == 1 and replies[0].ok is not None, "no camera/hires reply"
    sample = replies[0].ok
    attachment = sample.attachment.to_bytes() if sample.attachment else None
    return protocol.decode_frame(sample.payload.to_bytes(), attachment)


def _metric(port: int, name: str) -> float:
    text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=5).text
    found = re.search(rf"^{name} (\S+)$", text, re.MULTILINE)
    assert found, f"no {name} in the metrics"
    return float(found.group(1))


# -- a video file -------------------------------------------------------------------------------


@pytest.mark.integration
def test_a_video_file_is_published_at_the_policy_size_then_the_process_ends(
    tmp_path: Path, zenoh_endpoint: tuple[str, zenoh.Session]
) -> None:
    """36 frames at 12 fps: 400x300 frames with consecutive ids and the file's frames in order,
    centre-cropped (no blue at the edges) and RGB; stamps one file period apart (read at its
    rate, not as fast as possible); a hires reply at 1280x720 with the whole field of view; then
    exit 0 after the last frame."""
    frames, fps = 36, 12.0
    video = _write_video(tmp_path / "numbered.avi", frames, fps)
    endpoint, session = zenoh_endpoint
    received = _Frames()
    subscriber = session.declare_subscriber(
        protocol.key(DRONE, protocol.CAMERA_RGB), received.on_sample
    )
    with _camera(tmp_path, endpoint, "--source", str(video)) as camera:
        received.wait(lambda r: len(r) >= 4, "4 frames", camera)
        before = received.snapshot()[-1]
        image, info = _hires(session)
        assert camera.wait(timeout_s=START_S) == 0, f"see {camera.log_path}"
        summary = camera_summary(camera.log_path)
        last_id = summary["published"] - 1
        received.wait(
            lambda r: r[-1].info.frame_id == last_id, "the last frame", camera, running=False
        )
    del subscriber
    assert (info.width, info.height, info.encoding) == (1280, 720, "jpeg")
    assert _near(image[500:520, 40:120], BLUE_RGB) and _near(image[500:520, 600:680], COLOUR_RGB)
    assert _index(image, BAR_PX, 1280 - 2 * BAR_PX) >= before.index  # the newest captured frame
    assert info.frame_id >= before.info.frame_id

    got = received.snapshot()
    assert all((r.info.width, r.info.height) == (400, 300) for r in got)
    assert all(r.colour is not None for r in got), "a policy frame is not the centre crop in RGB"
    ids = [r.info.frame_id for r in got]
    # Published with consecutive ids (the summary's count below); Zenoh's put drops a sample
    # rather than block when the machine is busy, so the subscriber may miss one or two.
    assert ids == sorted(set(ids)) and len(ids) >= 0.9 * (ids[-1] - ids[0] + 1), ids
    indices = [r.index for r in got]
    assert indices == sorted(set(indices)) and indices[-1] == frames - 1
    period_ns = (got[-1].info.stamp_ns - got[0].info.stamp_ns) / (indices[-1] - indices[0])
    assert 0.8 / fps < period_ns / 1e9 < 2.0 / fps
    assert len({r.info.run_id for r in got}) == 1
    assert summary["captured"] == frames
    assert summary["published"] + summary["dropped"] == frames
    assert summary["published"] == ids[-1] + 1 and summary["hires"] == 1


@pytest.mark.integration
def test_a_looped_file_goes_round_until_sigterm(
    tmp_path: Path, zenoh_endpoint: tuple[str, zenoh.Session]
) -> None:
    """A 5-frame file with --loop and --fps 40: its frames come round again and again with
    rising ids; the metrics count them; SIGTERM ends it with exit 0 and the summary."""
    video = _write_video(tmp_path / "short.avi", 5, 10.0)
    endpoint, session = zenoh_endpoint
    received = _Frames()
    subscriber = session.declare_subscriber(
        protocol.key(DRONE, protocol.CAMERA_RGB), received.on_sample
    )
    metrics_port = free_port()
    args = ["--source", str(video), "--loop", "--fps", "40", "--metrics-port", str(metrics_port)]
    with _camera(tmp_path, endpoint, *args) as camera:
        received.wait(
            lambda r: sum(a.index > b.index for a, b in itertools.pairwise(r)) >= 2,
            "two rounds of the file", camera,
        )  # fmt: skip
        published = _metric(metrics_port, "activeface_camera_frames_published_total")
        observed = _metric(metrics_port, "activeface_camera_capture_to_publish_seconds_count")
        camera.stop(grace_s=20)
    del subscriber
    assert camera.returncode == 0, f"see {camera.log_path}"
    assert published >= 10 and observed >= 10
    got = received.snapshot()
    assert [r.info.frame_id for r in got] == list(
        range(got[0].info.frame_id, got[-1].info.frame_id + 1)
    )
    assert set(r.index for r in got) <= set(range(5))
    summary = camera_summary(camera.log_path)
    assert summary["published"] >= len(got) and summary["reconnects"] == 0
    assert (
        summary["captured"] - 1 <= summary["published"] + summary["dropped"] <= summary["captured"]
    )


# -- an MJPEG stream over HTTP ------------------------------------------------------------------


class _MjpegServer:
    """An IP camera's MJPEG stream (multipart/x-mixed-replace) on loopback at 25 frames/s.

    The first connection streams 640x480 frames of :data:`COLOUR_RGB` until :meth:`drop`
    closes it, or :meth:`stall` stops its frames with the connection left open (a camera that
    hangs); the next ``refusals`` connections get 503 (a camera rebooting); later ones stream
    :data:`AFTER_RECONNECT_RGB` frames."""

    def __init__(self, refusals: int = 2) -> None:
        self.dropped = threading.Event()
        self.stalled = threading.Event()
        self.stopped = threading.Event()
        self.connections = 0
        self._lock = threading.Lock()
        self._refusals = refusals
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                with server._lock:
                    number = server.connections
                    server.connections += 1
                if 0 < number <= server._refusals:
                    self.send_error(503)
                    return
                colour = COLOUR_RGB if number == 0 else AFTER_RECONNECT_RGB
                ok, jpeg = cv2.imencode(".jpg", np.full((480, 640, 3), colour[::-1], np.uint8))
                assert ok
                part = (
                    b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n"
                    % len(jpeg) + jpeg.tobytes() + b"\r\n"
                )  # fmt: skip
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.end_headers()
                end = server.dropped if number == 0 else server.stopped
                while not end.is_set() and not server.stopped.is_set():
                    if number == 0 and server.stalled.is_set():
                        server.stopped.wait()  # open, silent: the reader must time out
                        return
                    try:
                        self.wfile.write(part)
                        self.wfile.flush()
                    except OSError:  # the camera went away
                        return
                    end.wait(0.04)  # the camera's frame period

            def log_message(self, format: str, *args: object) -> None:
                pass

        self._http = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._http.daemon_threads = True
        self.url = f"http://127.0.0.1:{self._http.server_address[1]}/video.mjpg"
        self._thread = threading.Thread(target=self._http.serve_forever, daemon=True)

    def drop(self) -> None:
        self.dropped.set()

    def stall(self) -> None:
        self.stalled.set()

    def __enter__(self) -> _MjpegServer:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.stopped.set()
        self._http.shutdown()
        self._http.server_close()


@pytest.mark.integration
def test_an_mjpeg_stream_that_drops_is_reopened_and_frames_resume(
    tmp_path: Path, zenoh_endpoint: tuple[str, zenoh.Session]
) -> None:
    """Frames from the stream; the server closes it and refuses twice; the camera backs off,
    reopens it (one reconnect, in the metrics and the summary) and the new frames flow with
    the ids going on; camera/hires answers in RGB8 at 640x480."""
    endpoint, session = zenoh_endpoint
    received = _Frames((COLOUR_RGB, AFTER_RECONNECT_RGB))
    subscriber = session.declare_subscriber(
        protocol.key(DRONE, protocol.CAMERA_RGB), received.on_sample
    )
    metrics_port = free_port()
    with _MjpegServer(refusals=2) as server:
        args = [
            "--source", server.url, "--metrics-port", str(metrics_port), "--hires-encoding",
            "rgb8", "--reconnect-initial-s", "0.2", "--reconnect-max-s", "0.4",
            "--open-timeout-s", "3", "--read-timeout-s", "3",
        ]  # fmt: skip
        with _camera(tmp_path, endpoint, *args) as camera:
            received.wait(lambda r: len(r) >= 3, "3 frames of the stream", camera)
            server.drop()
            received.wait(
                lambda r: r[-1].colour == AFTER_RECONNECT_RGB, "frames after the reopen", camera
            )
            reconnects = _metric(metrics_port, "activeface_camera_reconnects_total")
            image, info = _hires(session)
            camera.stop(grace_s=20)
    del subscriber
    assert camera.returncode == 0, f"see {camera.log_path}"
    assert reconnects == 1 and server.connections >= 4  # the first, 2 refused, the reopen
    assert (info.width, info.height, info.encoding) == (640, 480, "rgb8")
    assert _near(image, AFTER_RECONNECT_RGB)
    got = received.snapshot()
    assert all(r.colour is not None and (r.info.width, r.info.height) == (400, 300) for r in got)
    ids = [r.info.frame_id for r in got]
    assert ids == sorted(set(ids))
    summary = camera_summary(camera.log_path)
    assert summary["reconnects"] == 1 and summary["published"] >= len(got)


@pytest.mark.integration
def test_a_stream_that_stalls_is_reopened_after_read_timeout(
    tmp_path: Path, zenoh_endpoint: tuple[str, zenoh.Session]
) -> None:
    """The stream's frames stop with its connection open: the read waits ``--read-timeout-s``,
    the camera reopens the stream (one reconnect) and the new frames flow."""
    endpoint, session = zenoh_endpoint
    received = _Frames((COLOUR_RGB, AFTER_RECONNECT_RGB))
    subscriber = session.declare_subscriber(
        protocol.key(DRONE, protocol.CAMERA_RGB), received.on_sample
    )
    metrics_port = free_port()
    read_timeout_s = 2.0
    with _MjpegServer(refusals=0) as server:
        args = [
            "--source", server.url, "--metrics-port", str(metrics_port),
            "--reconnect-initial-s", "0.2", "--reconnect-max-s", "0.4",
            "--open-timeout-s", "5", "--read-timeout-s", str(read_timeout_s),
        ]  # fmt: skip
        with _camera(tmp_path, endpoint, *args) as camera:
            received.wait(lambda r: len(r) >= 3, "3 frames of the stream", camera)
            server.stall()
            stalled_at = time.monotonic()
            received.wait(
                lambda r: r[-1].colour == AFTER_RECONNECT_RGB, "frames after the reopen", camera
            )
            resumed_s = time.monotonic() - stalled_at
            reconnects = _metric(metrics_port, "activeface_camera_reconnects_total")
            camera.stop(grace_s=20)
    del subscriber
    assert camera.returncode == 0, f"see {camera.log_path}"
    assert reconnects == 1 and server.connections == 2
    print(f"stalled stream: frames again {resumed_s:.2f} s later (read timeout {read_timeout_s})")
    assert read_timeout_s * 0.9 <= resumed_s < read_timeout_s + 10, resumed_s


@pytest.mark.integration
def test_a_stream_that_never_answers_is_one_line_and_exit_2_after_open_timeout(
    tmp_path: Path,
) -> None:
    """An address that takes the connection and never answers the request: the open waits
    ``--open-timeout-s``, then the camera stops in one line (exit 2)."""
    from silent_server import SilentServer

    open_timeout_s = 2.0
    with SilentServer() as silent:
        started = time.monotonic()
        done = subprocess.run(
            python_argv("-m", "activeface", "camera", "--drone", DRONE, "--source",
                        f"{silent.url}/video.mjpg", "--open-timeout-s", str(open_timeout_s)),
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        elapsed_s = time.monotonic() - started
        connections = silent.connections
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.splitlines()
    assert line.startswith("activeface: error:") and "cannot open" in line, line
    assert connections >= 1
    assert open_timeout_s * 0.9 <= elapsed_s < open_timeout_s + 15, elapsed_s


# -- bad sources --------------------------------------------------------------------------------


def _bad_sources(tmp: Path) -> dict[str, tuple[str, str]]:
    """Case -> (source, a word of the error)."""
    not_video = tmp / "notes.avi"
    not_video.write_text("not a video\n")
    return {
        "missing file": (str(tmp / "missing.mp4"), "no such file"),
        "unreachable URL": (f"http://127.0.0.1:{free_port()}/video.mjpg", "cannot open"),
        "not a video": (str(not_video), "cannot open"),
        "GStreamer without it": ("gst:videotestsrc ! appsink", "GStreamer"),
    }


@pytest.mark.integration
@pytest.mark.parametrize(
    "case", ["missing file", "unreachable URL", "not a video", "GStreamer without it"]
)
def test_a_bad_source_is_one_line_and_exit_2_at_once(case: str, tmp_path: Path) -> None:
    if case == "GStreamer without it" and gstreamer_available(cv2.getBuildInformation()):
        pytest.skip("this OpenCV has GStreamer")
    source, word = _bad_sources(tmp_path)[case]
    started = time.monotonic()
    done = subprocess.run(
        python_argv("-m", "activeface", "camera", "--drone", DRONE, "--source", source,
                    "--open-timeout-s", "5"),
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    elapsed_s = time.monotonic() - started
    assert done.returncode == 2, done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("activeface: error:") and word in lines[0]
    assert done.stdout == ""
    assert elapsed_s < 15  # a process start; no open timeout waited out


# -- the pieces ---------------------------------------------------------------------------------


def test_fit_frame_is_the_crop_area_resized() -> None:
    """The centre crop, each output pixel the mean of the area it covers: within a level of
    the exact integer area resize of activeface.frames (another implementation)."""
    frame = _frame_bgr(42)
    fitted = fit_frame(frame, 400, 300)
    assert fitted.shape == (300, 400, 3) and fitted.dtype == np.uint8
    exact = resize_frame(frame[:, 160:1120], 400, 300, "area")
    assert int(np.abs(fitted.astype(np.int16) - exact).max()) <= 1
    assert _near(fitted[200:, :, ::-1], COLOUR_RGB) and _index(fitted, 0, 400) == 42


def _captured(value: int) -> Captured:
    return Captured(np.full((2, 2, 3), value, np.uint8), value, float(value))


def test_the_slot_keeps_the_newest_frame_and_counts_the_replaced() -> None:
    slot = LatestFrame()
    assert slot.take(timeout_s=0.01) is None and slot.latest() is None
    assert not slot.put(_captured(1))
    assert slot.put(_captured(2))  # frame 1 was never taken
    taken = slot.take(timeout_s=0.01)
    assert taken is not None and taken.stamp_ns == 2 and slot.dropped == 1
    assert slot.take(timeout_s=0.01) is None  # taken once only
    latest = slot.latest()
    assert latest is not None and latest.stamp_ns == 2  # still the hires frame
    assert not slot.put(_captured(3)) and slot.dropped == 1


def test_the_slot_wakes_a_waiting_taker_for_a_frame_and_on_close() -> None:
    slot = LatestFrame()
    results: list[Captured | None] = []
    taker = threading.Thread(target=lambda: results.append(slot.take(timeout_s=30)))
    taker.start()
    slot.put(_captured(7))
    taker.join(timeout=10)
    assert not taker.is_alive() and results[0] is not None and results[0].stamp_ns == 7
    slot.put(_captured(8))
    slot.close()  # a frame still waiting is handed out, then nothing
    assert slot.take(timeout_s=30) is not None
    started = time.monotonic()
    assert slot.take(timeout_s=30) is None and time.monotonic() - started < 5
    assert slot.closed


def test_backoff_doubles_to_its_cap_and_resets() -> None:
    backoff = Backoff(0.5, 3.0)
    assert [backoff.next_delay_s() for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    backoff.reset()
    assert backoff.next_delay_s() == 0.5


def test_the_pacer_ticks_at_its_period_and_does_not_burst() -> None:
    pacer, stopping = Pacer(0.02), threading.Event()
    started = time.monotonic()
    for _ in range(6):
        pacer.wait(stopping)
    assert time.monotonic() - started >= 5 * 0.02 - 1e-3
    time.sleep(0.1)  # fall behind by five periods: the next tick is now, not five at once
    ticks = time.monotonic()
    pacer.wait(stopping)
    pacer.wait(stopping)
    assert time.monotonic() - ticks >= 0.02 - 1e-3


def test_sources_are_told_apart_by_their_form(tmp_path: Path) -> None:
    video = tmp_path / "v.mp4"
    video.write_bytes(b"")
    assert parse_source("0") == Source("device", 0, "V4L2 device 0")
    assert parse_source(str(video)).kind == "file"
    stream = parse_source("rtsp://user:secret@10.0.0.5:554/stream1")
    assert stream.kind == "stream" and "secret" not in stream.shown
    assert parse_source("http://cam.local/video.mjpg").kind == "stream"
    gst = parse_source("gst: v4l2src ! videoconvert ! appsink")
    assert gst == Source(
        "gstreamer", "v4l2src ! videoconvert ! appsink", "gst: v4l2src ! videoconvert ! appsink"
    )
    for bad, word in (
        ("ftp://host/v.mp4", "scheme"),
        ("gst:videotestsrc ! autovideosink", "appsink"),
        (str(tmp_path / "missing.mp4"), "no such file"),
        ("/dev/video-that-is-not-there", "no such device"),
        ("256", "0 to 255"),
    ):
        with pytest.raises(CommandError, match=word):
            parse_source(bad)


def test_gstreamer_is_read_from_the_build_information() -> None:
    assert gstreamer_available("  Video I/O:\n    GStreamer:    YES (1.20.3)\n")
    assert not gstreamer_available("  Video I/O:\n    GStreamer:    NO\n")
    assert not gstreamer_available("  Video I/O:\n    FFMPEG: YES\n")


def test_rates_follow_the_source_kind() -> None:
    file, live = Source("file", "v.mp4", "v.mp4"), Source("stream", "rtsp://x/y", "rtsp://x/y")
    assert Rates.choose(file, 25.0, None) == Rates(1 / 25.0, None)  # its own rate
    assert Rates.choose(file, 25.0, 50.0) == Rates(1 / 50.0, None)  # --fps: faster playback
    assert Rates.choose(file, None, None) == Rates(1 / 30.0, None)
    assert Rates.choose(live, 30.0, None) == Rates(None, None)  # each frame as it comes
    assert Rates.choose(live, 30.0, 10.0) == Rates(None, 1 / 10.0)  # at most 10/s
    assert Rates.choose(live, 30.0, 60.0) == Rates(None, None)
    assert Rates.choose(live, None, 10.0) == Rates(None, 1 / 10.0)


def test_options_for_another_kind_of_source_are_refused_before_anything_starts(
    tmp_path: Path,
) -> None:
    video = _write_video(tmp_path / "v.avi", 1, 10.0)
    with pytest.raises(CommandError, match="--capture-width-px, --capture-fourcc: only for a V4L2"):
        serve(CameraSettings(source=str(video), capture_width_px=640, capture_fourcc="MJPG"))
    with pytest.raises(CommandError, match="--loop: only for a video file"):
        serve(CameraSettings(source="rtsp://10.0.0.5/stream", loop=True))


def test_the_backoff_settings_must_be_in_order() -> None:
    with pytest.raises(ValidationError, match="reconnect_max_s"):
        CameraSettings(source="0", reconnect_initial_s=5.0, reconnect_max_s=1.0)
