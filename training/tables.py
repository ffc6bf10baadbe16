"""``activeface eval table1|table2``: the paper's Tables I and II with the real recognizer.

Rows: ``static`` (stays where it starts and recognises); ``rule_paper``, the paper's rule-based
agent, and ``rule_search``, ours, which searches where the paper's hovers when it sees no face
(:class:`~activeface.client.controllers.RuleController`, a face detector on every policy frame);
``proposed`` (an exported policy, greedy); ``oracle``, the best confidence reachable within the
budget from each start, from a render cache of the evaluated scenes (:func:`oracle_row`). The
JSON also holds ``rule_based``, an alias of ``rule_search`` for scripts written before the split.

Grids: Table I, setup 1, starts 1-20 m in front of the
person; Table II, setup 2, starts at 3/5/7 m and 0-300 degrees around them. People: built from a
seed (never one a shipped policy trained on); the gallery holds ``gallery`` of them (frontal 1 m
views), the first ``humans`` are evaluated. Each (person, episode k) gets a seeded heading and
light, the same for every method and cell.

Episodes and metrics: :mod:`activeface.training.episodes` (confidence reached = that of the last
recognition within the budget, 0 when wrong). Transports:

- ``local``: the gymnasium env in worker processes (both cores), the service's pipeline in-process;
- ``zenoh``: the deployed path: ``activeface server`` (HTTP), ``activeface sim`` (lockstep) and one
  ``activeface edge`` process per episode, over Zenoh. The harness reads the ``cmd`` and
  ``recognition`` topics like any observer and ends an episode by stopping the edge.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import queue
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from activeface.client.controllers import (
    Box,
    Controller,
    OnnxPolicy,
    PolicyController,
    RuleController,
    StaticController,
    fractions,
)
from activeface.people import ensure_people, people_dirs
from activeface.process import ChildProcess
from activeface.reporting import progress_console
from activeface.sim.person_scene import random_light
from activeface.sim.render_cache import person_digest
from activeface.sim.world import Scene
from activeface.training.episodes import EpisodeTracker, Outcome, run_episode, summarize_cells
from activeface.training.intervals import mean_ci95, paired
from activeface.training.options import EvalOptions
from activeface.training.rows import ALIASES, EDGE_CONTROLLER, PAPER_ROWS
from activeface.training.table_report import write_json


@dataclass(frozen=True)
class Job:
    method: str
    person: int
    distance_m: float
    angle_deg: float
    episode: int


def _scene_seed(seed: int, person: int, episode: int) -> int:
    """One heading and light per (person, episode): every method and cell sees the same. Drawn
    as the sim node's ``sim/reset`` draws them, so both transports show the same scenes."""
    return int(np.random.SeedSequence([seed, person, episode]).generate_state(1)[0] >> 1)


def evaluated_scene(seed: int, person_dir: Path, job: Job) -> Scene:
    """The heading and light of ``job``'s (person, episode), the same for every row."""
    rng = np.random.default_rng(_scene_seed(seed, job.person, job.episode))
    return Scene(person_dir, float(rng.uniform(0, 360)), random_light(rng))


def resolve_people(options: EvalOptions) -> list[Path]:
    """The gallery's people folders (built once per seed and count into the cache dir)."""
    if options.people_dir is not None:
        dirs = people_dirs(options.people_dir)
    else:
        dirs = ensure_people(options.humans_seed, options.gallery)
    if len(dirs) < max(options.humans, 2):
        raise ValueError(f"{len(dirs)} people: need at least {max(options.humans, 2)}")
    return dirs[: max(options.gallery, options.humans)]


# -- local transport: the env in worker processes ------------------------------------------------


