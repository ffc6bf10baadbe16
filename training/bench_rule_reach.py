"""``activeface bench rule-reach``: how far the rule agents see, on each camera they can use.

For each evaluation person (``humans build --seed 2``, as the tables) and each start distance,
the drone in front of the face (or at ``angles_deg``) in the person's first evaluated scene (the
seeded heading and light of :func:`activeface.training.tables.evaluated_scene`):

- ``recognition``: the recognizer's own detector (``hog+mmod``, upsampled once) on the
  recognition camera at that pose (:func:`activeface.sim.reward.faces_at`, the face window);
- ``policy``: ``--rule-detector`` (HOG, upsampled once) on the 400x300 policy frame.

Reported per camera and distance: the share of frames with a face found, and the milliseconds a
detection took (the render included), the rule agents' cost per pose on that camera.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from activeface.machine import describe_machine
from activeface.training.options import RuleReachOptions


def measure_rule_reach(options: RuleReachOptions) -> dict[str, Any]:
    from activeface.people import ensure_people
    from activeface.reporting import progress_console, track
    from activeface.sim.reward import faces_at, simulated_recognizer
    from activeface.sim.settings import RADIUS_STEP_M, WorldConfig
    from activeface.sim.world import GridPose, World
    from activeface.training.tables import Job, evaluated_scene

    people = ensure_people(options.humans_seed, options.humans)
    config = WorldConfig()
    recognizer = simulated_recognizer()
    policy_detector = simulated_recognizer(options.rule_detector)
    found: dict[str, dict[float, list[bool]]] = {"recognition": {}, "policy": {}}
    cost_ms: dict[str, list[float]] = {"recognition": [], "policy": []}
    poses = [(p, d, a) for p in range(len(people)) for d in options.distances_m
             for a in options.angles_deg]  # fmt: skip
    with World(config) as world:
        for person, distance_m, angle_deg in track(
            poses, description="rule reach", console=progress_console()
        ):
            job = Job("rule_reach", person, distance_m, angle_deg, 0)
            world.set_scene(evaluated_scene(options.seed, people[person], job))
            grid = GridPose(
                round(distance_m / RADIUS_STEP_M), round(angle_deg / config.arc_step_deg)
            )
            start = time.perf_counter()
            seen = bool(faces_at(world, recognizer, grid))
            cost_ms["recognition"].append((time.perf_counter() - start) * 1000)
            found["recognition"].setdefault(distance_m, []).append(seen)
            start = time.perf_counter()
            frame = world.render_policy(grid)
            seen = bool(policy_detector.run(frame, embed=False).faces)
            cost_ms["policy"].append((time.perf_counter() - start) * 1000)
            found["policy"].setdefault(distance_m, []).append(seen)
    return {
        camera: {
            "found_share": {f"{d:g}": round(float(np.mean(v)), 3) for d, v in by_distance.items()},
            "reach_m": max((d for d, v in by_distance.items() if all(v)), default=None),
            "ms_per_pose": round(float(np.median(cost_ms[camera])), 1),
        }
        for camera, by_distance in found.items()
    } | {
        "people": len(people),
        "humans_seed": options.humans_seed,
        "angles_deg": list(options.angles_deg),
        "machine": describe_machine(),
    }
