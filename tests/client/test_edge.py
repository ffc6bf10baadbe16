"""The edge process against real Zenoh sessions and a real recognition server process."""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh
from prometheus_checks import check_exposition, histogram_sum_count
from prometheus_client import generate_latest

from activeface import protocol
from activeface.client.controllers import StaticController
from activeface.client.edge import EdgeNode
from activeface.client.http import RecognitionClient
from activeface.client.settings import EdgeSettings
from activeface.process import ServerProcess, free_port
from activeface.protocol import Command, RecognitionEvent
from activeface.samples import framed, load_photo, to_array
from activeface.zenoh_session import ZenohSettings, open_session

pytestmark = pytest.mark.integration

DRONE = "e1"


@pytest.fixture()
def hopper_server(tmp_path: Path, api_key: str) -> Iterator[ServerProcess]:
    with ServerProcess(
        tmp_path / "server",
        port=free_port(),
        extra_args=["--detector", "hog"],
        env={"ACTIVEFACE_API_KEY": api_key},
    ) as server:
        with RecognitionClient(server.url, api_key=api_key) as client:
            client.enroll("grace", [to_array(load_photo("grace_hopper"))])
        yield server


class _Drone:
    """The test's stand-in for a drone: publishes frames, collects commands and recognitions."""

    def __init__(self, session: zenoh.Session) -> None:
        self.rgb = session.declare_publisher(protocol.key(DRONE, protocol.CAMERA_RGB))
        self.commands: queue.Queue[Command] = queue.Queue()
        self.events: queue.Queue[RecognitionEvent] = queue.Queue()
        self._subscribers = [
            session.declare_subscriber(
                protocol.key(DRONE, protocol.CMD),
                lambda s: self.commands.put(protocol.decode_json(Command, s.payload.to_bytes())),
            ),
            session.declare_subscriber(
                protocol.key(DRONE, protocol.RECOGNITION),
                lambda s: self.events.put(
                    protocol.decode_json(RecognitionEvent, s.payload.to_bytes())
                ),
            ),
        ]

    def send(self, image: np.ndarray, frame_id: int) -> Command:
        """Publish a frame until a command comes (the edge may still be subscribing)."""
        payload, attachment = protocol.encode_frame(image, frame_id, 0)
        for _ in range(30):
            self.rgb.put(payload, attachment=attachment)
            try:
                return self.commands.get(timeout=1)
            except queue.Empty:
                continue
        raise AssertionError(f"no command for frame {frame_id}")

    def last_event(self) -> RecognitionEvent:
        return self.events.get(timeout=30)

    def serve_hires(self, session: zenoh.Session, image: np.ndarray) -> zenoh.Queryable[None]:
        """Answer the edge's ``camera/hires`` queries with ``image`` (keep the handle alive)."""
        payload, attachment = protocol.encode_frame(image, 0, 0)

        def reply(query: zenoh.Query) -> None:
            try:
                query.reply(query.key_expr, payload, attachment=attachment)
            finally:
                query.drop()  # type: ignore[no-untyped-call]

        return session.declare_queryable(protocol.key(DRONE, protocol.CAMERA_HIRES), reply)