class _LocalRunner:
    """One worker's env and controllers (built once per process)."""

    def __init__(self, people: list[Path], options: EvalOptions) -> None:
        from activeface.sim.env import ActiveFaceEnv
        from activeface.sim.reward import simulated_recognizer, threads_per_worker
        from activeface.sim.settings import WorldConfig

        self.options = options
        threads = threads_per_worker(options.workers)
        self.env = ActiveFaceEnv(
            people, setup=options.grid.setup, config=WorldConfig(),
            episode_steps=options.max_steps, recognizer_threads=threads,
        )  # fmt: skip
        detector = simulated_recognizer(options.rule_detector, threads=threads)

        def detect(frame: np.ndarray) -> list[Box]:
            if options.rule_camera == "recognition":
                return self.env.faces_in_view()
            faces = detector.run(frame, embed=False).faces
            boxes = [
                (f.detection.x1, f.detection.y1, f.detection.x2, f.detection.y2) for f in faces
            ]
            return fractions(boxes, frame.shape[1], frame.shape[0])

        self.controllers: dict[str, Controller] = {
            "static": StaticController(options.grid.setup),
            "rule_paper": RuleController(detect, options.grid.setup, search=False),
            "rule_search": RuleController(detect, options.grid.setup),
        }
        if options.policy is not None:
            self.controllers["proposed"] = PolicyController(OnnxPolicy(options.policy))

    def run(self, job: Job) -> Outcome:
        scene = evaluated_scene(self.options.seed, self.env.people[job.person], job)
        return run_episode(
            self.env, self.controllers[job.method], self.options.max_steps,
            self.options.stop_confidence, scene=scene, person=job.person,
            distance_m=job.distance_m, arc_deg=job.angle_deg,
        )  # fmt: skip


_WORKER: _LocalRunner | None = None


def _init_worker(people: list[Path], options: EvalOptions) -> None:
    global _WORKER
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _WORKER = _LocalRunner(people, options)


def _run_job(job: Job) -> tuple[Job, Outcome, float]:
    assert _WORKER is not None
    start = time.perf_counter()
    outcome = _WORKER.run(job)
    return job, outcome, time.perf_counter() - start


def _run_local(
    people: list[Path], options: EvalOptions, jobs: list[Job]
) -> Iterator[tuple[Job, Outcome, float]]:
    if options.workers <= 1:
        _init_worker(people, options)
        yield from map(_run_job, jobs)
        return
    # spawn: PyBullet and ONNX Runtime must not be inherited through fork.
    context = multiprocessing.get_context("spawn")
    with context.Pool(options.workers, _init_worker, (people, options)) as pool:
        yield from pool.imap_unordered(_run_job, jobs)


# -- zenoh transport: the deployed processes -----------------------------------------------------


