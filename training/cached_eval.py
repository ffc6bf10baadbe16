"""A quick evaluation on a render cache: where does a controller end up recognising the person?

"Confidence reached" (as in the paper's tables): the confidence of the last recognition (the
last *stay*) within the step budget, 0 when that recognition was not the right person (or there
was none). Also: success (that confidence > 0), steps to the first correct recognition, and
recognizer calls (stays).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activeface.actions import Action
from activeface.sim.env import CachedActiveFaceEnv
from activeface.sim.render_cache import RenderCache

Controller = Callable[[NDArray[np.uint8]], int]


def run_episode(
    env: CachedActiveFaceEnv | Any,
    controller: Controller,
    max_steps: int,
    stop_confidence: float | None = None,
    **options: Any,
) -> dict[str, Any]:
    """One episode of ``controller`` in ``env`` (live or cached) from ``options``; with
    ``stop_confidence`` it ends at the first correct recognition at that confidence (as an
    edge mission does), which saves the live recognizer's time."""
    frame, info = env.reset(options=options)
    last_confidence = 0.0
    step = 0
    first_correct: int | None = None
    calls = 0
    for step in range(1, max_steps + 1):
        action = controller(frame)
        frame, reward, _, _, info = env.step(action)
        if env.actions[action] is Action.STAY:
            calls += 1
            last_confidence = float(reward)
            if last_confidence > 0 and first_correct is None:
                first_correct = step
            if stop_confidence is not None and last_confidence >= stop_confidence > 0:
                break
    return {
        "confidence": last_confidence,
        "success": last_confidence > 0,
        "steps_to_first_correct": first_correct,
        "recognizer_calls": calls,
        "steps": step,
        "final_distance_m": info["distance_m"],
    }


def evaluate_on_cache(
    controller: Controller,
    cache: RenderCache,
    *,
    setup: int,
    scenes: list[int],
    starts_m: list[float],
    angles_deg: list[float] | None = None,
    max_steps: int = 400,
) -> dict[str, Any]:
    """Every scene x start distance (x start angle for setup 2); per-start means and overall."""
    env = CachedActiveFaceEnv(cache, setup=setup, episode_steps=max_steps)
    if angles_deg is None:
        angles_deg = [0.0] if setup == 1 else [0.0, 60.0, 120.0, 180.0, 240.0, 300.0]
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
            ),
        }
        for distance_m in starts_m
        for angle_deg in angles_deg
        for scene in scenes
    ]
    cells = summarise_cells(runs, starts_m, angles_deg)
    return {
        "episodes": len(runs),
        "max_steps": max_steps,
        "mean_confidence": float(np.mean([c["confidence"] for c in cells])),
        "success_rate": float(np.mean([c["success_rate"] for c in cells])),
        "cells": cells,
    }


def summarise_cells(
    runs: list[dict[str, Any]], distances_m: list[float], angles_deg: list[float]
) -> list[dict[str, Any]]:
    """Per (start distance, start angle) means of :func:`run_episode` results that carry their
    ``distance_m`` and ``angle_deg``."""
    cells = []
    for distance_m in distances_m:
        for angle_deg in angles_deg:
            cell = [r for r in runs if (r["distance_m"], r["angle_deg"]) == (distance_m, angle_deg)]
            cells.append(
                {
                    "distance_m": distance_m,
                    "angle_deg": angle_deg,
                    "confidence": float(np.mean([r["confidence"] for r in cell])),
                    "success_rate": float(np.mean([r["success"] for r in cell])),
                    "steps": float(np.mean([r["steps"] for r in cell])),
                    "recognizer_calls": float(np.mean([r["recognizer_calls"] for r in cell])),
                }
            )
    return cells
