"""``activeface bench pipeline``: simulated drone (lockstep) + edge + server, over Zenoh and HTTP.

The local stack (:class:`~activeface.client.stack.LocalStack`) runs a real ``activeface server
--people simulated`` (every person enrolled from their gallery image) and a real ``activeface
sim`` in lockstep mode (640x480 recognition camera); for each controller (policy, rule-based,
static) and each episode (person x start distance, in front of the face) the sim is reset and an
:class:`EdgeNode` runs in this process on its own Zenoh session (loopback TCP).

Reported: ``frame_to_cmd_ms`` (frame arrival at the edge to command published; p50/p99 over the
policy controller's commands), ``policy_fps`` / ``rule_fps`` (1 / mean controller latency: the
ONNX policy, or the rule-based agent's face detection at every pose: the recognition camera's
frame asked for on ``camera/hires`` and sent to ``/v1/detect``),
``recognizer_calls_per_episode`` and ``mean_best_confidence`` per controller.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np

from activeface.client.controllers import OnnxPolicy
from activeface.client.edge import EdgeNode, HiresCamera, build_controller
from activeface.client.http import RecognitionClient
from activeface.client.settings import EdgeSettings
from activeface.client.stack import LocalStack, StackOptions
from activeface.machine import describe_machine
from activeface.reporting import progress_console
from activeface.zenoh_session import open_session

DRONE = "bench"
#: The recognition camera of the benchmark's drone: smaller than the default 1024x768 so that
#: the static baseline's stays (one recognition per frame) keep the run short.
HIRES_PX = (640, 480)


def _episode(
    local: LocalStack, controller_name: str, policy: Path, person: int, distance_m: float,
    max_steps: int,
) -> dict[str, Any]:  # fmt: skip
    person_dir = local.options.people[person]
    local.reset(person, distance_m)
    edge_settings = EdgeSettings(
        drone=DRONE, controller=controller_name, policy=policy, setup=local.options.setup,
        server_url=local.server_url, target=person_dir.name, target_confidence=0.3,
        max_steps=max_steps, missions=1, zenoh_connect=[local.endpoint],
    )  # fmt: skip
    with RecognitionClient(
        local.server_url, api_key=local.api_key, timeout_s=30.0, retries=1
    ) as client:
        camera = HiresCamera(edge_settings)
        controller = build_controller(edge_settings, client, camera=camera)
        edge = EdgeNode(edge_settings, controller, client, camera=camera)
        with open_session(edge_settings) as edge_session:
            (summary,) = edge.run(edge_session)
    return {**summary.__dict__, "distance_m": distance_m, "person": person_dir.name}


def run_pipeline_benchmark(
    policy: Path, humans: Path | None, distances_m: list[float], max_steps: int
) -> dict[str, Any]:
    from activeface.reporting import track
    from activeface.sim.bench import bench_people

    people = bench_people(humans)
    setup: Literal[1, 2] = 1 if OnnxPolicy(policy).setup == 1 else 2
    episodes: dict[str, list[dict[str, Any]]] = {"policy": [], "rule": [], "static": []}
    hires = {"ACTIVEFACE_HIRES_WIDTH_PX": str(HIRES_PX[0]),
             "ACTIVEFACE_HIRES_HEIGHT_PX": str(HIRES_PX[1])}  # fmt: skip
    options = StackOptions(people=people, setup=setup, drone=DRONE, sim_env=hires)
    with LocalStack(options) as local:
        jobs = [(c, p, d) for c in episodes for p in range(len(people)) for d in distances_m]
        for controller_name, person, distance_m in track(
            jobs, description="episodes", console=progress_console()
        ):
            episodes[controller_name].append(
                _episode(local, controller_name, policy, person, distance_m, max_steps)
            )
    per_controller = {
        name: {
            "recognizer_calls_per_episode": float(np.mean([e["recognizer_calls"] for e in runs])),
            "success_rate": float(np.mean([e["success"] for e in runs])),
            "mean_best_confidence": float(np.mean([e["best_confidence"] for e in runs])),
            "controller_ms_mean": float(np.mean([e["controller_ms_mean"] for e in runs])),
        }
        for name, runs in episodes.items()
    }
    policy_runs = episodes["policy"]
    return {
        "frame_to_cmd_ms": {
            "p50": float(np.median([e["frame_to_cmd_ms_p50"] for e in policy_runs])),
            "p99": float(np.max([e["frame_to_cmd_ms_p99"] for e in policy_runs])),
        },
        "policy_fps": round(1000 / per_controller["policy"]["controller_ms_mean"], 1),
        "rule_fps": round(1000 / per_controller["rule"]["controller_ms_mean"], 1),
        "recognizer_calls_per_episode": {
            name: stats["recognizer_calls_per_episode"] for name, stats in per_controller.items()
        },
        "controllers": per_controller,
        "policy": str(policy),
        "episodes": {name: len(runs) for name, runs in episodes.items()},
        "distances_m": distances_m,
        "max_steps": max_steps,
        "frames_px": [400, 300],
        "hires_px": list(HIRES_PX),
        "machine": describe_machine(),
    }