class _ZenohRunner:
    """The local stack (server, lockstep sim) for the whole run; an edge process per episode."""

    DRONE = "eval"

    def __init__(self, people: list[Path], options: EvalOptions, stack: ExitStack) -> None:
        from activeface import protocol
        from activeface.client.stack import LocalStack, StackOptions

        self.options = options
        self.people = people
        self.local = stack.enter_context(
            LocalStack(
                StackOptions(
                    people=people,
                    setup=options.grid.setup,
                    sim_mode="lockstep",
                    drone=self.DRONE,
                    log_dir=options.log_dir,
                )
            )
        )
        self.events: queue.Queue[tuple[str, bytes]] = queue.Queue()
        for topic in (protocol.CMD, protocol.RECOGNITION, protocol.STATE):
            subscriber = self.local.session.declare_subscriber(
                protocol.key(self.DRONE, topic), self._observer(topic)
            )
            stack.callback(subscriber.undeclare)

    def _observer(self, topic: str) -> Callable[[Any], None]:
        def observe(sample: Any) -> None:
            self.events.put((topic, sample.payload.to_bytes()))

        return observe

    def run(self, job: Job) -> Outcome:
        from activeface.actions import Action
        from activeface.protocol import Command, DroneState, RecognitionEvent, decode_json

        options = self.options
        start = self.local.reset(
            job.person, job.distance_m, job.angle_deg,
            seed=_scene_seed(options.seed, job.person, job.episode),
        )  # fmt: skip
        while not self.events.empty():
            self.events.get_nowait()  # the previous episode's stragglers
        person = self.people[job.person].name
        args = self.local.edge_args(
            controller=EDGE_CONTROLLER[job.method],
            target=person,
            target_confidence=options.stop_confidence or 1.0,
            max_steps=options.max_steps,
            policy=options.policy if job.method == "proposed" else None,
            # Lossless: the service then sees the pixels the local transport recognises.
            upload_encoding="png",
            rule_camera=options.rule_camera,
        )
        tracker = EpisodeTracker(options.max_steps, options.stop_confidence)
        # The lockstep sim re-sends a frame (and its state) while it waits, and the edge
        # answers a repeat with its command again: each frame counts once.
        poses = {start.frame_id: start.pose}
        commands: dict[int, Command] = {}
        moves_seen: set[int] = set()
        last_pose = start.pose
        deadline = time.monotonic() + 60 + options.max_steps * 5.0
        # A loaded machine's recognizer can take seconds: an edge timeout would read as a miss.
        env = {**self.local.child_env, "ACTIVEFACE_HTTP_TIMEOUT_S": "120"}
        with ChildProcess(args, self.local.logs / "edge.log", env) as edge:
            while not tracker.done and edge.returncode is None and time.monotonic() < deadline:
                try:
                    topic, payload = self.events.get(timeout=0.5)
                except queue.Empty:
                    continue
                if topic == "state":
                    observed = decode_json(DroneState, payload)
                    if observed.frame_id >= start.frame_id:
                        poses.setdefault(observed.frame_id, observed.pose)
                        last_pose = observed.pose
                elif topic == "cmd":
                    command = decode_json(Command, payload)
                    if command.frame_id >= start.frame_id and command.frame_id not in commands:
                        commands[command.frame_id] = command
                        tracker.command(
                            Action(command.action), command.recognize,
                            poses.get(command.frame_id, last_pose), command.policy_ms,
                        )  # fmt: skip
                else:
                    event = decode_json(RecognitionEvent, payload)
                    if event.frame_id >= start.frame_id:
                        tracker.recognition(event.confidence if event.identity == person else 0.0)
                # A command (not a hover) moved the drone once the next frame's state is in.
                for frame_id, command in commands.items():
                    if frame_id in moves_seen or frame_id + 1 not in poses:
                        continue
                    moves_seen.add(frame_id)
                    if command.recognize or command.action != Action.STAY:
                        tracker.moved(poses.get(frame_id, last_pose), poses[frame_id + 1])
            edge.stop()
        if edge.returncode not in (0, -15):  # -15: SIGTERM before its handler was installed
            raise RuntimeError(f"the edge failed ({edge.returncode}); see {edge.log_path}")
        return tracker.outcome(last_pose.radius_m, last_pose.arc_deg)

    def timed(self, job: Job) -> tuple[Job, Outcome, float]:
        start = time.perf_counter()
        outcome = self.run(job)
        return job, outcome, time.perf_counter() - start


# -- the whole evaluation ------------------------------------------------------------------------


def check_options(options: EvalOptions) -> None:
    """Raise ValueError for options no evaluation can run with (before anything starts)."""
    grid = options.grid
    if not grid.distances_m or not grid.angles_deg:
        raise ValueError("the grid is empty: give at least one start distance and angle")
    if any(d <= 0 for d in grid.distances_m):
        raise ValueError(f"start distances must be positive, got {list(grid.distances_m)}")
    if options.humans < 1 or options.episodes_per_cell < 1 or options.max_steps < 1:
        raise ValueError("--humans, --episodes-per-cell and --max-steps must be at least 1")
    if options.policy is not None:
        if not options.policy.is_file():
            raise ValueError(f"no policy at {options.policy}")
        try:
            setup = OnnxPolicy(options.policy).setup
        except Exception as error:  # a bad card or ONNX file (ONNX Runtime's own error types)
            raise ValueError(f"{options.policy} is not an exported policy ({error})") from None
        if setup != grid.setup:
            raise ValueError(f"{options.policy} is a setup-{setup} policy; {options.table} is "
                             f"setup {grid.setup}")  # fmt: skip


LOCAL_PATHS = {"people_dir", "oracle_cache", "log_dir"}
"""Options that name folders of the machine that runs the evaluation, left out of its report."""

PARTIAL_EVERY_S = 10.0
"""How often a running evaluation rewrites its partial results."""