@contextmanager
def _running_edge(
    server_url: str,
    api_key: str,
    breaker_reset_s: float = 0.3,
    hires: np.ndarray | None = None,
    hires_timeout_s: float = 1.0,
    http_timeout_s: float = 5.0,
    serve_hires: Callable[[_Drone, zenoh.Session], object] | None = None,
) -> Iterator[tuple[EdgeNode, _Drone]]:
    """A static-controller edge loop in a thread against ``server_url``, and the test's drone
    peered with it (answering camera/hires with ``hires``, or as ``serve_hires`` declares);
    the loop is stopped (its summaries written) on exit."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = EdgeSettings(
        drone=DRONE, controller="static", target_confidence=1.0, max_steps=10_000,
        http_retries=0, http_timeout_s=http_timeout_s, breaker_failures=1,
        breaker_reset_s=breaker_reset_s, hires_timeout_s=hires_timeout_s,
        zenoh_connect=[endpoint],
        # Not what these tests are about (the process test below is): a server restart on a
        # busy machine must not end the mission.
        frame_timeout_s=300.0,
    )  # fmt: skip
    with RecognitionClient(
        server_url, api_key=api_key, timeout_s=http_timeout_s, retries=0
    ) as client:
        node = EdgeNode(settings, StaticController(), client)
        with open_session(ZenohSettings(zenoh_listen=[endpoint])) as drone_session:
            drone = _Drone(drone_session)
            queryable = None if hires is None else drone.serve_hires(drone_session, hires)
            if serve_hires is not None:
                queryable = serve_hires(drone, drone_session)
            with open_session(settings) as edge_session:
                thread = threading.Thread(target=node.run, args=(edge_session,), daemon=True)
                thread.start()
                try:
                    yield node, drone
                finally:
                    node.stop()
                    thread.join(timeout=30)
                    del queryable


@pytest.fixture()
def edge_and_drone(hopper_server: ServerProcess, api_key: str) -> Iterator[tuple[EdgeNode, _Drone]]:
    with _running_edge(hopper_server.url, api_key) as running:
        yield running


def _frame() -> np.ndarray:
    return to_array(framed(load_photo("grace_hopper"), 400, 300))


def test_a_frame_gets_a_command_for_its_frame_id_and_a_recognition(
    edge_and_drone: tuple[EdgeNode, _Drone],
) -> None:
    node, drone = edge_and_drone
    command = drone.send(_frame(), frame_id=41)
    assert (command.frame_id, command.action, command.action_name) == (41, 0, "stay")
    event = drone.last_event()
    assert event.frame_id == 41 and event.identity == "grace" and event.confidence > 0.3
    # The edge's metrics: in seconds (the round trip it observed is the event's, / 1000).
    families = check_exposition(generate_latest(node.metrics.registry).decode(), "edge")
    total_s, count = histogram_sum_count(families["activeface_edge_recognition_seconds"])
    assert count == 1 and total_s == pytest.approx(event.latency_ms / 1000, abs=1e-6)
    assert histogram_sum_count(families["activeface_edge_policy_seconds"])[1] == 1


def test_malformed_frames_are_counted_and_dropped(edge_and_drone: tuple[EdgeNode, _Drone]) -> None:
    node, drone = edge_and_drone
    assert drone.send(_frame(), frame_id=1).frame_id == 1  # the edge is subscribed now
    drone.rgb.put(b"\x00" * 100, attachment=b'{"frame_id": 1, "width": 400, "height": 300, '
                  b'"stamp_ns": 0}')  # fmt: skip
    drone.rgb.put(b"\x00" * 12, attachment=b"not json")
    drone.rgb.put(b"\x00" * 12)
    assert drone.send(_frame(), frame_id=2).frame_id == 2
    assert node.slot.malformed == 3


def test_the_edge_survives_a_server_restart_and_recovers(
    edge_and_drone: tuple[EdgeNode, _Drone], hopper_server: ServerProcess
) -> None:
    node, drone = edge_and_drone
    assert drone.send(_frame(), 1).frame_id == 1
    assert drone.last_event().identity == "grace"
    hopper_server.stop()
    for frame_id in range(2, 6):  # still commanding (hovering) while the service is down
        assert drone.send(_frame(), frame_id).frame_id == frame_id
    assert drone.last_event().error is not None
    hopper_server.start()
    for frame_id in range(6, 200):
        drone.send(_frame(), frame_id)
        try:
            event = drone.events.get(timeout=2)
        except queue.Empty:
            continue
        if event.identity == "grace":
            break
    else:
        pytest.fail("the edge did not recover after the server came back")
    assert not node.breaker.open


SHIPPED_POLICY = Path(__file__).resolve().parents[2] / "models" / "policy-setup1.onnx"


def test_the_shipped_policy_commands_frames_of_any_size() -> None:
    from activeface.client.controllers import OnnxPolicy, PolicyController

    policy = OnnxPolicy(SHIPPED_POLICY)
    controller = PolicyController(policy)
    for width_px, height_px in ((400, 300), (160, 120), (1024, 768)):
        frame = to_array(framed(load_photo("grace_hopper"), width_px, height_px))
        decision = controller.decide(frame)
        assert len(decision.probs) == len(policy.actions) == 3
        assert sum(decision.probs) == pytest.approx(1.0, abs=1e-4)
        assert decision.action in policy.actions
    int8 = OnnxPolicy(SHIPPED_POLICY.with_suffix(".int8.onnx"))
    assert int8.input_size == policy.input_size


def test_the_edge_refuses_a_policy_that_is_not_its_cards(tmp_path: Path) -> None:
    import shutil
    import subprocess

    from activeface.process import python_argv

    for name in ("policy-setup1.onnx", "policy-setup1.int8.onnx", "policy-setup1.json"):
        shutil.copy(SHIPPED_POLICY.parent / name, tmp_path / name)
    policy = tmp_path / "policy-setup1.int8.onnx"
    tampered = bytearray(policy.read_bytes())
    tampered[len(tampered) // 2] ^= 0xFF
    policy.write_bytes(bytes(tampered))
    result = subprocess.run(
        python_argv("-m", "activeface", "edge", "--drone", "d1", "--controller",
                    "policy", "--policy", str(policy), "--server", "http://127.0.0.1:9"),
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert "does not match its model card" in result.stderr
    assert "Traceback" not in result.stderr


def test_a_repeated_frame_id_is_answered_again_but_not_recognized_again(
    edge_and_drone: tuple[EdgeNode, _Drone],
) -> None:
    node, drone = edge_and_drone
    assert drone.send(_frame(), frame_id=5).frame_id == 5
    assert drone.last_event().frame_id == 5
    payload, attachment = protocol.encode_frame(_frame(), 5, 0)
    drone.rgb.put(payload, attachment=attachment)  # e.g. a lockstep drone that lost the command
    again = drone.commands.get(timeout=10)
    assert (again.frame_id, again.action_name) == (5, "stay")
    with pytest.raises(queue.Empty):
        drone.events.get(timeout=1.0)  # the service was not asked again
    assert node.slot.repeated >= 1
    assert drone.send(_frame(), frame_id=6).frame_id == 6  # the next frame goes on as before
    assert drone.last_event().frame_id == 6


def test_frame_ids_of_a_new_drone_run_are_not_repeats() -> None:
    from activeface.client.edge import FrameSlot

    slot = FrameSlot()
    image = np.zeros((30, 40, 3), np.uint8)
    for run_id, frame_id, fresh in (
        (7, 3, True), (7, 3, False), (7, 2, False), (7, 4, True),
        (8, 0, True),  # the drone restarted: a new run
        (0, 5, True), (0, 5, False), (0, 0, True),  # no run ids: frame 0 starts a run
    ):  # fmt: skip
        slot.put_sample(*protocol.encode_frame(image, frame_id, 0, run_id))
        taken = slot.take(0.01)
        assert (taken is not None) == fresh, (run_id, frame_id)
    assert slot.repeated == 3


def test_a_request_the_service_refuses_is_not_an_outage(tmp_path: Path, api_key: str) -> None:
    """The service restarts with a lower pixel limit than the edge read from it: the next
    recognition is a 413, which costs that recognition, not the breaker; the edge reads the
    limits again and the one after fits."""
    port = free_port()
    env = {"ACTIVEFACE_API_KEY": api_key}
    args = ["--detector", "hog"]
    first = ServerProcess(tmp_path / "server", port=port, extra_args=args, env=env).start()
    try:
        with _running_edge(first.url, api_key, breaker_reset_s=30.0) as (node, drone):
            assert drone.send(_frame(), 1).frame_id == 1
            assert drone.last_event().error is None  # limits read: 40 MP
            first.stop()
            lower = {**env, "ACTIVEFACE_MAX_PIXELS": "50000"}  # below the 400x300 frames
            with ServerProcess(tmp_path / "server", port=port, extra_args=args, env=lower):
                assert drone.send(_frame(), 2).frame_id == 2
                refused = drone.last_event()
                assert refused.error is not None and "413" in refused.error
                assert not node.breaker.open
                assert drone.send(_frame(), 3).frame_id == 3
                assert drone.last_event().error is None  # sent scaled to 50,000 px
    finally:
        first.stop()
    summary = node.summaries[0]
    assert (summary.request_errors, summary.service_outages) == (1, 0)


def test_a_frame_declaring_too_many_pixels_is_dropped_before_decoding(
    edge_and_drone: tuple[EdgeNode, _Drone],
) -> None:
    import io

    from PIL import Image

    node, drone = edge_and_drone
    assert drone.send(_frame(), frame_id=1).frame_id == 1
    buffer = io.BytesIO()
    Image.new("RGB", (16, 16)).save(buffer, format="JPEG")
    jpeg = bytearray(buffer.getvalue())
    sof = jpeg.index(b"\xff\xc0")
    jpeg[sof + 5 : sof + 9] = (12000).to_bytes(2, "big") * 2  # the header claims 12000x12000
    info = protocol.FrameInfo(frame_id=2, width=12000, height=12000, encoding="jpeg", stamp_ns=0)
    drone.rgb.put(bytes(jpeg), attachment=info.to_json_bytes())
    assert drone.send(_frame(), frame_id=3).frame_id == 3
    assert node.slot.malformed == 1


def test_a_4k_hires_frame_is_fitted_to_the_service_limits_and_recognized(
    tmp_path: Path, api_key: str
) -> None:
    """A 3840x2160 hires frame (25 MB of RGB8, 8.3 MP) against a service accepting 4 MP and
    10 MB: the edge scales and encodes it to fit, so it is recognised and nothing is refused."""
    with ServerProcess(
        tmp_path / "server", port=free_port(), extra_args=["--detector", "hog"],
        env={"ACTIVEFACE_API_KEY": api_key, "ACTIVEFACE_MAX_PIXELS": "4000000"},
    ) as server:  # fmt: skip
        with RecognitionClient(server.url, api_key=api_key) as client:
            client.enroll("grace", [to_array(load_photo("grace_hopper"))])
        hires = to_array(framed(load_photo("grace_hopper"), 3840, 2160))
        with _running_edge(server.url, api_key, breaker_reset_s=30.0, hires=hires) as (
            node,
            drone,
        ):
            assert drone.send(_frame(), frame_id=1).frame_id == 1
            event = drone.last_event()
            assert event.error is None and event.identity == "grace", event
            assert not node.breaker.open
    summary = node.summaries[0]
    assert (summary.request_errors, summary.service_outages) == (0, 0)


def test_an_edge_process_drops_bombs_without_memory_or_latency_cost(tmp_path: Path) -> None:
    """``activeface edge`` as users run it: a JPEG declaring 12000x12000 and a 50 MB frame are
    dropped and counted before decoding; the process stays under 500 MB and the next frames are
    commanded as fast as before (no server: recognitions just fail over to hovering)."""
    import io
    import json
    import time

    from PIL import Image

    from activeface.process import ChildProcess

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    summary_path = tmp_path / "summary.jsonl"
    edge = ChildProcess(
        [
            "edge", "--drone", DRONE, "--controller", "static", "--max-steps", "3",
            "--missions", "1", "--server", f"http://127.0.0.1:{free_port()}",
            "--summary", str(summary_path), "--zenoh-connect", endpoint,
        ],
        tmp_path / "edge.log",
        # One failed recognition opens the breaker for the test: the loop is then idle when
        # each frame arrives, and the latency is the frame's own.
        env={"ACTIVEFACE_HTTP_RETRIES": "0", "ACTIVEFACE_BREAKER_FAILURES": "1",
             "ACTIVEFACE_BREAKER_RESET_S": "600"},
    )  # fmt: skip
    buffer = io.BytesIO()
    Image.new("RGB", (16, 16)).save(buffer, format="JPEG")
    bomb = bytearray(buffer.getvalue())
    sof = bomb.index(b"\xff\xc0")
    bomb[sof + 5 : sof + 9] = (12000).to_bytes(2, "big") * 2  # the header claims 12000x12000
    with open_session(ZenohSettings(zenoh_listen=[endpoint])) as drone_session, edge:
        drone = _Drone(drone_session)
        assert drone.send(_frame(), frame_id=1).frame_id == 1
        time.sleep(0.5)  # its recognition fails (no server) and opens the breaker
        # Blocking congestion control: Zenoh would drop a 50 MB sample rather than queue it.
        bulk = drone_session.declare_publisher(
            protocol.key(DRONE, protocol.CAMERA_RGB),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        declared = protocol.FrameInfo(frame_id=2, width=16, height=16, encoding="jpeg", stamp_ns=0)
        bulk.put(bytes(bomb), attachment=declared.to_json_bytes())
        huge = protocol.FrameInfo(frame_id=3, width=400, height=300, stamp_ns=0)
        bulk.put(bytes(50 * 1024 * 1024), attachment=huge.to_json_bytes())
        time.sleep(1.0)  # both delivered and dropped before the next frame
        assert drone.send(_frame(), frame_id=4).frame_id == 4
        assert drone.send(_frame(), frame_id=5).frame_id == 5
        assert edge.wait(timeout_s=60) == 0
    summary = json.loads(summary_path.read_text().splitlines()[0])
    assert summary["frames_malformed"] == 2 and summary["steps"] == 3
    assert summary["peak_rss_mb"] <= 500, summary
    # Decoding either bomb would hold the loop for seconds; 50 ms leaves room for a loaded
    # machine (the Pythons' test runs share two cores) without letting such a stall through.
    assert summary["frame_to_cmd_ms_p99"] <= 50, summary


def test_only_requests_the_service_refuses_are_request_errors() -> None:
    """413 and 422 say "not this request": never an outage; 429 and 5xx say "not now"."""
    from activeface.client.edge import _refused

    assert all(_refused(status) for status in (400, 408, 413, 415, 422, 431))
    assert not any(_refused(status) for status in (200, 429, 500, 502, 503, 504))


# -- the edge's timeouts: each waited out, and what follows ----------------------------------


def test_an_edge_without_frames_gives_up_after_frame_timeout_and_exits_3(tmp_path: Path) -> None:
    """No drone at all: with ``--frame-timeout-s 2 --missions 1`` the mission is given up
    after 2 s, its summary names the reason, and the process exits 3 (within 20 s of its start:
    it does not hang on shutdown; its start alone takes seconds on a busy machine)."""
    import json
    import subprocess
    import time

    from activeface.client.edge import NO_FRAMES_EXIT_CODE
    from activeface.process import python_argv

    summary_path = tmp_path / "missions.jsonl"
    started = time.monotonic()
    done = subprocess.run(
        python_argv("-m", "activeface", "edge", "--drone", DRONE, "--controller", "static",
                    "--frame-timeout-s", "2", "--missions", "1",
                    "--server", f"http://127.0.0.1:{free_port()}", "--summary", str(summary_path),
                    "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"),
        capture_output=True, text=True, timeout=60,
        env={**os.environ, "ACTIVEFACE_API_KEY": "", "ACTIVEFACE_DATA_DIR": str(tmp_path)},
    )  # fmt: skip
    elapsed_s = time.monotonic() - started
    assert done.returncode == NO_FRAMES_EXIT_CODE == 3, done.stderr
    (summary,) = json.loads(done.stdout)["missions"]
    assert summary["end_reason"] == "frame_timeout" and summary["steps"] == 0
    assert 2.0 <= summary["wall_s"] < 3.0, summary
    assert json.loads(summary_path.read_text()) == summary
    assert "mission 0 given up" in done.stderr and "Traceback" not in done.stderr
    print(f"edge without frames: exit {done.returncode} after {elapsed_s:.2f} s "
          f"(mission {summary['wall_s']} s)")  # fmt: skip
    assert elapsed_s < 20.0, elapsed_s


def test_a_hires_query_nobody_answers_falls_back_to_the_frame_after_hires_timeout(
    hopper_server: ServerProcess, api_key: str
) -> None:
    """The drone's camera/hires queryable takes each query and never replies: the edge waits
    ``hires_timeout_s`` for it, then recognises the policy frame instead."""
    held: list[zenoh.Query] = []

    def never_reply(drone: _Drone, session: zenoh.Session) -> object:
        return session.declare_queryable(protocol.key(DRONE, protocol.CAMERA_HIRES), held.append)

    with _running_edge(
        hopper_server.url, api_key, hires_timeout_s=1.5, serve_hires=never_reply
    ) as (_, drone):
        assert drone.send(_frame(), frame_id=1).frame_id == 1
        event = drone.last_event()
    assert held, "the edge asked for no hires frame"
    assert event.error is None and event.identity == "grace", event  # from the policy frame
    assert 1500 <= event.latency_ms < 1500 + 3000, event.latency_ms


def test_a_service_that_never_answers_is_an_outage_after_http_timeout(api_key: str) -> None:
    """A service that takes the connection and never answers: each request ends after
    ``http_timeout_s``; the recognition is an outage (the breaker opens) and the mission goes
    on hovering."""
    from silent_server import SilentServer

    silent = SilentServer()
    with (
        silent,
        _running_edge(silent.url, api_key, breaker_reset_s=600, http_timeout_s=1.0) as (
            node,
            drone,
        ),
    ):
        assert drone.send(_frame(), frame_id=1).frame_id == 1
        event = drone.last_event()
        assert drone.send(_frame(), frame_id=2).frame_id == 2  # still commanding
        assert node.breaker.open
    assert event.error is not None and "ReadTimeout" in event.error, event
    assert 1000 <= event.latency_ms < 1000 + 3000, event.latency_ms
    assert node.summaries[0].service_outages == 1
