"""One local activeface stack on loopback: recognition server, simulated drone, edge command line.

What the demo, the evaluation's Zenoh transport and the pipeline benchmark share:

1. ``activeface server --people simulated`` with a fresh SQLite gallery and a random admin key;
2. every person enrolled over HTTP from their ``gallery.png`` (frontal, 1 m; written first where
   it is missing);
3. ``activeface sim`` (lockstep or realtime) listening on a free loopback Zenoh endpoint;
4. a Zenoh session of the harness, connected to the sim, for ``sim/reset`` and observers;
5. :meth:`LocalStack.edge_args`: the ``activeface edge`` command line of one mission.

Use it as a context manager: every child process is stopped on exit, error or Ctrl-C.
"""

from __future__ import annotations

import os
import secrets
import tempfile
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Literal

from activeface import protocol
from activeface.client.http import RecognitionClient
from activeface.client.settings import EdgeSettings, RuleCamera
from activeface.config import forwarded_flags
from activeface.errors import ActivefaceError
from activeface.people import people_dirs
from activeface.process import ChildProcess, ServerProcess, free_port
from activeface.protocol import DroneState, SimReset
from activeface.zenoh_session import DEFAULT_DRONE, ZenohSettings, open_session

if TYPE_CHECKING:
    import zenoh


class StackError(ActivefaceError, RuntimeError):
    """The stack could not start, or the sim refused or did not answer a reset."""


@dataclass(frozen=True)
class StackOptions:
    people: list[Path]
    """Person folders, enrolled in this order; they share one people root (the sim's)."""
    setup: Literal[1, 2]
    sim_mode: Literal["lockstep", "realtime"] = "lockstep"
    fps: float | None = None
    """Realtime frame rate (the sim's default when None)."""
    drone: str = DEFAULT_DRONE
    server_port: int | None = None
    """None: a free port."""
    log_dir: Path | None = None
    """Child logs and the server's data dir; None: a temporary directory, removed on exit."""
    sim_env: dict[str, str] = field(default_factory=dict)
    """Extra ``ACTIVEFACE_*`` settings of the sim (e.g. its hires size)."""


class LocalStack:
    """Server + sim on loopback, people enrolled (see the module docstring)."""

    def __init__(self, options: StackOptions) -> None:
        if not options.people:
            raise StackError("a stack needs at least one person")
        self.options = options
        # Checked before any process starts: the sim's people, whose indices resets name.
        # The parents' common folder: with one person, that person's own folder would make the
        # sim a one-person node that takes no person index.
        self._people_root = Path(os.path.commonpath([str(p.parent) for p in options.people]))
        try:
            self._root_people = people_dirs(self._people_root)
        except FileNotFoundError as error:
            raise StackError(str(error)) from None
        strays = [p for p in options.people if p not in self._root_people]
        if strays:
            raise StackError(f"{strays[0]} is not a person of the people root {self._people_root}")
        self.api_key = secrets.token_urlsafe(24)
        self._stack = ExitStack()
        self.logs = Path()
        self.endpoint = ""
        self.server: ServerProcess | None = None
        self._session: zenoh.Session | None = None

    @property
    def child_env(self) -> dict[str, str]:
        """Environment of a child that talks to the server (its admin key)."""
        return {"ACTIVEFACE_API_KEY": self.api_key}

    def client(self, timeout_s: float = 120.0) -> RecognitionClient:
        """A client of the stack's server, with its admin key."""
        return RecognitionClient(self.server_url, api_key=self.api_key, timeout_s=timeout_s)

    def dashboard_url(self) -> str:
        """A link that opens the server's dashboard in a browser (for minutes; the browser then
        keeps a session cookie)."""
        with self.client(timeout_s=10.0) as client:
            return client.dashboard_url()

    @property
    def server_url(self) -> str:
        assert self.server is not None, "the stack is not started"
        return self.server.url

    @property
    def session(self) -> zenoh.Session:
        assert self._session is not None, "the stack is not started"
        return self._session

    def __enter__(self) -> LocalStack:
        try:
            self._start()
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stack.close()

    def _start(self) -> None:
        from activeface.sim.settings import DroneSettings  # the flags of the sim it starts

        options = self.options
        self.logs = options.log_dir or Path(
            self._stack.enter_context(tempfile.TemporaryDirectory(prefix="activeface-stack-"))
        )
        self.logs.mkdir(parents=True, exist_ok=True)
        self.server = self._stack.enter_context(
            ServerProcess(
                self.logs / "data",
                port=options.server_port,
                extra_args=["--people", "simulated"],
                env=self.child_env,
                log_path=self.logs / "server.log",
            )
        )
        self._enroll()
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        sim_args = [
            "sim",
            *forwarded_flags(
                DroneSettings,
                {
                    "drone": options.drone,
                    "human": self._people_root,
                    "mode": options.sim_mode,
                    "setup": options.setup,
                    "zenoh_listen": [self.endpoint],
                    "fps": options.fps,
                },
            ),
        ]
        self._stack.enter_context(
            ChildProcess(sim_args, self.logs / "sim.log", {**self.child_env, **options.sim_env})
        )
        self._session = self._stack.enter_context(
            open_session(ZenohSettings(zenoh_connect=[self.endpoint]))
        )

    def _enroll(self) -> None:
        missing = [p for p in self.options.people if not (p / "gallery.png").is_file()]
        if missing:
            from activeface.sim.reward import write_gallery_images
            from activeface.sim.settings import WorldConfig

            write_gallery_images(missing, WorldConfig())
        with self.client() as client:
            for person in self.options.people:
                client.enroll(person.name, [person / "gallery.png"])

    def reset(
        self,
        person: int,
        distance_m: float,
        arc_deg: float = 0.0,
        seed: int | None = None,
        timeout_s: float = 120.0,
    ) -> DroneState:
        """Start a new sim episode with ``options.people[person]`` and return its first state;
        retried until the sim's queryable answers (it may still be starting)."""
        index = self._root_people.index(self.options.people[person])
        request = SimReset(person=index, distance_m=distance_m, arc_deg=arc_deg, seed=seed)
        key = protocol.key(self.options.drone, protocol.SIM_RESET)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for reply in self.session.get(key, payload=request.to_json_bytes(), timeout=30.0):
                if reply.ok is None:
                    error = reply.err
                    reason = error.payload.to_bytes().decode(errors="replace") if error else "?"
                    raise StackError(f"the sim refused a reset: {reason}")
                return protocol.decode_json(DroneState, reply.ok.payload.to_bytes())
            time.sleep(0.5)
        raise StackError(f"the sim did not answer a reset within {timeout_s:g} s")

    def edge_args(
        self,
        *,
        controller: str,
        target: str,
        target_confidence: float,
        max_steps: int,
        policy: Path | None = None,
        summary: Path | None = None,
        dashboard: bool = False,
        upload_encoding: Literal["jpeg", "png"] = "jpeg",
        rule_camera: RuleCamera = "recognition",
    ) -> list[str]:
        """The ``activeface edge`` command line of one mission against this stack."""
        values = {
            "drone": self.options.drone,
            "server_url": self.server_url,
            "controller": controller,
            "setup": self.options.setup,
            "target": target,
            "target_confidence": target_confidence,
            "max_steps": max_steps,
            "missions": 1,
            "upload_encoding": upload_encoding,
            "rule_camera": rule_camera,
            "zenoh_connect": [self.endpoint],
            "policy": policy,
            "summary_path": summary,
            "dashboard": dashboard or None,
        }
        return ["edge", *forwarded_flags(EdgeSettings, values)]