def evaluate_table(options: EvalOptions, partial: Path | None = None) -> dict[str, Any]:
    """Every row over the table's grid; the JSON report (one key per row, and ``meta``).

    ``partial``: a JSON file rewritten every :data:`PARTIAL_EVERY_S` while the run goes on, with
    ``{"partial": true, "oracle": ..., "episodes": {row: [...]}}``, so an interrupted run keeps
    what it had (the caller writes the full report over it at the end)."""
    from activeface.reporting import Progress

    check_options(options)
    methods = [m for m in options.methods if m != "oracle" and (m != "proposed" or options.policy)]
    people = resolve_people(options)
    grid = options.grid
    jobs = [
        Job(method, person, float(d), float(a), k)
        for k in range(options.episodes_per_cell)
        for person in range(options.humans)
        for d in grid.distances_m
        for a in grid.angles_deg
        for method in methods
    ]
    runs: dict[str, list[dict[str, Any]]] = {m: [] for m in methods}
    wall_s: dict[str, list[float]] = {m: [] for m in methods}
    started = time.perf_counter()
    report: dict[str, Any] = {}
    if "oracle" in options.methods:
        report["oracle"] = oracle_row(options, people)
    written = time.monotonic()

    def write_partial(force: bool = False) -> None:
        nonlocal written
        if partial is None or (not force and time.monotonic() - written < PARTIAL_EVERY_S):
            return
        done = {"partial": True, "table": options.table, "jobs": len(jobs), "episodes": runs}
        if "oracle" in report:
            done["oracle"] = report["oracle"]
        write_json(done, partial)
        written = time.monotonic()

    write_partial(force=True)
    with ExitStack() as stack, Progress(console=progress_console()) as progress:
        task = progress.add_task(f"{options.table} ({options.transport})", total=len(jobs))
        if options.transport == "local":
            results = _run_local(people, options, jobs)
        else:
            runner = _ZenohRunner(people, options, stack)
            results = map(runner.timed, jobs)
        for job, outcome, episode_s in results:
            runs[job.method].append(
                {"person": job.person, "distance_m": job.distance_m, "angle_deg": job.angle_deg,
                 "episode": job.episode, "wall_s": round(episode_s, 3), **outcome.as_dict()}
            )  # fmt: skip
            wall_s[job.method].append(episode_s)
            progress.advance(task)
            write_partial()
    write_partial(force=True)
    for method in methods:
        cells = summarize_cells(
            runs[method], [float(d) for d in grid.distances_m],
            [float(a) for a in grid.angles_deg], options.max_steps,
        )  # fmt: skip
        controller_ms = float(np.mean([r["controller_ms_mean"] for r in runs[method]]))
        report[method] = {
            "cells": cells,
            "mean_confidence": float(np.mean([c["confidence"] for c in cells])),
            "success_rate": float(np.mean([c["success_rate"] for c in cells])),
            "recognizer_calls_per_episode": float(
                np.mean([r["recognizer_calls"] for r in runs[method]])
            ),
            "wall_s_per_episode": float(np.mean(wall_s[method])),
            "controller_ms_mean": controller_ms,
            # The paper's speed table (its 180 vs 62 FPS): the controller's own decisions.
            "decisions_per_s": round(1000 / controller_ms, 1) if controller_ms > 0 else None,
            "mean_ci95": mean_ci95(runs[method]),
            "episodes": runs[method],
        }
    if "proposed" in runs:
        # The learned row against every other on the same scenes and starts (intervals.py).
        report["proposed"]["paired"] = {
            other: paired(runs["proposed"], report[other]["episodes"])
            for other in report
            if other != "proposed"
        }
    above_oracle = _cells_above_oracle(report)
    for alias, row in ALIASES.items():
        if row in report:
            report[alias] = report[row]
    report["meta"] = {
        "above_oracle": above_oracle,
        # Where things lay on the machine that ran it is no result: the policy by its file name,
        # the people and the oracle's cache by their digests (below, and the oracle row's).
        **options.model_dump(mode="json", exclude={"policy", *LOCAL_PATHS}),
        "policy": options.policy.name if options.policy else None,
        "grid": asdict(grid),
        "people": [p.name for p in people[: options.humans]],
        "gallery_people": [p.name for p in people],
        # Digests, not the folder: a report names no path of the machine it was made on.
        "gallery_people_sha256": [person_digest(p) for p in people],
        "wall_s": round(time.perf_counter() - started, 1),
        "paper_rows": PAPER_ROWS,
        "aliases": ALIASES,
        "metric": "confidence of the last recognition within the budget, 0 when wrong",
    }
    return report


