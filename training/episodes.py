"""Evaluation episodes: a controller flies one episode of an env (live or cached).

"Confidence reached" (as in the paper's tables): the confidence of the last recognition (the
last *stay*) within the step budget, 0 when that recognition was not the right person or there
was none. Also reported: success (that confidence > 0), steps to the first correct recognition,
recognizer calls (stays) and the controller's time per frame.

An episode ends at the step budget, at the first correct recognition reaching ``stop_confidence``
(when given, as an edge mission does), when the controller stays (or hovers without recognising,
:attr:`Decision.recognise`) twice in a row at one pose, or when the pose has not changed for
:data:`STUCK_STEPS` steps (e.g. *forward* against the minimum
distance between stays), or when the drone is back at a pose with the controller's memory as it
was there and no recognition since (e.g. the search arc of ``rule_search`` round a person it cannot
see: 72 steps instead of 400): the simulator and the controllers are deterministic, so the rest of
the budget would only repeat the same frames and recognitions (the reported confidence is the same;
the renderer's and recognizer's time is saved). The last rule needs the controller's
:meth:`~activeface.client.controllers.Controller.memory`, which only a local episode sees.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activeface.actions import STEP_BUDGET, Action
from activeface.client.controllers import Controller, Decision
from activeface.decision import confidence
from activeface.sim.env import CachedActiveFaceEnv
from activeface.sim.oracle import oracle_cells, oracle_grids
from activeface.sim.render_cache import RenderCache
from activeface.sim.settings import PAPER_GRID

STUCK_STEPS = 20
"""Steps at one pose after which an episode is over (see the module docstring)."""


@dataclass
class Outcome:
    confidence: float
    success: bool
    steps_to_first_correct: int | None
    recognizer_calls: int
    steps: int
    final_distance_m: float
    final_arc_deg: float
    controller_ms_mean: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class ArgmaxController:
    """A controller from a function frame -> action index (e.g. an SB3 model's predict)."""

    name = "function"

    def __init__(
        self, choose: Callable[[NDArray[np.uint8]], int], actions: Sequence[Action], setup: int
    ) -> None:
        self._choose = choose
        self._actions = actions
        self.setup = setup

    def decide(self, frame: NDArray[np.uint8]) -> Decision:
        start = time.perf_counter()
        action = self._actions[self._choose(frame)]
        return Decision(action, [], (time.perf_counter() - start) * 1000)

    def recognized(self, confidence: float) -> None:
        pass

    def reset(self) -> None:
        pass

    def memory(self) -> object:
        return ()


class EpisodeTracker:
    """The stop rules and the measures of one episode (module docstring), fed what happened
    step by step: by :func:`run_episode` on an env, and by the evaluation's Zenoh harness from
    the ``state``, ``cmd`` and ``recognition`` topics.

    Poses are compared for equality only (an env's grid cell, or a :class:`Pose`)."""

    def __init__(self, max_steps: int, stop_confidence: float | None = None) -> None:
        self.max_steps = max_steps
        self.stop_confidence = stop_confidence
        self.steps = 0
        self.recognizer_calls = 0
        self.confidence = 0.0
        self.first_correct: int | None = None
        self.controller_ms: list[float] = []
        self._last_stay: tuple[object, bool] | None = None  # (pose, recognise) of a stay
        self._stayed_again = False
        self._steps_at_pose = 0
        self._awaiting_recognition = False
        self._reached = False
        self._seen: set[tuple[object, object]] = set()  # (pose, memory) since the last recognition
        self._cycled = False

    def command(
        self,
        action: Action,
        recognize: bool,
        pose: object,
        controller_ms: float,
        memory: object | None = None,
    ) -> None:
        """A command, decided at ``pose``; ``recognise``: for a stay, whether a recognition
        follows (False: a hover); ``memory``: the controller's memory when it decided (None:
        unknown, so no cycle is detected)."""
        self.steps += 1
        self.controller_ms.append(controller_ms)
        if memory is not None:
            seen = (pose, memory)
            self._cycled = self._cycled or seen in self._seen
            self._seen.add(seen)
        if action is Action.STAY:
            stay = (pose, recognize)
            self._stayed_again = stay == self._last_stay
            self._last_stay = stay
            self._awaiting_recognition = recognize
        else:
            self._last_stay = None

    def moved(self, before: object, after: object) -> None:
        """Where a command (not a hover) left the drone."""
        self._steps_at_pose = self._steps_at_pose + 1 if after == before else 0

    def recognition(self, confidence: float) -> None:
        """The confidence reached by the last stay's recognition (0 when it was wrong)."""
        self.recognizer_calls += 1
        self.confidence = confidence
        self._seen.clear()
        self._awaiting_recognition = False
        if confidence > 0 and self.first_correct is None:
            self.first_correct = self.steps
        if self.stop_confidence is not None and confidence >= self.stop_confidence > 0:
            self._reached = True

    @property
    def done(self) -> bool:
        """Whether the episode is over (never while a stay's recognition is outstanding)."""
        if self._awaiting_recognition:
            return False
        return (
            self.steps >= self.max_steps
            or self._reached
            or self._stayed_again
            or self._steps_at_pose >= STUCK_STEPS
            or self._cycled
        )

    def outcome(self, final_distance_m: float, final_arc_deg: float) -> Outcome:
        return Outcome(
            confidence=self.confidence,
            success=self.confidence > 0,
            steps_to_first_correct=self.first_correct,
            recognizer_calls=self.recognizer_calls,
            steps=self.steps,
            final_distance_m=final_distance_m,
            final_arc_deg=final_arc_deg,
            controller_ms_mean=float(np.mean(self.controller_ms)) if self.controller_ms else 0.0,
        )


def run_episode(
    env: Any,
    controller: Controller,
    max_steps: int,
    stop_confidence: float | None = None,
    **options: Any,
) -> Outcome:
    """One episode of ``controller`` in ``env`` (an ActiveFace env) reset with ``options``."""
    frame, info = env.reset(options=options)
    controller.reset()
    tracker = EpisodeTracker(max_steps, stop_confidence)
    while not tracker.done:
        memory = controller.memory()
        decision = controller.decide(frame)
        grid = info["grid"]
        tracker.command(decision.action, decision.recognize, grid, decision.policy_ms, memory)
        if not decision.recognize:
            continue  # a hover: nothing moves and nobody is asked, so the frame stays the same
        frame, reward, _, _, info = env.step(env.actions.index(decision.action))
        tracker.moved(grid, info["grid"])
        if decision.action is not Action.STAY:
            continue
        tracker.recognition(float(reward))
        recognition = info["recognition"]
        # The controller hears what the service would say: the nearest identity's confidence,
        # right or wrong (it cannot know the truth).
        heard = (
            0.0
            if recognition["distance"] is None
            else confidence(recognition["distance"], env.cutoff_distance)
        )
        controller.recognized(heard)
    return tracker.outcome(float(info["distance_m"]), float(info["arc_deg"]))


def summarize_cells(
    runs: list[dict[str, Any]], distances_m: list[float], angles_deg: list[float], max_steps: int
) -> list[dict[str, Any]]:
    """Per (start distance, start angle) means of :class:`Outcome` dicts that carry their
    ``distance_m`` and ``angle_deg``. ``steps``: steps to the first correct recognition, the
    budget ``max_steps`` counted for an episode without one."""
    cells = []
    for distance_m in distances_m:
        for angle_deg in angles_deg:
            cell = [r for r in runs if (r["distance_m"], r["angle_deg"]) == (distance_m, angle_deg)]
            if not cell:
                continue
            first = [r["steps_to_first_correct"] for r in cell]
            cells.append(
                {
                    "distance_m": distance_m,
                    "angle_deg": angle_deg,
                    "confidence": float(np.mean([r["confidence"] for r in cell])),
                    "success_rate": float(np.mean([r["success"] for r in cell])),
                    "steps": float(np.mean([max_steps if s is None else s for s in first])),
                    "recognizer_calls": float(np.mean([r["recognizer_calls"] for r in cell])),
                    "episodes": len(cell),
                }
            )
    return cells


def evaluate_on_cache(
    choose: Callable[[NDArray[np.uint8]], int],
    cache: RenderCache,
    *,
    setup: int,
    scenes: list[int],
    starts_m: list[float],
    angles_deg: list[float] | None = None,
    max_steps: int = STEP_BUDGET,
) -> dict[str, Any]:
    """A quick check during training: every scene x start distance (x start angle for setup 2)
    on a render cache; per-start means and overall, each beside the oracle's (the best any
    policy reaches within ``max_steps`` from the same starts, :mod:`activeface.sim.oracle`):
    ``oracle_confidence`` per cell (None for a start outside the cache), and over the cells
    that have one ``oracle_mean_confidence`` and ``oracle_fraction`` (the policy's mean
    confidence over the oracle's)."""
    env = CachedActiveFaceEnv(cache, setup=setup, episode_steps=max_steps)
    controller = ArgmaxController(choose, env.actions, setup)
    if angles_deg is None:
        angles_deg = list(PAPER_GRID[setup][1])
    runs = [
        {
            "distance_m": distance_m,
            "angle_deg": angle_deg,
            **run_episode(
                env,
                controller,
                max_steps,
                scene_index=scene,
                distance_m=distance_m,
                arc_deg=angle_deg,
            ).as_dict(),
        }
        for distance_m in starts_m
        for angle_deg in angles_deg
        for scene in scenes
    ]
    cells = summarize_cells(runs, starts_m, angles_deg, max_steps)
    grids = oracle_grids(cache, max_steps, env.cutoff_distance, scenes)
    oracle = {
        (c["distance_m"], c["angle_deg"]): c["confidence"]
        for c in oracle_cells(cache, grids, (tuple(starts_m), tuple(angles_deg)))
    }
    for cell in cells:
        # None for a start outside the cache (the env clamps it to the cache's limits).
        cell["oracle_confidence"] = oracle.get((cell["distance_m"], cell["angle_deg"]))
    placed = [c for c in cells if c["oracle_confidence"] is not None]
    oracle_mean = float(np.mean([c["oracle_confidence"] for c in placed])) if placed else 0.0
    placed_mean = float(np.mean([c["confidence"] for c in placed])) if placed else 0.0
    return {
        "episodes": len(runs),
        "max_steps": max_steps,
        "mean_confidence": float(np.mean([c["confidence"] for c in cells])),
        "success_rate": float(np.mean([c["success_rate"] for c in cells])),
        "oracle_mean_confidence": oracle_mean,
        "oracle_fraction": placed_mean / oracle_mean if oracle_mean > 0 else None,
        "cells": cells,
    }
