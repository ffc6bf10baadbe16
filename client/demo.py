"""``activeface demo``: the whole system on one machine, over the paths a deployment uses.

1. people: ``activeface humans build`` (kept in the cache dir by seed and count) and each
   person's gallery image (``humans gallery``: frontal, 1 m);
2. the recognition server (``--people simulated``, SQLite gallery in a temporary data dir),
   enrolled with those images over HTTP;
3. the simulated drone (``activeface sim``, realtime mode) on a loopback Zenoh endpoint;
4. per mission: a random person and start pose set through the sim's ``sim/reset`` query, then
   one ``activeface edge`` process flies the mission with the shipped policy, looking for that
   person, and feeds the server's live dashboard;
5. a table and, with ``--json``, the results; every child process is stopped at the end, on
   Ctrl-C or on SIGTERM (and gets SIGTERM from Linux should the demo itself be killed).

Every process is a real ``activeface`` command; the demo talks to them only through Zenoh and
HTTP, as a user's own tooling would.
"""

from __future__ import annotations

import json
import shutil
import signal
import tempfile
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from types import FrameType

import numpy as np
from rich.console import Console
from rich.table import Table

from activeface.client.settings import DemoSettings
from activeface.client.stack import LocalStack, StackOptions
from activeface.errors import ActivefaceError
from activeface.people import cached_people_root, people_dirs
from activeface.policies import shipped_policy
from activeface.process import ChildProcess
from activeface.protocol import DroneState

DRONE = "demo"


@dataclass
class Mission:
    person: str
    recognized_as: str | None
    confidence: float
    steps: int
    recognizer_calls: int
    start_distance_m: float
    start_arc_deg: float
    correct: bool
    wall_s: float
    frame_to_cmd_ms_p50: float | None
    recognition_ms_p50: float | None


class DemoError(ActivefaceError, RuntimeError):
    """The demo could not set itself up (a child failed to start, no policy, …)."""


def _people(settings: DemoSettings, logs: Path, console: Console) -> list[Path]:
    """The people folders, each with its ``gallery.png``; built once per seed and count."""
    root = settings.people_dir
    if root is None:
        root = cached_people_root(settings.humans_seed, settings.humans)
        name = root.name
        if not root.is_dir():
            building = root.with_name(name + ".partial")
            shutil.rmtree(building, ignore_errors=True)
            with console.status(f"generating {settings.humans} people ({name})…"):
                _run_to_end(
                    ["humans", "build", "--count", str(settings.humans),
                     "--seed", str(settings.humans_seed), "--out", str(building)],
                    logs / "humans-build.log", timeout_s=1800,
                )  # fmt: skip
            building.rename(root)
    people = people_dirs(root)[: settings.humans]
    if not people:
        raise DemoError(f"no people under {root}")
    if not all((p / "gallery.png").is_file() for p in people):
        with console.status("rendering the gallery images…"):
            _run_to_end(["humans", "gallery", str(root)], logs / "humans-gallery.log", 600)
    return people


def _run_to_end(
    args: list[str], log_path: Path, timeout_s: float, env: dict[str, str] | None = None
) -> None:
    with ChildProcess(args, log_path, env) as child:
        status = child.wait(timeout_s)
    if status != 0:
        raise DemoError(f"`activeface {' '.join(args)}` failed ({status}); see {log_path}")


def _telemetry_p50(local: LocalStack, series: str) -> float | None:
    """The p50 of a dashboard series (all points of this run: the server started with it)."""
    with local.client(timeout_s=10.0) as client:
        found = client.telemetry().series.get(series)
    return round(float(np.percentile(found.value, 50)), 3) if found and found.value else None


