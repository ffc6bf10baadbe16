"""Zenoh faults: a drone killed and restarted, a router restarted under its clients,
and malformed frames and commands (generated with hypothesis) published at running processes.

The drone and the edge are real processes (``python -P -m activeface sim|edge``): the point is
that none of them dies. The test itself is one more Zenoh participant; it watches ``state``,
where in lockstep the frame id only advances once the edge's command for the current frame has
reached the drone, so a rising frame id shows frames and commands flowing both ways.

The edge runs the static controller (every frame gets *stay*) against a closed port as its
recognition server: the first *stay* opens the circuit breaker for the rest of the test, so
later ones are hovers. The server-outage case itself is tested in test_edge.py.

Soak: ``ACTIVEFACE_SOAK_CYCLES=20 ACTIVEFACE_FUZZ_EXAMPLES=1000 pytest <this file>`` repeats
each restart 20 times and sends 1,000 hypothesis batches at each process (defaults: 1 and 40).
"""

from __future__ import annotations

import json
import os
import queue
import re
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from prometheus_checks import check_exposition, histogram_sum_count
from zenoh_messages import (
    BOMB_WARNINGS,
    malformed_frames,
    rejected_commands,
    stale_commands,
    valid_frames,
)

from activeface import protocol
from activeface.client.edge import FrameSlot
from activeface.process import ChildProcess, free_port
from activeface.protocol import Command, DroneState
from activeface.zenoh_session import CLIENT_CONNECT_TIMEOUT_MS, ZenohSettings, open_session

pytestmark = pytest.mark.integration

DRONE = "zf1"
# A drone process start (PyBullet, the person's mesh) takes 2-8 s here, more under load.
START_S = 90.0
SOAK_CYCLES = int(os.environ.get("ACTIVEFACE_SOAK_CYCLES", "1"))
RESUME_S = 20.0  # zenoh retries a lost link every <= 2 s (zenoh_session.CONNECT_RETRY)

