"""``activeface bench pipeline``: simulated drone (lockstep) + edge + server, over Zenoh and HTTP.

For each controller (policy, rule-based, static) and each episode (person x start distance, in
front of the face), a :class:`DroneNode` and an :class:`EdgeNode` run in this process on their
own Zenoh sessions (loopback TCP) and the edge calls a real ``activeface server --people
simulated`` child process, whose gallery holds every person's frontal 1 m recognition frame.

Reported: ``frame_to_cmd_ms`` (frame arrival at the edge to command published; p50/p99 over the
policy controller's commands), ``policy_fps`` / ``rule_fps`` (1 / mean controller latency: the
ONNX policy, or the rule-based agent's per-frame face detection through ``/v1/detect``),
``recognizer_calls_per_episode`` and ``mean_best_confidence`` per controller.
"""

from __future__ import annotations

import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np

from activeface.client.controllers import OnnxPolicy
from activeface.client.edge import EdgeNode, EdgeSettings, build_controller
from activeface.client.http import RecognitionClient
from activeface.machine import describe_machine
from activeface.process import ServerProcess, free_port
from activeface.reporting import progress_console
from activeface.sim.drone import DroneNode, DroneSettings
from activeface.sim.person_scene import Light
from activeface.sim.world import GridPose, Scene, World, WorldConfig
from activeface.zenoh_session import ZenohSettings, open_session

API_KEY = "bench-pipeline-key"
#: The recognition camera of the benchmark's drone: smaller than the default 1024x768 so that
#: the static baseline's stays (one recognition per frame) keep the run short.
HIRES_PX = (640, 480)


def _enroll(server: ServerProcess, people: list[Path]) -> None:
    config = WorldConfig(hires_width_px=HIRES_PX[0], hires_height_px=HIRES_PX[1])
    with World(config) as world, RecognitionClient(server.url, api_key=API_KEY) as client:
        for person_dir in people:
            world.set_scene(Scene(person_dir, 0.0, Light()))
            client.enroll(person_dir.name, [world.render_hires(GridPose(10, 0))])


def _episode(
    controller_name: str, policy: Path, setup: int, person_dir: Path, distance_m: float,
    server_url: str, max_steps: int,
) -> dict[str, Any]:  # fmt: skip
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    drone_settings = DroneSettings(
        drone="bench", human=person_dir, setup=setup, distance_m=distance_m, arc_deg=0.0,
        hires_width_px=HIRES_PX[0], hires_height_px=HIRES_PX[1], zenoh_listen=[endpoint],
    )  # fmt: skip
    edge_settings = EdgeSettings(
        drone="bench", controller=controller_name, policy=policy, setup=setup,
        server_url=server_url, target=person_dir.name, target_confidence=0.3,
        max_steps=max_steps, missions=1, zenoh_connect=[endpoint],
    )  # fmt: skip
    drone = DroneNode(drone_settings, person_dir)
    client = RecognitionClient(server_url, timeout_s=30.0, retries=1)
    edge = EdgeNode(edge_settings, build_controller(edge_settings, client), client)
    with open_session(drone_settings) as drone_session:
        thread = threading.Thread(target=drone.run, args=(drone_session,), daemon=True)
        thread.start()
        with open_session(ZenohSettings(zenoh_connect=[endpoint])) as edge_session:
            (summary,) = edge.run(edge_session)
        drone.stop()
        thread.join(timeout=30)
    drone.close()
    client.close()
    return {**summary.__dict__, "distance_m": distance_m, "person": person_dir.name}


def run_pipeline_benchmark(
    policy: Path, humans: Path | None, distances_m: list[float], max_steps: int
) -> dict[str, Any]:
    from rich.progress import track

    from activeface.sim.bench import bench_people

    people = bench_people(humans)
    setup = OnnxPolicy(policy).setup
    episodes: dict[str, list[dict[str, Any]]] = {"policy": [], "rule": [], "static": []}
    with tempfile.TemporaryDirectory() as tmp, ServerProcess(
        Path(tmp) / "server", extra_args=["--people", "simulated"],
        env={"ACTIVEFACE_API_KEY": API_KEY},
    ) as server:  # fmt: skip
        _enroll(server, people)
        jobs = [(c, p, d) for c in episodes for p in people for d in distances_m]
        for controller_name, person_dir, distance_m in track(
            jobs, description="episodes", console=progress_console()
        ):
            episodes[controller_name].append(
                _episode(
                    controller_name, policy, setup, person_dir, distance_m, server.url, max_steps
                )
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
