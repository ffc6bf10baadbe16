"""``activeface sim --drone ID``: a simulated drone that speaks the Zenoh contract.

It publishes policy-camera frames on ``camera/rgb``, answers ``camera/hires`` queries with the
recognition camera's frame at the current pose, applies actions from ``cmd`` and publishes the
ground-truth pose on ``state`` after every frame (see :mod:`activeface.protocol`). A
``sim/reset`` query starts a new episode (person, start pose, heading and light) without a restart:
evaluation harnesses and the demo use it.

Modes: ``lockstep`` publishes the next frame only after a command for the current frame arrives
(commands for other frames are dropped as stale), so runs are deterministic; while no command
comes the current frame is re-sent every ``resend_s`` (late subscribers, lost links). ``realtime``
publishes at ``fps``, applying the latest command received since the previous frame.

All PyBullet work happens on the node's own thread; Zenoh callbacks only queue what arrives.
Malformed commands and unknown actions are counted (``actions_rejected``) and ignored.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from activeface import protocol
from activeface.actions import Action, actions_for
from activeface.protocol import Command, DroneState, MessageError, SimReset
from activeface.sim.person_scene import Light, random_light
from activeface.sim.settings import RADIUS_STEP_M, DroneSettings
from activeface.sim.world import GridPose, Scene, World, apply_action
from activeface.zenoh_session import open_session

log = logging.getLogger(__name__)


@dataclass
class _Counters:
    frames: int = 0
    applied: int = 0
    rejected: int = 0
    stale: int = 0
    hires: int = 0
    resets: int = 0
    resets_rejected: int = 0


class DroneNode:
    """The simulated drone; :meth:`run` serves until :meth:`stop` (or a signal) is called."""

    def __init__(
        self, settings: DroneSettings, person_dir: Path, people: Sequence[Path] = ()
    ) -> None:
        """``people``: the folders a ``sim/reset`` may switch to by index (empty: keep one)."""
        self.settings = settings
        self.people = list(people)
        self.actions = actions_for(settings.setup)
        config = settings.world()
        rng = np.random.default_rng(settings.seed)
        light = random_light(rng) if settings.seed else Light()
        self.world = World(config)
        self.world.set_scene(Scene(person_dir, float(rng.uniform(0, 360)), light))
        if settings.arc_deg is not None:
            arc_deg = settings.arc_deg
        elif settings.setup == 1:
            arc_deg = 0.0
        else:
            arc_deg = float(rng.integers(config.arc_positions)) * config.arc_step_deg
        self.grid = self._grid_pose(settings.distance_m, arc_deg)
        self.counters = _Counters()
        self._inbox: queue.Queue[tuple[str, object]] = queue.Queue()
        self._stopping = threading.Event()
        self._frame_id = 0
        self._run_id = time.time_ns()  # frame ids restart with the process
        self._pending_action: Action | None = None  # realtime: the latest command since a frame
        self._frame = self.world.render_policy(self.grid)

    def _grid_pose(self, distance_m: float, arc_deg: float) -> GridPose:
        """The grid pose nearest to ``distance_m``/``arc_deg``, within the radius limits; setup 1
        flies in front of the person only."""
        config = self.world.config
        radius = round(distance_m / RADIUS_STEP_M)
        radius = min(max(radius, config.min_radius_steps), config.max_radius_steps)
        arc = 0 if self.settings.setup == 1 else round(arc_deg / config.arc_step_deg)
        return GridPose(radius, arc % config.arc_positions)

    # -- Zenoh callbacks (other threads): only queue ----------------------------------------

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        self._inbox.put(("cmd", sample.payload.to_bytes()))

    def _on_hires(self, query: zenoh.Query) -> None:
        self._inbox.put(("hires", query))

    def _on_reset(self, query: zenoh.Query) -> None:
        self._inbox.put(("reset", query))

    def stop(self) -> None:
        self._stopping.set()
        self._inbox.put(("stop", None))

    # -- node thread ----------------------------------------------------------------------------

    def _decode(self, payload: bytes) -> tuple[Command, Action] | None:
        try:
            command = protocol.decode_json(Command, payload)
        except MessageError as error:
            self.counters.rejected += 1
            log.warning(
                "dropped a malformed command (%d so far): %s", self.counters.rejected, error
            )
            return None
        if not 0 <= command.action < len(self.actions):
            self.counters.rejected += 1
            log.warning("dropped unknown action %r (setup %d)", command.action, self.settings.setup)
            return None
        return command, self.actions[command.action]

    def _apply(self, action: Action) -> None:
        self.counters.applied += 1
        moved = apply_action(self.grid, action, self.world.config)
        if moved != self.grid:
            self.grid = moved
            self._frame = self.world.render_policy(moved)

    def _publish(self, rgb: zenoh.Publisher, state: zenoh.Publisher) -> DroneState:
        payload, attachment = protocol.encode_frame(
            self._frame, self._frame_id, time.time_ns(), self._run_id
        )
        rgb.put(payload, attachment=attachment)
        scene = self.world.scene
        message = DroneState(
            frame_id=self._frame_id,
            pose=self.world.pose(self.grid),
            person=scene.person_dir.name,
            person_yaw_deg=scene.person_yaw_deg,
            actions_applied=self.counters.applied,
            actions_rejected=self.counters.rejected,
        )
        state.put(message.to_json_bytes())
        self.counters.frames += 1
        return message

    def _reply_hires(self, query: zenoh.Query) -> None:
        image = self.world.render_recognition(self.grid, self.settings.recognition)
        payload, attachment = protocol.encode_frame(
            image, self._frame_id, time.time_ns(), self._run_id
        )
        try:
            query.reply(query.key_expr, payload, attachment=attachment)
        finally:
            query.drop()  # type: ignore[no-untyped-call]  # finalise: the asker stops waiting
        self.counters.hires += 1

    def _reset(self, query: zenoh.Query, rgb: zenoh.Publisher, state: zenoh.Publisher) -> None:
        """Start the episode the query asks for, publish its first frame, reply with its state."""
        try:
            request = protocol.decode_json(
                SimReset, query.payload.to_bytes() if query.payload else None
            )
            person_dir = self.world.scene.person_dir
            if request.person is not None:
                if request.person >= len(self.people):
                    raise MessageError(
                        f"person {request.person}: this node has {len(self.people)} people"
                    )
                person_dir = self.people[request.person]
        except MessageError as error:
            self.counters.resets_rejected += 1
            log.warning("rejected a reset: %s", error)
            try:
                query.reply_err(json.dumps({"error": str(error)}).encode())
            finally:
                query.drop()  # type: ignore[no-untyped-call]
            return
        if request.seed is None:
            yaw_deg, light = 0.0, Light()
        else:
            rng = np.random.default_rng(request.seed)
            yaw_deg, light = float(rng.uniform(0, 360)), random_light(rng)
        self.world.set_scene(Scene(person_dir, yaw_deg, light))
        self.grid = self._grid_pose(request.distance_m, request.arc_deg)
        self._frame = self.world.render_policy(self.grid)
        self._frame_id += 1
        self._pending_action = None  # a command for the previous episode
        self.counters.resets += 1
        message = self._publish(rgb, state)
        try:
            query.reply(query.key_expr, message.to_json_bytes())
        finally:
            query.drop()  # type: ignore[no-untyped-call]

    def _next_command(
        self, timeout_s: float, rgb: zenoh.Publisher, state: zenoh.Publisher
    ) -> tuple[Command, Action] | None:
        """Serve the inbox for up to ``timeout_s``: hires and reset queries are answered here;
        returns a valid command, or None (a query, a dropped command, a stop). Raises
        queue.Empty when nothing arrived."""
        kind, item = self._inbox.get(timeout=timeout_s)
        if kind == "hires":
            assert isinstance(item, zenoh.Query)
            self._reply_hires(item)
        elif kind == "reset":
            assert isinstance(item, zenoh.Query)
            self._reset(item, rgb, state)
        elif kind == "cmd":
            assert isinstance(item, bytes)
            return self._decode(item)
        return None

    def run(self, session: zenoh.Session) -> None:
        """Serve on ``session`` until :meth:`stop` (closing the session undeclares it all)."""
        drone = self.settings.drone
        rgb = session.declare_publisher(protocol.key(drone, protocol.CAMERA_RGB))
        state = session.declare_publisher(protocol.key(drone, protocol.STATE))
        subscriber = session.declare_subscriber(protocol.key(drone, protocol.CMD), self._on_cmd)
        queryable = session.declare_queryable(
            protocol.key(drone, protocol.CAMERA_HIRES), self._on_hires
        )
        reset = session.declare_queryable(protocol.key(drone, protocol.SIM_RESET), self._on_reset)
        log.info("drone %s up (%s, setup %d)", drone, self.settings.mode, self.settings.setup)
        if self.settings.mode == "lockstep":
            self._run_lockstep(rgb, state)
        else:
            self._run_realtime(rgb, state)
        del subscriber, queryable, reset

    def _run_lockstep(self, rgb: zenoh.Publisher, state: zenoh.Publisher) -> None:
        self._publish(rgb, state)
        while not self._stopping.is_set():
            try:
                decoded = self._next_command(self.settings.resend_s, rgb, state)
            except queue.Empty:
                # Nobody answered the current frame: re-send it, for a late subscriber and for a
                # frame or command lost on a broken link (a router restart), which would
                # otherwise stall the loop for good.
                self._publish(rgb, state)
                continue
            if decoded is None:
                continue
            command, action = decoded
            if command.frame_id != self._frame_id:
                self.counters.stale += 1
                continue
            self._apply(action)
            self._frame_id += 1
            self._publish(rgb, state)

    def _run_realtime(self, rgb: zenoh.Publisher, state: zenoh.Publisher) -> None:
        period_s = 1.0 / self.settings.fps
        next_frame = time.monotonic()
        while not self._stopping.is_set():
            timeout = max(0.0, next_frame - time.monotonic())
            try:
                decoded = self._next_command(timeout, rgb, state)
            except queue.Empty:
                decoded = None
            if decoded is not None:
                self._pending_action = decoded[1]
            if time.monotonic() >= next_frame:
                if self._pending_action is not None:
                    self._apply(self._pending_action)
                    self._pending_action = None
                self._frame_id += 1
                self._publish(rgb, state)
                next_frame += period_s
                if next_frame < time.monotonic():  # fell behind: do not burst
                    next_frame = time.monotonic() + period_s

    def close(self) -> None:
        self.world.close()


def resolve_person(settings: DroneSettings) -> Path:
    """The person folder: ``human`` itself, or the ``person``-th one under it."""
    from activeface.people import people_dirs

    if settings.human is None:
        raise ValueError("--human is required: a person folder or a `humans build` output root")
    if (settings.human / "identity.json").exists():
        return settings.human
    found = people_dirs(settings.human)
    if settings.person >= len(found):
        raise ValueError(f"--person {settings.person}: only {len(found)} people under it")
    return found[settings.person]


def serve(settings: DroneSettings) -> None:
    """Run a node until SIGINT/SIGTERM."""
    import signal

    from activeface.people import people_dirs

    root = settings.human
    people = people_dirs(root) if root is not None and not (root / "identity.json").exists() else []
    node = DroneNode(settings, resolve_person(settings), people)
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: node.stop())
    try:
        with open_session(settings) as session:
            node.run(session)
    finally:
        node.close()
        c = node.counters
        log.info(
            "drone %s stopped: %d frames, %d actions, %d rejected, %d stale, %d hires",
            settings.drone, c.frames, c.applied, c.rejected, c.stale, c.hires,
        )  # fmt: skip
