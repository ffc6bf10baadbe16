"""``activeface sim --drone ID``: a simulated drone that speaks the Zenoh contract.

It publishes policy-camera frames on ``camera/rgb``, answers ``camera/hires`` queries with the
recognition camera's frame at the current pose, applies actions from ``cmd`` and publishes the
ground-truth pose on ``state`` after every frame (see :mod:`activeface.protocol`).

Modes: ``lockstep`` publishes the next frame only after a command for the current frame arrives
(commands for other frames are dropped as stale), so runs are deterministic; until the first
command the current frame is re-sent every ``resend_s`` for late subscribers. ``realtime``
publishes at ``fps``, applying the latest command received since the previous frame.

All PyBullet work happens on the node's own thread; Zenoh callbacks only queue what arrives.
Malformed commands and unknown actions are counted (``actions_rejected``) and ignored.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import zenoh
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from activeface import protocol
from activeface.actions import Action, actions_for
from activeface.protocol import Command, DroneState, MessageError
from activeface.sim.person_scene import Light, random_light
from activeface.sim.world import RADIUS_STEP_M, GridPose, Scene, World, WorldConfig, apply_action
from activeface.zenoh_session import ZenohSettings, open_session

log = logging.getLogger(__name__)


class DroneSettings(BaseSettings, ZenohSettings):
    """Settings of ``activeface sim --drone``; fields are also ``ACTIVEFACE_<FIELD>``."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    drone: str = Field(default="sim0", description="Drone id: the <drone> of every key.")
    mode: Literal["lockstep", "realtime"] = "lockstep"
    fps: float = Field(default=10.0, gt=0, le=240)
    human: Path | None = Field(
        default=None, description="A person folder (identity.json) or a people root."
    )
    person: int = Field(default=0, ge=0, description="Index of the person under a people root.")
    setup: Literal[1, 2] = 2
    seed: int = 0
    distance_m: float = Field(default=5.0, gt=0, description="Start distance.")
    arc_deg: float | None = Field(default=None, description="Start angle; random when unset.")
    policy_width_px: int = Field(default=400, gt=0)
    policy_height_px: int = Field(default=300, gt=0)
    hires_width_px: int = Field(default=1024, gt=0)
    hires_height_px: int = Field(default=768, gt=0)
    renderer: Literal["tiny", "egl"] = "tiny"
    resend_s: float = Field(default=1.0, gt=0)


@dataclass
class _Counters:
    frames: int = 0
    applied: int = 0
    rejected: int = 0
    stale: int = 0
    hires: int = 0


class DroneNode:
    """The simulated drone; :meth:`run` serves until :meth:`stop` (or a signal) is called."""

    def __init__(self, settings: DroneSettings, person_dir: Path) -> None:
        self.settings = settings
        self.actions = actions_for(settings.setup)
        config = WorldConfig(
            policy_width_px=settings.policy_width_px,
            policy_height_px=settings.policy_height_px,
            hires_width_px=settings.hires_width_px,
            hires_height_px=settings.hires_height_px,
            renderer=settings.renderer,
        )
        rng = np.random.default_rng(settings.seed)
        light = random_light(rng) if settings.seed else Light()
        self.world = World(config)
        self.world.set_scene(Scene(person_dir, float(rng.uniform(0, 360)), light))
        if settings.arc_deg is not None:
            arc = round(settings.arc_deg / config.arc_step_deg)
        elif settings.setup == 1:
            arc = 0
        else:
            arc = int(rng.integers(config.arc_positions))
        radius = round(settings.distance_m / RADIUS_STEP_M)
        radius = min(max(radius, config.min_radius_steps), config.max_radius_steps)
        self.grid = GridPose(radius, arc % config.arc_positions)
        self.counters = _Counters()
        self._inbox: queue.Queue[tuple[str, object]] = queue.Queue()
        self._stopping = threading.Event()
        self._frame_id = 0
        self._frame = self.world.render_policy(self.grid)

    # -- Zenoh callbacks (other threads): only queue ----------------------------------------

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        self._inbox.put(("cmd", sample.payload.to_bytes()))

    def _on_hires(self, query: zenoh.Query) -> None:
        self._inbox.put(("hires", query))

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

    def _publish(self, rgb: zenoh.Publisher, state: zenoh.Publisher) -> None:
        payload, attachment = protocol.encode_frame(self._frame, self._frame_id, time.time_ns())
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

    def _reply_hires(self, query: zenoh.Query) -> None:
        image = self.world.render_hires(self.grid)
        payload, attachment = protocol.encode_frame(image, self._frame_id, time.time_ns())
        try:
            query.reply(query.key_expr, payload, attachment=attachment)
        finally:
            query.drop()  # type: ignore[no-untyped-call]  # finalise: the asker stops waiting
        self.counters.hires += 1

    def _next_command(self, timeout_s: float) -> tuple[Command, Action] | None:
        """Serve the inbox for up to ``timeout_s``: hires queries are answered here; returns a
        valid command, or None (a query, a dropped command, a stop). Raises queue.Empty when
        nothing arrived."""
        kind, item = self._inbox.get(timeout=timeout_s)
        if kind == "hires":
            assert isinstance(item, zenoh.Query)
            self._reply_hires(item)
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
        log.info("drone %s up (%s, setup %d)", drone, self.settings.mode, self.settings.setup)
        if self.settings.mode == "lockstep":
            self._run_lockstep(rgb, state)
        else:
            self._run_realtime(rgb, state)
        del subscriber, queryable

    def _run_lockstep(self, rgb: zenoh.Publisher, state: zenoh.Publisher) -> None:
        self._publish(rgb, state)
        waited_for_first = True
        while not self._stopping.is_set():
            try:
                decoded = self._next_command(self.settings.resend_s)
            except queue.Empty:
                if waited_for_first:
                    self._publish(rgb, state)  # nobody has answered yet: late subscribers
                continue
            if decoded is None:
                continue
            command, action = decoded
            if command.frame_id != self._frame_id:
                self.counters.stale += 1
                continue
            waited_for_first = False
            self._apply(action)
            self._frame_id += 1
            self._publish(rgb, state)

    def _run_realtime(self, rgb: zenoh.Publisher, state: zenoh.Publisher) -> None:
        period_s = 1.0 / self.settings.fps
        next_frame = time.monotonic()
        latest: Action | None = None
        while not self._stopping.is_set():
            timeout = max(0.0, next_frame - time.monotonic())
            try:
                decoded = self._next_command(timeout)
            except queue.Empty:
                decoded = None
            if decoded is not None:
                latest = decoded[1]
            if time.monotonic() >= next_frame:
                if latest is not None:
                    self._apply(latest)
                    latest = None
                self._frame_id += 1
                self._publish(rgb, state)
                next_frame += period_s
                if next_frame < time.monotonic():  # fell behind: do not burst
                    next_frame = time.monotonic() + period_s

    def close(self) -> None:
        self.world.close()


def resolve_person(settings: DroneSettings) -> Path:
    """The person folder: ``human`` itself, or the ``person``-th one under it."""
    from activeface.sim.humans_check import people_dirs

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

    node = DroneNode(settings, resolve_person(settings))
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
