"""``activeface eval live``: an exported policy in the live simulator on people it never saw.

Each episode: one person (frontal heading), a start distance (and angle for setup 2), the
policy run greedily by ONNX Runtime on the live env's frames (real renders, the real recognizer
for every *stay*, the gallery holding all people given); it ends at the first correct
recognition at ``stop_confidence`` or after ``max_steps``. Reported per start: the confidence
reached (of the last recognition), success, steps and recognizer calls.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import track

from activeface.client.controllers import OnnxPolicy
from activeface.people import people_dirs
from activeface.sim.env import ActiveFaceEnv
from activeface.sim.person_scene import Light
from activeface.sim.world import Scene, WorldConfig
from activeface.training.cached_eval import run_episode, summarise_cells


def evaluate_live(
    policy_path: Path,
    humans: Path,
    *,
    people: int,
    distances_m: list[float],
    angles_deg: list[float],
    max_steps: int,
    stop_confidence: float,
) -> dict[str, Any]:
    policy = OnnxPolicy(policy_path)
    dirs = people_dirs(humans)
    env = ActiveFaceEnv(dirs, setup=policy.setup, config=WorldConfig(), episode_steps=max_steps)
    started = time.perf_counter()

    def controller(frame: np.ndarray) -> int:
        return int(np.argmax(policy.probs(frame)))

    jobs = [
        (p, d, a) for p in range(min(people, len(dirs))) for d in distances_m for a in angles_deg
    ]
    runs = []
    for person, distance_m, angle_deg in track(jobs, description="live episodes"):
        scene = Scene(dirs[person], 0.0, Light())
        result = run_episode(
            env, controller, max_steps, stop_confidence,
            scene=scene, person=person, distance_m=distance_m, arc_deg=angle_deg,
        )  # fmt: skip
        runs.append({"person": person, "distance_m": distance_m, "angle_deg": angle_deg, **result})
    env.close()
    cells = summarise_cells(runs, distances_m, angles_deg)
    return {
        "policy": str(policy_path),
        "humans": str(humans),
        "people": min(people, len(dirs)),
        "gallery": len(dirs),
        "max_steps": max_steps,
        "stop_confidence": stop_confidence,
        "mean_confidence": float(np.mean([c["confidence"] for c in cells])),
        "success_rate": float(np.mean([r["success"] for r in runs])),
        "wall_s": round(time.perf_counter() - started, 1),
        "cells": cells,
        "episodes": runs,
    }
