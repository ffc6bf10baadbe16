"""Evaluation episodes: a controller flies one episode of an env (live or cached).

"Confidence reached" (as in the paper's tables): the confidence of the last recognition (the
last *stay*) within the step budget, 0 when that recognition was not the right person or there
was none. Also reported: success (that confidence > 0), steps to the first correct recognition,
recognizer calls (stays) and the controller's time per frame.

An episode ends at the step budget, at the first correct recognition reaching ``stop_confidence``
(when given, as an edge mission does), when the controller stays (or hovers without recognising,
:attr:`Decision.recognise`) twice in a row at one pose, or when the pose has not changed for
:data:`STUCK_STEPS` steps (e.g. *forward* against the minimum
distance between stays): the simulator and the controllers are deterministic, so the rest of the
budget would only repeat the same frames and recognitions (the reported confidence is the same; the
recognizer's time is saved).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activeface.actions import Action
from activeface.client.controllers import Controller, Decision
from activeface.recognition import confidence
from activeface.sim.env import CachedActiveFaceEnv
from activeface.sim.oracle import PAPER_GRID, oracle_cells, oracle_grids
from activeface.sim.render_cache import RenderCache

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

    def recognised(self, confidence: float) -> None:
        pass

    def reset(self) -> None:
        pass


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
    last_confidence = 0.0
    first_correct: int | None = None
    calls = 0
    step = 0
    previous_stay_grid: tuple[int, int] | None = None
    previous_hover_grid: tuple[int, int] | None = None
    steps_at_pose = 0
    controller_ms: list[float] = []
    for step in range(1, max_steps + 1):
        decision = controller.decide(frame)
        controller_ms.append(decision.policy_ms)
        grid = info["grid"]
        if not decision.recognise:
            # A hover: nothing moves and nobody is asked, so the frame stays the same.
            if previous_hover_grid == grid:
                break
            previous_hover_grid = grid
            continue
        previous_hover_grid = None
        frame, reward, _, _, info = env.step(env.actions.index(decision.action))
        steps_at_pose = steps_at_pose + 1 if info["grid"] == grid else 0
        if decision.action is not Action.STAY:
            previous_stay_grid = None
            if steps_at_pose >= STUCK_STEPS:
                break
            continue
        calls += 1
        last_confidence = float(reward)
        recognition = info["recognition"]
        # The controller hears what the service would say: the nearest identity's confidence,
        # right or wrong (it cannot know the truth).
        heard = (
            0.0
            if recognition["distance"] is None
            else confidence(recognition["distance"], env.cutoff_distance)
        )
        controller.recognised(heard)
        if last_confidence > 0 and first_correct is None:
            first_correct = step
        if stop_confidence is not None and last_confidence >= stop_confidence > 0:
            break
        if previous_stay_grid == grid or steps_at_pose >= STUCK_STEPS:
            break
        previous_stay_grid = grid
    return Outcome(
        confidence=last_confidence,
        success=last_confidence > 0,
        steps_to_first_correct=first_correct,
        recognizer_calls=calls,
        steps=step,
        final_distance_m=float(info["distance_m"]),
        final_arc_deg=float(info["arc_deg"]),
        controller_ms_mean=float(np.mean(controller_ms)) if controller_ms else 0.0,
    )


def summarise_cells(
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
    max_steps: int = 400,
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
    cells = summarise_cells(runs, starts_m, angles_deg, max_steps)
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
