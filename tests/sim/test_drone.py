"""The Zenoh drone node, driven through real Zenoh sessions on loopback."""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from activeface import protocol
from activeface.process import free_port
from activeface.protocol import Command, DroneState, SimReset
from activeface.sim.drone import DroneNode
from activeface.sim.settings import DroneSettings
from activeface.sim.world import centered_crop, recognition_window_px
from activeface.zenoh_session import ZenohSettings, open_session

pytestmark = pytest.mark.integration

DRONE = "t1"


class _Edge:
    """The test's side: a second Zenoh session that sees frames and states."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.frames: queue.Queue[tuple[np.ndarray, protocol.FrameInfo]] = queue.Queue()
        self.states: queue.Queue[DroneState] = queue.Queue()
        self._subscribers = [
            session.declare_subscriber(protocol.key(DRONE, protocol.CAMERA_RGB), self._on_frame),
            session.declare_subscriber(protocol.key(DRONE, protocol.STATE), self._on_state),
        ]
        self.cmd = session.declare_publisher(protocol.key(DRONE, protocol.CMD))

    def _on_frame(self, sample: zenoh.Sample) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment else None
        self.frames.put(protocol.decode_frame(sample.payload.to_bytes(), attachment))

    def _on_state(self, sample: zenoh.Sample) -> None:
        self.states.put(protocol.decode_json(DroneState, sample.payload.to_bytes()))

    def next_state(self, frame_id: int) -> DroneState:
        """The first state of ``frame_id`` or later (lockstep re-sends frame 0 until a command;
        realtime may have passed ``frame_id`` before this session subscribed)."""
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            state = self.states.get(timeout=20)
            if state.frame_id >= frame_id:
                return state
        raise AssertionError(f"no state for frame {frame_id} or later within 30 s")

    def next_frame(self, frame_id: int) -> tuple[np.ndarray, protocol.FrameInfo]:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            image, info = self.frames.get(timeout=20)
            if info.frame_id >= frame_id:
                return image, info
        raise AssertionError(f"no frame {frame_id} or later within 30 s")

    def send(self, frame_id: int, action: int) -> None:
        self.cmd.put(Command(frame_id=frame_id, action=action, action_name="").to_json_bytes())


@pytest.fixture()
def node_and_edge(
    people: list[Path], request: pytest.FixtureRequest
) -> Iterator[tuple[DroneNode, _Edge]]:
    mode = getattr(request, "param", "lockstep")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = DroneSettings(
        drone=DRONE,
        human=people[0],
        setup=2,
        distance_m=2.0,
        arc_deg=0.0,
        policy_width_px=80,
        policy_height_px=60,
        hires_width_px=320,
        hires_height_px=240,
        resend_s=0.2,
        mode=mode,
        fps=5.0,  # realtime: 200 ms frames, so a burst of commands lands within one
        zenoh_listen=[endpoint],
    )
    node = DroneNode(settings, people[0], people)
    with open_session(settings) as node_session:
        thread = threading.Thread(target=node.run, args=(node_session,), daemon=True)
        thread.start()
        with open_session(ZenohSettings(zenoh_connect=[endpoint])) as edge_session:
            yield node, _Edge(edge_session)
        node.stop()
        thread.join(timeout=10)
    node.close()


def test_lockstep_frame_command_next_frame_carries_the_new_pose(
    node_and_edge: tuple[DroneNode, _Edge],
) -> None:
    node, edge = node_and_edge
    image, info = edge.next_frame(0)
    assert image.shape == (60, 80, 3) and info.encoding == "rgb8"
    start = edge.next_state(0).pose
    assert start.radius_m == pytest.approx(2.0)

    edge.send(0, 1)  # forward
    assert edge.next_state(1).pose.radius_m == pytest.approx(1.9)
    edge.next_frame(1)
    edge.send(1, 3)  # left: one arc step
    after = edge.next_state(2).pose
    assert after.radius_m == pytest.approx(1.9)
    assert after.arc_deg == pytest.approx(-5.0)

    # Malformed and unknown commands are counted and dropped; stale ones are ignored.
    edge.cmd.put(b"not json")
    edge.cmd.put(json.dumps({"frame_id": 2}).encode())
    edge.send(2, 9)
    edge.send(0, 1)
    edge.send(2, 2)  # backward: still served
    state = edge.next_state(3)
    assert state.pose.radius_m == pytest.approx(2.0)
    assert state.actions_rejected == 3
    assert node.counters.stale == 1


def test_hires_queryable_returns_the_recognition_camera_frame(
    node_and_edge: tuple[DroneNode, _Edge],
) -> None:
    node, edge = node_and_edge
    edge.next_frame(0)

    def hires() -> tuple[np.ndarray, protocol.FrameInfo]:
        replies = list(edge.session.get(protocol.key(DRONE, protocol.CAMERA_HIRES), timeout=20))
        assert len(replies) == 1
        sample = replies[0].ok
        assert sample is not None
        attachment = sample.attachment.to_bytes() if sample.attachment else None
        return protocol.decode_frame(sample.payload.to_bytes(), attachment)

    image, info = hires()
    assert (info.width, info.height) == (320, 240)
    assert image.shape == (240, 320, 3)
    assert image.std() > 10  # a rendered scene, not a blank frame
    # --recognition window: the reply is the centred face window of that frame.
    node.settings = node.settings.model_copy(update={"recognition": "window"})
    window, info = hires()
    width_px, height_px = recognition_window_px(node.world.config, 2.0)
    assert (info.width, info.height) == (width_px, height_px) == (96, 96)
    crop = centered_crop(image, width_px, height_px)
    assert np.all(window == crop, axis=2).mean() >= 0.995


@pytest.mark.parametrize("node_and_edge", ["realtime"], indirect=True)
def test_realtime_publishes_at_its_rate_and_applies_the_latest_command(
    node_and_edge: tuple[DroneNode, _Edge],
) -> None:
    _, edge = node_and_edge
    first = edge.next_state(3)  # frames come without any command
    assert first.pose.radius_m == pytest.approx(2.0)
    # Right after a frame: the burst below arrives well inside the next 200 ms period.
    edge.send(0, 1)
    edge.send(0, 2)
    edge.send(0, 2)  # the latest command wins: one backward step, not forward
    deadline = first.frame_id + 40
    while True:
        state = edge.states.get(timeout=20)
        if state.actions_applied:
            break
        assert state.frame_id < deadline
    assert state.pose.radius_m == pytest.approx(2.1)


def test_reset_starts_a_new_episode_with_another_person_and_pose(
    node_and_edge: tuple[DroneNode, _Edge], people: list[Path]
) -> None:
    node, edge = node_and_edge
    edge.next_frame(0)
    request = SimReset(person=1, distance_m=3.4, arc_deg=60.0, seed=5)
    replies = list(
        edge.session.get(
            protocol.key(DRONE, protocol.SIM_RESET), payload=request.to_json_bytes(), timeout=20
        )
    )
    assert len(replies) == 1 and replies[0].ok is not None
    state = protocol.decode_json(DroneState, replies[0].ok.payload.to_bytes())
    assert state.person == people[1].name
    assert state.pose.radius_m == pytest.approx(3.4)
    assert state.pose.arc_deg == pytest.approx(60.0)
    # The new episode's frame is published, and lockstep waits for a command on it.
    _, info = edge.next_frame(state.frame_id)
    assert info.frame_id == state.frame_id
    edge.send(state.frame_id, 1)
    assert edge.next_state(state.frame_id + 1).pose.radius_m == pytest.approx(3.3)

    # A bad reset gets an error reply and changes nothing.
    bad = list(
        edge.session.get(
            protocol.key(DRONE, protocol.SIM_RESET), payload=b'{"distance_m": -1}', timeout=20
        )
    )
    assert len(bad) == 1 and bad[0].ok is None and bad[0].err is not None
    missing = SimReset(person=len(people), distance_m=2.0).to_json_bytes()
    replies = list(
        edge.session.get(protocol.key(DRONE, protocol.SIM_RESET), payload=missing, timeout=20)
    )
    assert replies[0].err is not None
    assert node.counters.resets == 1 and node.counters.resets_rejected == 2