# A process-level run drives long-lived processes: no deadline per example, and no example
# database written into the working tree.
FUZZ = settings(
    max_examples=int(os.environ.get("ACTIVEFACE_FUZZ_EXAMPLES", "40")),
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


# -- processes ----------------------------------------------------------------------------------


def _sim(person: Path, log_path: Path, *zenoh_args: str) -> ChildProcess:
    """``activeface sim`` in lockstep, setup 1, small cameras, re-sending an unanswered frame
    every 0.2 s."""
    return ChildProcess(
        ["sim", "--drone", DRONE, "--human", str(person), "--setup", "1", "--distance-m", "1.0",
         *zenoh_args],
        log_path,
        env={
            "ACTIVEFACE_POLICY_WIDTH_PX": "80", "ACTIVEFACE_POLICY_HEIGHT_PX": "60",
            "ACTIVEFACE_HIRES_WIDTH_PX": "160", "ACTIVEFACE_HIRES_HEIGHT_PX": "120",
            "ACTIVEFACE_RESEND_S": "0.2",
        },
    )  # fmt: skip


def _edge(log_path: Path, *extra_args: str) -> ChildProcess:
    """``activeface edge`` with the static controller and an unreachable recognition server."""
    return ChildProcess(
        ["edge", "--drone", DRONE, "--controller", "static", "--setup", "1",
         "--server", f"http://127.0.0.1:{free_port()}", "--max-steps", "1000000000",
         "--missions", "1", *extra_args],
        log_path,
        env={
            # Longer than any drone restart or router outage here: the mission must outlive them.
            "ACTIVEFACE_FRAME_TIMEOUT_S": "300", "ACTIVEFACE_HTTP_RETRIES": "0",
            "ACTIVEFACE_BREAKER_FAILURES": "1", "ACTIVEFACE_BREAKER_RESET_S": "3600",
        },
    )  # fmt: skip


def _assert_alive(processes: Sequence[ChildProcess]) -> None:
    for process in processes:
        assert process.returncode is None, (
            f"{process.log_path.stem} exited with {process.returncode}; see {process.log_path}"
        )


def _stop_edge(edge: ChildProcess) -> dict[str, object]:
    """SIGTERM the edge; it must end its mission cleanly. Returns that mission's summary."""
    edge.stop(grace_s=20)
    assert edge.returncode == 0, f"the edge exited with {edge.returncode}; see {edge.log_path}"
    for line in reversed(edge.log_path.read_text().splitlines()):
        if line.startswith('{"missions"'):
            (summary,) = json.loads(line)["missions"]
            assert isinstance(summary, dict)
            return summary
    raise AssertionError(f"the edge printed no mission summary; see {edge.log_path}")


def _drone_counters(sim: ChildProcess) -> dict[str, int]:
    """SIGTERM the drone and read the counters it logs on the way out."""
    sim.stop(grace_s=20)
    assert sim.returncode == 0, f"the drone exited with {sim.returncode}; see {sim.log_path}"
    found = re.search(
        r"stopped: (\d+) frames, (\d+) actions, (\d+) rejected, (\d+) stale",
        sim.log_path.read_text(),
    )
    assert found, f"the drone logged no counters; see {sim.log_path}"
    return dict(
        zip(("frames", "applied", "rejected", "stale"), map(int, found.groups()), strict=True)
    )


class _States:
    """The latest ``state`` of the drone, as one test session sees it."""

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self.latest: DroneState | None = None

    def subscribe(self, session: zenoh.Session) -> zenoh.Subscriber[None]:
        return session.declare_subscriber(protocol.key(DRONE, protocol.STATE), self._on_state)

    def _on_state(self, sample: zenoh.Sample) -> None:
        state = protocol.decode_json(DroneState, sample.payload.to_bytes())
        with self._condition:
            self.latest = state
            self._condition.notify_all()

    def clear(self) -> None:
        with self._condition:
            self.latest = None

    def wait(
        self,
        ok: Callable[[DroneState], bool],
        what: str,
        timeout_s: float,
        alive: Sequence[ChildProcess],
    ) -> DroneState:
        """The first state that is ``ok``; fails at once if a process in ``alive`` exits."""
        deadline = time.monotonic() + timeout_s
        with self._condition:
            while self.latest is None or not ok(self.latest):
                _assert_alive(alive)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(
                        f"no state {what} within {timeout_s} s; last {self.latest}"
                    )
                self._condition.wait(min(remaining, 0.5))
            return self.latest


# -- restarts -----------------------------------------------------------------------------------


def test_the_edge_resumes_with_a_restarted_drone(people: list[Path], tmp_path: Path) -> None:
    """Peer mode: the drone listens, the edge connects. The drone is SIGKILLed mid-mission and
    a new one (another person, so its states are told apart) starts on the same endpoint; its
    frame ids start again at 0, below the ones the edge has commanded so far."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    states = _States()
    edge = _edge(tmp_path / "edge.log", "--zenoh-connect", endpoint)
    with ExitStack() as stack:
        drone = stack.enter_context(
            _sim(people[0], tmp_path / "sim-0.log", "--zenoh-listen", endpoint)
        )
        stack.enter_context(edge)
        session = stack.enter_context(open_session(ZenohSettings(zenoh_connect=[endpoint])))
        subscriber = states.subscribe(session)
        reached = states.wait(
            lambda s: s.frame_id >= 10, "past frame 10 of the first drone", START_S, [drone, edge]
        ).frame_id
        for cycle in range(1, SOAK_CYCLES + 1):
            drone.kill()
            person = people[cycle % len(people)]  # never the one just killed
            log_path = tmp_path / f"sim-{cycle}.log"
            drone = stack.enter_context(_sim(person, log_path, "--zenoh-listen", endpoint))
            after = states.wait(
                lambda s, name=person.name: s.person == name and s.frame_id >= 10,
                f"past frame 10 of restarted drone {cycle}",
                START_S,
                [drone, edge],
            )
            assert after.actions_applied >= 10
            reached += after.frame_id
        summary = _stop_edge(edge)
        del subscriber
    # The edge sent a command for every frame each drone moved past.
    assert isinstance(summary["steps"], int) and summary["steps"] >= reached
    assert summary["frames_malformed"] == 0


def test_clients_survive_a_router_restart(people: list[Path], tmp_path: Path) -> None:
    """Client mode: a Python session in router mode stands in for zenohd. It is closed with
    the drone and the edge connected, and reopened on the same endpoint: frames, commands and
    the hires queryable work again within a bounded time, and no process exits meanwhile."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ["--zenoh-mode", "client", "--zenoh-connect", endpoint]
    router_settings = ZenohSettings(zenoh_mode="router", zenoh_listen=[endpoint])
    states = _States()
    router = open_session(router_settings)
    try:
        sim = _sim(people[0], tmp_path / "sim.log", *client)
        edge = _edge(tmp_path / "edge.log", *client)
        with sim, edge:
            subscriber = states.subscribe(router)
            states.wait(lambda s: s.frame_id >= 10, "past frame 10", START_S, [sim, edge])
            for cycle in range(1, SOAK_CYCLES + 1):
                del subscriber
                router.close()
                # The outage: both clients lose their router and keep running, retrying the link.
                outage_ends = time.monotonic() + 2.0
                while time.monotonic() < outage_ends:
                    _assert_alive([sim, edge])
                    time.sleep(0.1)
                router = open_session(router_settings)
                states.clear()
                subscriber = states.subscribe(router)
                # Only states published after the reopening reach the new subscriber.
                resumed = states.wait(
                    lambda s: True, f"after router restart {cycle}", RESUME_S, [sim, edge]
                )
                states.wait(
                    lambda s, first=resumed.frame_id: s.frame_id >= first + 10,
                    f"10 frames past router restart {cycle}",
                    RESUME_S,
                    [sim, edge],
                )
                replies = list(router.get(protocol.key(DRONE, protocol.CAMERA_HIRES), timeout=10))
                assert len(replies) == 1 and replies[0].ok is not None, f"no hires reply, {cycle}"
            del subscriber
            _stop_edge(edge)
    finally:
        router.close()


def test_the_frame_slot_takes_resent_and_restarted_frames() -> None:
    """What the edge's mailbox does with the two cases above: a lockstep re-send of the waiting
    frame is no drop and keeps its first arrival; a restarted drone's frame 0 after frame 8 is
    simply the latest frame (it replaces the waiting one, which counts as dropped)."""
    slot = FrameSlot()

    def put(frame_id: int) -> None:
        slot.put_sample(*protocol.encode_frame(np.zeros((3, 4, 3), np.uint8), frame_id, 0))

    put(7)
    between = time.perf_counter()
    put(7)
    taken = slot.take(0.0)
    assert taken is not None and taken[1].frame_id == 7 and taken[2] < between
    assert (slot.received, slot.dropped) == (2, 0)
    put(8)
    put(0)
    taken = slot.take(0.0)
    assert taken is not None and taken[1].frame_id == 0
    assert (slot.dropped, slot.take(0.0)) == (1, None)


def test_a_client_started_before_its_router_waits_for_it() -> None:
    """In-process, as it is zenoh_session's setting: zenoh's own default fails at once."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    opened: queue.Queue[zenoh.Session] = queue.Queue()
    opener = threading.Thread(
        target=lambda: opened.put(
            open_session(ZenohSettings(zenoh_mode="client", zenoh_connect=[endpoint]))
        ),
        daemon=True,
    )
    opener.start()
    time.sleep(1.0)  # the router comes up a second later than its client
    assert opened.empty(), "the client opened without its router"
    with open_session(ZenohSettings(zenoh_mode="router", zenoh_listen=[endpoint])) as router:
        try:
            session = opened.get(timeout=CLIENT_CONNECT_TIMEOUT_MS / 1000)
        except queue.Empty:
            pytest.fail("the client did not open once its router was up")
        try:
            received: queue.Queue[bytes] = queue.Queue()
            subscriber = router.declare_subscriber("zf/ping", lambda s: received.put(b"1"))
            deadline = time.monotonic() + RESUME_S
            while received.empty():
                assert time.monotonic() < deadline, "nothing from the client through its router"
                session.put("zf/ping", b"1")
                time.sleep(0.05)
            del subscriber
        finally:
            session.close()


# -- malformed input: the real processes ----------------------------------------------------------


class _EdgeTarget:
    """The drone's side of a running edge process: publishes frames, collects its commands."""

    def __init__(self, session: zenoh.Session, edge: ChildProcess, metrics_port: int) -> None:
        self.edge = edge
        self._metrics_url = f"http://127.0.0.1:{metrics_port}/metrics"
        # BLOCK: a burst is never dropped on the way out, so the counts below are exact.
        self.rgb = session.declare_publisher(
            protocol.key(DRONE, protocol.CAMERA_RGB),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self.commands: queue.Queue[Command] = queue.Queue()
        self._subscriber = session.declare_subscriber(
            protocol.key(DRONE, protocol.CMD),
            lambda s: self.commands.put(protocol.decode_json(Command, s.payload.to_bytes())),
        )

    def warm_up(self) -> None:
        """Publish frame 0 until the edge, once subscribed, commands one."""
        payload, attachment = protocol.encode_frame(np.zeros((3, 4, 3), np.uint8), 0, 0)
        deadline = time.monotonic() + START_S
        while time.monotonic() < deadline:
            self.rgb.put(payload, attachment=attachment)
            try:
                self.commands.get(timeout=0.5)
                return
            except queue.Empty:
                _assert_alive([self.edge])
        raise AssertionError(f"the edge commanded no frame within {START_S} s")

    def command_for(self, payload: bytes, attachment: bytes, frame_id: int) -> None:
        """Publish a valid frame; the next command must be for it (none for malformed ones)."""
        assert frame_id != 0
        self.rgb.put(payload, attachment=attachment)
        while True:
            try:
                command = self.commands.get(timeout=10)
            except queue.Empty:
                _assert_alive([self.edge])
                raise AssertionError(f"no command for frame {frame_id}") from None
            if command.frame_id != 0:  # not a late answer to a warm-up frame
                break
        assert command.frame_id == frame_id, f"a command for frame {command.frame_id}"

    def metrics_text(self) -> str:
        """The edge's Prometheus exposition, from its ``--metrics-port``."""
        return httpx.get(self._metrics_url, timeout=5).text

    def frames(self, outcome: str) -> float:
        """The edge's own count of frames by outcome, from its Prometheus endpoint."""
        found = re.search(
            rf'^activeface_edge_frames_total\{{outcome="{outcome}"\}} (\S+)$',
            self.metrics_text(),
            re.M,
        )
        return float(found.group(1)) if found else 0.0


@pytest.fixture()
def edge_target(tmp_path: Path) -> Iterator[_EdgeTarget]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    metrics_port = free_port()
    with open_session(ZenohSettings(zenoh_listen=[endpoint])) as session:
        edge = _edge(tmp_path / "edge.log", "--zenoh-connect", endpoint,
                     "--metrics-port", str(metrics_port))  # fmt: skip
        with edge:
            target = _EdgeTarget(session, edge, metrics_port)
            target.warm_up()
            yield target


@BOMB_WARNINGS
def test_malformed_frames_are_counted_and_dropped_by_a_running_edge(
    edge_target: _EdgeTarget,
) -> None:
    sent = runs = checkable = 0

    @given(st.lists(malformed_frames, min_size=1, max_size=6), valid_frames())
    @FUZZ
    def fire(batch: list[tuple[bytes, bytes | None]], valid: tuple[bytes, bytes, int]) -> None:
        nonlocal sent, runs, checkable
        for payload, attachment in batch:
            edge_target.rgb.put(payload, attachment=attachment)
        sent += len(batch)
        checkable += sum(1 for frame in batch if _fails_its_check(*frame))
        # Each valid frame as a new drone run: the same frame id again would be a repeat.
        runs += 1
        payload, attachment, frame_id = valid
        info = {**json.loads(attachment), "run_id": runs}
        edge_target.command_for(payload, json.dumps(info).encode(), frame_id)
        # A frame whose only fault is in its pixels is found malformed when the edge loop
        # decodes it; one that a newer frame replaced first was never decoded: it counts as
        # dropped. Every malformed frame is one or the other, and no valid frame is either.
        assert edge_target.frames("malformed") + edge_target.frames("dropped") == sent
        # Faults the callback's check sees (info, sizes, JPEG header) are never just drops.
        assert edge_target.frames("malformed") >= checkable

    fire()
    assert sent > 0
    summary = _stop_edge(edge_target.edge)
    assert summary["frames_malformed"] + summary["frames_dropped"] == sent


def test_a_running_edge_serves_seconds_process_series_and_build_info(
    edge_target: _EdgeTarget,
) -> None:
    # The warm-up frame was commanded; its latencies are observed just after the command.
    deadline = time.monotonic() + 10
    while True:
        families = check_exposition(edge_target.metrics_text(), "edge")
        _, decisions = histogram_sum_count(families["activeface_edge_policy_seconds"])
        if decisions >= 1 or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert decisions >= 1
    total_s, commanded = histogram_sum_count(families["activeface_edge_frame_to_cmd_seconds"])
    assert commanded >= 1 and 0 < total_s < commanded  # each command well under a second
    (rss,) = families["process_resident_memory_bytes"].samples
    assert rss.value > 20e6  # a Python process with numpy and zenoh loaded


def _fails_its_check(payload: bytes, attachment: bytes | None) -> bool:
    """Whether :func:`protocol.check_frame` (what the edge's callback runs) refuses the frame."""
    try:
        protocol.check_frame(payload, attachment, 3840 * 2160)
    except protocol.MessageError:
        return True
    return False


class _DroneTarget:
    """The edge's side of a running drone process: publishes commands, watches its state."""

    def __init__(self, session: zenoh.Session, sim: ChildProcess) -> None:
        self.sim = sim
        self.cmd = session.declare_publisher(
            protocol.key(DRONE, protocol.CMD), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.states = _States()
        self._subscriber = self.states.subscribe(session)


@pytest.fixture()
def drone_target(people: list[Path], tmp_path: Path) -> Iterator[_DroneTarget]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim = _sim(people[0], tmp_path / "sim.log", "--zenoh-listen", endpoint)
    with sim, open_session(ZenohSettings(zenoh_connect=[endpoint])) as session:
        target = _DroneTarget(session, sim)
        target.states.wait(lambda s: True, "of frame 0", START_S, [sim])  # re-sent until then
        yield target


def test_malformed_commands_are_counted_and_dropped_by_a_running_drone(
    drone_target: _DroneTarget,
) -> None:
    rejected = stale = applied = 0

    @given(st.data())
    @FUZZ
    def fire(data: st.DataObject) -> None:
        nonlocal rejected, stale, applied
        state = drone_target.states.latest
        assert state is not None
        current = state.frame_id
        for _ in range(data.draw(st.integers(1, 6), label="batch")):
            if data.draw(st.booleans(), label="stale"):
                drone_target.cmd.put(data.draw(stale_commands(current)))
                stale += 1
            else:
                drone_target.cmd.put(data.draw(rejected_commands))
                rejected += 1
        # A valid command for the current frame still moves the drone on; the state it then
        # publishes counts every rejected command before it.
        drone_target.cmd.put(Command(frame_id=current, action=0).to_json_bytes())
        applied += 1
        after = drone_target.states.wait(
            lambda s: s.frame_id > current, f"after frame {current}", 10, [drone_target.sim]
        )
        assert after.frame_id == current + 1
        assert (after.actions_rejected, after.actions_applied) == (rejected, applied)

    fire()
    assert rejected > 0 and stale > 0
    counters = _drone_counters(drone_target.sim)
    assert (counters["rejected"], counters["stale"], counters["applied"]) == (
        rejected,
        stale,
        applied,
    )
