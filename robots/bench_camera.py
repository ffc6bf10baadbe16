"""``activeface bench camera``: capture -> ``camera/rgb`` latency of ``activeface camera``.

By default a 1280x720 video file (``--frames`` at ``--fps``, mp4v) is written with OpenCV's
VideoWriter into a temporary folder; an ``activeface camera`` process reads it at its frame
rate and publishes it, and a Zenoh subscriber in this process (the camera connects to its
session over loopback TCP) takes each frame's ``stamp_ns`` from the time it arrived. With
``--source`` the camera reads that instead, until ``--frames`` frames arrived.

- ``capture_to_received_ms_p50`` / ``_p99`` / ``_max``: the frame's capture stamp (for a file:
  when the frame, read at its time, was decoded) to the subscriber's callback, the first
  ``--warmup-frames`` left out;
- ``fit_ms_p50``: of that, the crop + area resize + BGR->RGB + encoding of one source frame
  here, in this process (the policy-frame work the camera does per frame).
"""

from __future__ import annotations

import json
import tempfile
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from activeface import protocol
from activeface.errors import CommandError
from activeface.machine import describe_machine
from activeface.process import ChildProcess, free_port
from activeface.robots.settings import CameraBenchOptions
from activeface.zenoh_session import ZenohSettings, open_session

if TYPE_CHECKING:
    import zenoh

DRONE = "bench"
#: The camera process's start (Python, OpenCV, Zenoh) and its end after the file's last frame.
START_S = 60.0


def write_bench_video(
    path: Path, frames: int, fps: float, size: tuple[int, int]
) -> tuple[int, int]:
    """An mp4v video of ``frames`` frames of ``size`` (width, height) at ``fps``: a gradient,
    a moving box and the frame number (content that costs what a real picture does to decode).
    Returns the size written."""
    import cv2

    width, height = size
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise CommandError(f"OpenCV cannot write an mp4v video to {path}")
    ramp = np.linspace(0, 255, width, dtype=np.uint8)
    base = np.dstack([np.tile(ramp, (height, 1))] * 3)
    base[..., 1] = np.linspace(0, 255, height, dtype=np.uint8)[:, None]
    box = max(8, height // 6)
    for index in range(frames):
        frame = base.copy()
        x = index * 7 % max(1, width - box)
        frame[height // 3 : height // 3 + box, x : x + box] = (40, 200, 240)
        cv2.putText(
            frame, f"{index:05d}", (20, height - 20), cv2.FONT_HERSHEY_SIMPLEX, height / 240,
            (255, 255, 255), 2,
        )  # fmt: skip
        writer.write(frame)
    writer.release()
    return width, height


def fit_ms_p50(image: NDArray[np.uint8], width_px: int, height_px: int, runs: int = 50) -> float:
    """Median ms of the camera's per-frame policy work on ``image`` (BGR): fit, RGB, encode."""
    from activeface.robots.camera import policy_frame

    times_ms = []
    for frame_id in range(runs + 1):
        started = time.perf_counter()
        protocol.encode_frame(policy_frame(image, width_px, height_px), frame_id, 0)
        times_ms.append((time.perf_counter() - started) * 1000)
    return float(np.median(times_ms[1:]))  # the first builds the resize's cached matrices


class _Arrivals:
    """Each camera/rgb frame's arrival: (frame_id, arrival - stamp in ms, width, height)."""

    def __init__(self, wanted: int) -> None:
        self.frames: list[tuple[int, float, int, int]] = []
        self.enough = threading.Event()
        self._wanted = wanted

    def on_sample(self, sample: zenoh.Sample) -> None:
        arrived_ns = time.time_ns()
        attachment = sample.attachment.to_bytes() if sample.attachment else None
        info = protocol.decode_json(protocol.FrameInfo, attachment)
        latency_ms = (arrived_ns - info.stamp_ns) / 1e6
        self.frames.append((info.frame_id, latency_ms, info.width, info.height))
        if len(self.frames) >= self._wanted:
            self.enough.set()


def camera_summary(log_path: Path) -> dict[str, int]:
    """The summary ``activeface camera`` printed last in its log (``log_path``); a
    :class:`CommandError` when it printed none."""
    for line in reversed(log_path.read_text().splitlines()):
        if line.startswith('{"camera"'):
            summary: dict[str, int] = json.loads(line)["camera"]
            return summary
    raise CommandError(f"the camera printed no summary; see {log_path}")


def _source_frame(source: str) -> NDArray[np.uint8]:
    """One frame of ``source`` for :func:`fit_ms_p50` (a file or a stream OpenCV opens)."""
    from activeface.robots.camera import first_frame, open_capture, parse_source
    from activeface.robots.settings import CameraSettings

    parsed = parse_source(source)
    capture = open_capture(parsed, CameraSettings(source=source))
    try:
        return first_frame(capture, parsed)
    finally:
        capture.release()


def run_camera_benchmark(options: CameraBenchOptions) -> dict[str, Any]:
    """The report (module docstring); runs ``activeface camera`` once."""
    with tempfile.TemporaryDirectory(prefix="activeface-bench-camera-") as tmp:
        folder = Path(tmp)
        if options.source is None:
            source = str(folder / "bench.mp4")
            write_bench_video(Path(source), options.frames, options.fps, options.size)
        else:
            source = options.source
        frame = _source_frame(source)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        arrivals = _Arrivals(options.frames)
        log_path = folder / "camera.log"
        camera = ChildProcess(
            ["camera", "--drone", DRONE, "--source", source, "--zenoh-connect", endpoint],
            log_path,
        )
        with open_session(ZenohSettings(zenoh_listen=[endpoint])) as session:
            subscriber = session.declare_subscriber(
                protocol.key(DRONE, protocol.CAMERA_RGB), arrivals.on_sample
            )
            with camera:
                deadline = time.monotonic() + START_S + options.frames / options.fps * 2
                while camera.returncode is None and not arrivals.enough.is_set():
                    if time.monotonic() > deadline:
                        raise CommandError(f"the camera ran past its time; see {log_path}")
                    arrivals.enough.wait(0.2)
                camera.stop(grace_s=20)
            del subscriber
            if camera.returncode != 0:
                raise CommandError(f"the camera exited with {camera.returncode}: {log_path}")
            summary = camera_summary(log_path)
    return _report(options, source, frame, arrivals, summary)


def _report(
    options: CameraBenchOptions,
    source: str,
    frame: NDArray[np.uint8],
    arrivals: _Arrivals,
    summary: dict[str, int],
) -> dict[str, Any]:
    timed = arrivals.frames[options.warmup_frames :]
    if not timed:
        raise CommandError(f"{len(arrivals.frames)} frames arrived, not more than --warmup-frames")
    latencies_ms = np.array([latency for _, latency, _, _ in timed])
    _, _, width, height = timed[0]
    return {
        "source": "written mp4v file" if options.source is None else source,
        "source_size": f"{frame.shape[1]}x{frame.shape[0]}",
        "policy_size": f"{width}x{height}",
        "fps": options.fps if options.source is None else None,
        "frames_received": len(arrivals.frames),
        "frames_timed": len(timed),
        "captured": summary["captured"],
        "published": summary["published"],
        "dropped": summary["dropped"],
        "capture_to_received_ms_p50": round(float(np.percentile(latencies_ms, 50)), 3),
        "capture_to_received_ms_p99": round(float(np.percentile(latencies_ms, 99)), 3),
        "capture_to_received_ms_max": round(float(latencies_ms.max()), 3),
        "fit_ms_p50": round(fit_ms_p50(frame, width, height), 3),
        "machine": describe_machine(),
    }