def run(settings: DemoSettings) -> int:
    console = Console(width=None if Console().is_terminal else 120)
    policy = settings.policy or shipped_policy(f"setup{settings.setup}")
    if settings.controller == "policy" and not policy.is_file():
        raise DemoError(
            f"no policy at {policy} (setup {settings.setup}): pass --policy, or --controller rule"
        )
    if settings.min_distance_m > settings.max_distance_m:
        raise DemoError("--min-distance-m is larger than --max-distance-m")
    interrupted = False

    def on_sigterm(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt  # unwinds the ExitStack below: every child is stopped

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    missions: list[Mission] = []
    try:
        with ExitStack() as stack:
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="activeface-demo-")))
            logs = settings.log_dir or tmp / "logs"
            logs.mkdir(parents=True, exist_ok=True)
            people = _people(settings, logs, console)
            with console.status("starting the server (loading the models), enrolling, the sim…"):
                local = stack.enter_context(
                    LocalStack(
                        StackOptions(
                            people=people,
                            setup=settings.setup,
                            sim_mode="realtime",
                            fps=settings.fps,
                            drone=DRONE,
                            server_port=settings.port or None,
                            log_dir=logs,
                        )
                    )
                )
            # One line, never wrapped: tests and scripts read the link from the output.
            console.print(f"dashboard: [bold]{local.dashboard_url()}[/bold]", soft_wrap=True)
            rng = np.random.default_rng(settings.seed)
            for index in range(settings.episodes):
                person_index = int(rng.integers(len(people)))
                distance_m = float(rng.uniform(settings.min_distance_m, settings.max_distance_m))
                arc_deg = 0.0 if settings.setup == 1 else float(rng.uniform(0, 360))
                with console.status(f"mission {index + 1}/{settings.episodes}: starting the sim…"):
                    state = local.reset(
                        person_index, distance_m, arc_deg, seed=int(rng.integers(1 << 31))
                    )
                name = state.person
                label = (
                    f"mission {index + 1}/{settings.episodes}: looking for {name} from "
                    f"{state.pose.radius_m:.1f} m, {state.pose.arc_deg:.0f} deg…"
                )
                with console.status(label):
                    missions.append(_fly(settings, policy, local, name, state, logs))
                mission = missions[-1]
                mark = "[green]ok[/green]" if mission.correct else "[red]MISSED[/red]"
                console.print(
                    f"{mark} mission {index + 1}: {name} -> {mission.recognized_as} "
                    f"({mission.confidence:.2f}) in {mission.steps} steps, {mission.wall_s:.1f} s"
                )
            latency = {
                "frame_to_cmd_ms_p50": _telemetry_p50(local, "frame_to_cmd_ms"),
                "recognition_ms_p50": _telemetry_p50(local, "recognition_ms"),
            }
            dashboard_url = f"{local.server_url}/dashboard"
    except KeyboardInterrupt:
        interrupted = True
    finally:
        signal.signal(signal.SIGTERM, previous)
    if interrupted:
        console.print("[yellow]interrupted: every child process was stopped[/yellow]")
        return 130
    _print_table(console, missions, latency, dashboard_url)
    if settings.json_path is not None:
        report = {
            "missions": [asdict(m) for m in missions],
            "latency": latency,
            "dashboard": dashboard_url,
            "setup": settings.setup,
            "controller": settings.controller,
        }
        settings.json_path.write_text(json.dumps(report, indent=2))
    return 0 if all(m.correct for m in missions) else 1


def _fly(
    settings: DemoSettings,
    policy: Path,
    local: LocalStack,
    person: str,
    start: DroneState,
    logs: Path,
) -> Mission:
    """One mission: an edge process looking for ``person`` until found or out of steps."""
    summary_path = logs / f"mission-{start.frame_id}.jsonl"
    args = local.edge_args(
        controller=settings.controller,
        target=person,
        target_confidence=settings.target_confidence,
        max_steps=settings.max_steps,
        policy=policy if settings.controller == "policy" else None,
        summary=summary_path,
        dashboard=True,
    )
    # Generous: a rule-based mission recognises on many frames at ~0.3-2 s each.
    _run_to_end(args, logs / "edge.log", 60 + settings.max_steps * 3.0, local.child_env)
    summary = json.loads(summary_path.read_text().splitlines()[-1])
    return Mission(
        person=person,
        recognized_as=summary["identity"],
        confidence=summary["best_confidence"],
        steps=summary["steps"],
        recognizer_calls=summary["recognizer_calls"],
        start_distance_m=start.pose.radius_m,
        start_arc_deg=start.pose.arc_deg,
        correct=summary["identity"] == person,
        wall_s=summary["wall_s"],
        frame_to_cmd_ms_p50=summary["frame_to_cmd_ms_p50"],
        recognition_ms_p50=summary["recognition_ms_p50"],
    )


def _print_table(
    console: Console,
    missions: list[Mission],
    latency: dict[str, float | None],
    dashboard_url: str,
) -> None:
    table = Table(title="activeface demo: missions")
    headers = ("person", "recognised as", "conf.", "steps", "recog. calls", "frame→cmd p50 ms",
               "recog. p50 ms", "correct")  # fmt: skip
    for column in headers:
        table.add_column(column, no_wrap=True)

    def ms(value: float | None) -> str:
        return "-" if value is None else f"{value:.1f}"

    for m in missions:
        table.add_row(
            m.person, str(m.recognized_as), f"{m.confidence:.3f}", str(m.steps),
            str(m.recognizer_calls), ms(m.frame_to_cmd_ms_p50), ms(m.recognition_ms_p50),
            "yes" if m.correct else "NO",
        )  # fmt: skip
    console.print(table)
    console.print(
        f"frame → command p50 {ms(latency['frame_to_cmd_ms_p50'])} ms · recognition round trip "
        f"p50 {ms(latency['recognition_ms_p50'])} ms · dashboard was at {dashboard_url}"
    )
