"""A server that refuses the edge's key (401/403): a real ``activeface edge`` process over Zenoh
against a real server process. The edge keeps flying (every frame is commanded), uploads at
most once per backoff period, says so once per change, counts each refusal in its metrics, and
recognises again as soon as the right key is in its key file, without a restart."""

from __future__ import annotations

import json
import os
import queue
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh

from activeface import protocol
from activeface.cli import main
from activeface.client.http import RecognitionClient, ServiceError
from activeface.client.refusals import KeyFileWatch, KeyRefusals
from activeface.client.settings import EdgeSettings
from activeface.process import ChildProcess, ServerProcess, free_port
from activeface.protocol import Command, RecognitionEvent
from activeface.samples import framed, load_photo, to_array
from activeface.zenoh_session import ZenohSettings, open_session

pytestmark = pytest.mark.integration

DRONE = "kr1"
BACKOFF_S = 0.5
BACKOFF_MAX_S = 1.0
REFUSED_S = 6.0
"""How long the test flies with the wrong key."""
START_S = 90.0
REFUSAL_LINE = "refuses this edge's key"


@pytest.fixture()
def recognition_server(tmp_path: Path, api_key: str) -> Iterator[tuple[ServerProcess, str]]:
    """A server with grace enrolled, and a recognize key made with ``activeface keys add``."""
    data_dir = tmp_path / "server"
    with ServerProcess(
        data_dir, extra_args=["--detector", "hog"], env={"ACTIVEFACE_API_KEY": api_key}
    ) as server:
        with RecognitionClient(server.url, api_key=api_key) as client:
            client.enroll("grace", [to_array(load_photo("grace_hopper"))])
        recognize_key = _keys_add(data_dir / "keys.json", "drone-kr1")
        yield server, recognize_key


def _keys_add(keys_path: Path, name: str) -> str:
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["keys", "add", "--name", name, "--scope", "recognize",
                     "--keys-file", str(keys_path)]) == 0  # fmt: skip
    return out.getvalue().strip()


class _Flying:
    """The drone's side: frames at ~20 Hz from a thread, every command and recognition kept."""

    def __init__(self, session: zenoh.Session) -> None:
        self._rgb = session.declare_publisher(protocol.key(DRONE, protocol.CAMERA_RGB))
        self.commands: list[Command] = []
        self.events: queue.Queue[RecognitionEvent] = queue.Queue()
        self._subscribers = [
            session.declare_subscriber(
                protocol.key(DRONE, protocol.CMD),
                lambda s: self.commands.append(protocol.decode_json(Command, s.payload.to_bytes())),
            ),
            session.declare_subscriber(
                protocol.key(DRONE, protocol.RECOGNITION),
                lambda s: self.events.put(
                    protocol.decode_json(RecognitionEvent, s.payload.to_bytes())
                ),
            ),
        ]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._fly, daemon=True)
        self._frame = to_array(framed(load_photo("grace_hopper"), 400, 300))

    def _fly(self) -> None:
        frame_id = 0
        while not self._stop.wait(0.05):
            frame_id += 1
            payload, attachment = protocol.encode_frame(self._frame, frame_id, 0, 7)
            self._rgb.put(payload, attachment=attachment)

    def __enter__(self) -> _Flying:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def _server_count(server: ServerProcess, api_key: str, pattern: str) -> float:
    """The sum of the server's series whose line matches ``pattern``."""
    text = httpx.get(f"{server.url}/metrics", headers={"X-API-Key": api_key}, timeout=10).text
    return sum(
        float(line.rsplit(" ", 1)[1])
        for line in text.splitlines()
        if not line.startswith("#") and re.search(pattern, line)
    )


def _uploads(server: ServerProcess, api_key: str) -> float:
    return _server_count(
        server, api_key, r'^activeface_http_requests_total\{.*route="/v1/identify"'
    )


def _readiness_reads(server: ServerProcess, api_key: str) -> float:
    return _server_count(server, api_key, r'^activeface_http_requests_total\{.*route="/readyz"')