def _cells_above_oracle(report: dict[str, Any]) -> list[dict[str, Any]]:
    """Every (row, cell) whose confidence is above the oracle's for that cell (see
    :data:`activeface.training.table_report.ABOVE_ORACLE_WHY`); empty without an oracle row."""
    if "oracle" not in report:
        return []
    best = {(c["distance_m"], c["angle_deg"]): c["confidence"] for c in report["oracle"]["cells"]}
    return [
        {"method": method, "distance_m": cell["distance_m"], "angle_deg": cell["angle_deg"],
         "confidence": cell["confidence"],
         "oracle": best[(cell["distance_m"], cell["angle_deg"])]}
        for method, row in report.items()
        if method != "oracle"
        for cell in row["cells"]
        if cell["confidence"] > best[(cell["distance_m"], cell["angle_deg"])]
    ]  # fmt: skip


def oracle_row(options: EvalOptions, people: list[Path]) -> dict[str, Any]:
    """The best confidence reachable within ``max_steps`` from each start of the grid, over the
    evaluated scenes: a render cache of exactly those scenes (window recognitions, as the
    training caches, with the reach rule: the same oracle in every cell, see docs/training.md),
    built once per scene digest under the user's cache dir and reused.

    It covers starts to the farthest start + 1 m (capped at the world's 20 m): farther poses
    only shrink the face. It holds no policy frames (the oracle reads none)."""
    from activeface.decision import SIMULATED_CUTOFF_DISTANCE
    from activeface.paths import default_cache_dir
    from activeface.sim.oracle import oracle_cells, oracle_grids, start_index
    from activeface.sim.reach import SIMULATED_REACH
    from activeface.sim.render_cache import CacheSpec, RenderCache, build_with_progress
    from activeface.sim.settings import WorldConfig

    grid = options.grid
    world = WorldConfig()
    config = WorldConfig(max_distance_m=min(world.max_distance_m, max(grid.distances_m) + 1.0))
    scenes, owners = [], []
    for episode in range(options.episodes_per_cell):
        for person in range(options.humans):
            job = Job("oracle", person, 0.0, 0.0, episode)
            scenes.append(evaluated_scene(options.seed, people[person], job))
            owners.append(person)
    spec = CacheSpec(
        config=config, people=people, people_sha256=[person_digest(p) for p in people],
        scenes=scenes, scene_person=owners,
        arcs=[0] if grid.setup == 1 else list(range(config.arc_positions)), observations=False,
        reach=SIMULATED_REACH,
    )  # fmt: skip
    key = hashlib.sha256(spec.portable_json().encode()).hexdigest()
    root = (options.oracle_cache or default_cache_dir() / "oracle") / key[:16]
    started = time.perf_counter()
    build_with_progress(root, spec, options.workers, f"{options.table} oracle cache")
    cache = RenderCache.load(root)
    grids = oracle_grids(
        cache, options.max_steps, SIMULATED_CUTOFF_DISTANCE, list(range(len(scenes)))
    )
    starts = (tuple(map(float, grid.distances_m)), tuple(map(float, grid.angles_deg)))
    cells = oracle_cells(cache, grids, starts)
    # Its best confidence per scene and start, as the other rows' episodes (for the intervals).
    episodes = [
        {"person": owners[scene], "distance_m": distance_m, "angle_deg": angle_deg,
         "episode": scene // options.humans, "confidence": float(grids[scene].confidence[index])}
        for scene in range(len(scenes))
        for distance_m in starts[0]
        for angle_deg in starts[1]
        if (index := start_index(cache, distance_m, angle_deg)) is not None
    ]  # fmt: skip
    return {
        "cells": cells,
        "mean_confidence": float(np.mean([c["confidence"] for c in cells])),
        "success_rate": float(np.mean([c["success_rate"] for c in cells])),
        "mean_ci95": mean_ci95(episodes),
        "episodes": episodes,
        "cache_sha256": key,
        "wall_s": round(time.perf_counter() - started, 1),
        "source": "render cache of the evaluated scenes, face-window recognitions",
    }