def _edge_refusals(metrics_port: int) -> float:
    text = httpx.get(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).text
    found = re.findall(r'^activeface_edge_key_refusals_total\{code="wrong_api_key"\} (\S+)$',
                       text, re.M)  # fmt: skip
    return float(found[0]) if found else 0.0


def _wait(condition: object, what: str, timeout_s: float, edge: ChildProcess) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():  # type: ignore[operator]
        assert edge.returncode is None, f"the edge exited; see {edge.log_path}"
        assert time.monotonic() < deadline, f"no {what} within {timeout_s} s; see {edge.log_path}"
        time.sleep(0.1)


def test_a_refused_key_stops_the_uploads_until_the_key_file_holds_the_right_key(
    recognition_server: tuple[ServerProcess, str], api_key: str, tmp_path: Path
) -> None:
    server, right_key = recognition_server
    key_file = tmp_path / "edge" / "api_key"
    key_file.parent.mkdir()
    key_file.write_text("a-key-nobody-holds\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    metrics_port = free_port()
    summary_path = tmp_path / "missions.jsonl"
    edge = ChildProcess(
        ["edge", "--drone", DRONE, "--controller", "static", "--max-steps", "1000000",
         "--missions", "1", "--server", server.url, "--api-key-file", str(key_file),
         "--zenoh-connect", endpoint, "--metrics-port", str(metrics_port),
         "--summary", str(summary_path), "--target-confidence", "1.0"],
        tmp_path / "edge.log",
        env={"ACTIVEFACE_API_KEY": "", "ACTIVEFACE_HTTP_RETRIES": "0",
             "ACTIVEFACE_REFUSAL_BACKOFF_S": str(BACKOFF_S),
             "ACTIVEFACE_REFUSAL_BACKOFF_MAX_S": str(BACKOFF_MAX_S)},
    )  # fmt: skip
    readiness_before = _readiness_reads(server, api_key)
    with open_session(ZenohSettings(zenoh_listen=[endpoint])) as session, edge:
        with _Flying(session) as drone:
            _wait(lambda: len(drone.commands) >= 5, "commands", START_S, edge)
            uploads_0 = _uploads(server, api_key)
            commands_0 = len(drone.commands)
            time.sleep(REFUSED_S)
            uploads = _uploads(server, api_key) - uploads_0
            commands = len(drone.commands) - commands_0
            refusals = _edge_refusals(metrics_port)
            # The mission flies on: every frame is commanded (~20 a second), each a hover.
            assert commands >= REFUSED_S * 5, commands
            # At most one upload per backoff period: at the ceiling here (1 s) after the first.
            assert 1 <= uploads <= REFUSED_S / BACKOFF_MAX_S + 1, uploads
            assert refusals >= uploads  # each refused upload counted (and the start check)
            # The limits are read once: a refused key is no reason to ask /readyz again.
            assert _readiness_reads(server, api_key) - readiness_before <= 1
            log = edge.log_path.read_text()
            assert log.count(REFUSAL_LINE) == 1, log  # once, not per refusal
            # The right key into the key file: recognition resumes without a restart.
            replacement = key_file.with_suffix(".new")
            replacement.write_text(right_key + "\n")
            os.replace(replacement, key_file)
            changed_at = time.monotonic()
            deadline = changed_at + 20
            while True:
                assert time.monotonic() < deadline, f"no recognition; see {edge.log_path}"
                try:
                    event = drone.events.get(timeout=1)
                except queue.Empty:
                    continue
                if event.identity == "grace":
                    break
            resumed_s = time.monotonic() - changed_at
        edge.stop(grace_s=20)
    assert edge.returncode == 0, f"see {edge.log_path}"
    log = edge.log_path.read_text()
    assert log.count(REFUSAL_LINE) == 1
    assert log.count("accepts this edge's key again") == 1
    summary = json.loads(summary_path.read_text().splitlines()[0])
    assert summary["end_reason"] == "stopped"
    assert summary["key_refusals"] >= 1 and summary["service_outages"] == 0
    assert summary["request_errors"] == 0 and summary["recognitions_skipped"] > 0
    # Recognition came back with the next stay after the change: no backoff waited out.
    assert resumed_s < 5, resumed_s
    print(
        f"refused for {REFUSED_S} s: {uploads:.0f} uploads, {commands} commands, "
        f"{refusals:.0f} refusals counted; recognised {resumed_s:.2f} s after the key change"
    )


# -- the backoff itself, on a fake clock ---------------------------------------------------------


class _FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_trials_of_a_refused_key_double_up_to_the_ceiling_one_a_minute_by_default() -> None:
    defaults = EdgeSettings()
    assert defaults.refusal_backoff_max_s <= 60
    clock = _FakeClock()
    refusals = KeyRefusals(defaults.refusal_backoff_s, defaults.refusal_backoff_max_s, clock=clock)
    refused = ServiceError(403, "wrong_api_key", "the API key is not valid")
    assert refusals.allow()
    refusals.note_refusal(refused, "POST /v1/identify")
    trials: list[float] = []
    while clock.now < 3600:  # an hour of stays, ten a second
        clock.now += 0.1
        if refusals.allow():
            trials.append(clock.now)
            refusals.note_refusal(refused, "POST /v1/identify")
    gaps = np.diff(trials)
    assert gaps[0] == pytest.approx(2 * defaults.refusal_backoff_s, abs=0.11)  # doubling
    assert gaps.min() >= defaults.refusal_backoff_s
    assert (gaps[-10:] >= 60 - 0.11).all() and len(trials) <= 65  # <= one a minute at the ceiling
    refusals.note_accepted()
    assert refusals.allow() and refusals.allow()  # accepted: no waiting any more


def test_a_changed_key_file_ends_the_wait_at_once(tmp_path: Path) -> None:
    key_file = tmp_path / "api_key"
    key_file.write_text("old\n")
    used: list[str] = []
    clock = _FakeClock()
    refusals = KeyRefusals(5.0, 60.0, KeyFileWatch(key_file), used.append, clock=clock)
    refusals.note_refusal(ServiceError(401, "missing_api_key", "no key"), "GET /v1/access")
    assert not refusals.allow()
    key_file.write_text("new-key\n")
    assert refusals.allow() and used == ["new-key"]  # at once, the backoff not waited out
    refusals.note_refusal(ServiceError(403, "wrong_api_key", "not valid"), "POST /v1/identify")
    key_file.unlink()  # gone: the key read before stays in use, and the backoff holds
    assert not refusals.allow() and used == ["new-key"]
    clock.now += 10.0
    assert refusals.allow()  # the backoff's trial


def test_detect_calls_and_the_dashboard_feed_wait_for_a_refused_key_too() -> None:
    """The rule controllers' per-frame detect and the telemetry thread share the edge's
    refusals: after a 403 neither asks again until the backoff's trial."""
    from activeface.client.edge import HiresCamera, build_controller
    from activeface.client.telemetry import TelemetryPoster

    asked: list[str] = []

    def fake_service(request: httpx.Request) -> httpx.Response:
        asked.append(request.url.path)
        return httpx.Response(
            403, json={"error": {"code": "wrong_api_key", "message": "the API key is not valid"}}
        )

    clock = _FakeClock()
    counted: list[str] = []
    refusals = KeyRefusals(5.0, 60.0, counted=counted.append, clock=clock)
    transport = httpx.MockTransport(fake_service)
    settings = EdgeSettings(controller="rule", setup=2)
    with RecognitionClient("http://fake", transport=transport, retries=0) as client:
        # A camera without a session: the policy frame stands in for the recognition camera's.
        controller = build_controller(settings, client, refusals, HiresCamera(settings))
        frame = np.zeros((300, 400, 3), np.uint8)
        for _ in range(20):  # twenty frames: one detect, refused; the rest search blind
            controller.decide(frame)
        assert asked == ["/v1/detect"] and counted == ["wrong_api_key"]
        poster = TelemetryPoster(client, DRONE, refusals)
        poster.command(1, "stay", 1.0, 2.0, frame)
        poster.flush()
        assert asked == ["/v1/detect"] and poster.failed == 1  # dropped, not posted
        clock.now += 5.0
        poster.command(2, "stay", 1.0, 2.0, frame)
        poster.flush()  # the backoff's one trial
        assert asked == ["/v1/detect", "/v1/telemetry"] and counted == ["wrong_api_key"] * 2
