"""``activeface bench sim``: renderer speed, live env steps/s and cached env steps/s.

- ``render_fps_policy``: policy-camera frames (400x300) per second, poses along an arc;
- ``render_ms_hires``: one recognition-camera frame (1024x768), median;
- ``env_steps_per_s_live``: the live env (setup 2, uniform random actions: a fifth are *stay*,
  which renders the recognition camera and runs the real recognizer);
- ``env_steps_per_s_cached``: the cached env, same policy, on a small cache built first by the
  real renderer and recognizer (setup 1, 0.5-2.5 m; step cost does not depend on cache size).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from activeface.machine import describe_machine
from activeface.paths import default_cache_dir
from activeface.sim.settings import WorldConfig
from activeface.sim.world import GridPose, Scene, World

CACHED_STEPS = 200_000


def bench_people(humans: Path | None) -> list[Path]:
    from activeface.people import people_dirs
    from activeface.sim.humans import build_people

    if humans is not None:
        return people_dirs(humans)
    root = default_cache_dir() / "bench" / "people"
    if not (root / "seed_0" / "person_00" / "identity.json").exists():
        build_people(seed=0, count=1, out_root=root)
    return people_dirs(root)


def _steps_per_s(step: Callable[[int], Any], actions: np.ndarray) -> float:
    start = time.perf_counter()
    for action in actions:
        step(int(action))
    return len(actions) / (time.perf_counter() - start)


def run_sim_benchmark(humans: Path | None, live_steps: int = 200) -> dict[str, Any]:
    from activeface.sim.env import ActiveFaceEnv, CachedActiveFaceEnv
    from activeface.sim.person_scene import Light
    from activeface.sim.render_cache import CacheSpec, build, person_digest

    people = bench_people(humans)
    config = WorldConfig()
    with World(config) as world:
        world.set_scene(Scene(people[0], 0.0, Light()))
        world.render_policy(GridPose(50, 0))  # load textures before timing
        start = time.perf_counter()
        frames = 50
        for k in range(frames):
            world.render_policy(GridPose(50, k))
        render_fps = frames / (time.perf_counter() - start)
        hires_ms = []
        for k in range(7):
            start = time.perf_counter()
            world.render_hires(GridPose(30, k))
            hires_ms.append((time.perf_counter() - start) * 1000)

    rng = np.random.default_rng(0)
    live = ActiveFaceEnv(people, setup=2, config=config, episode_steps=10**9)
    live.reset(seed=0, options={"distance_m": 2.0})
    live_rate = _steps_per_s(live.step, rng.integers(0, 5, live_steps))
    live.close()

    with tempfile.TemporaryDirectory() as tmp:
        cache_config = WorldConfig(min_distance_m=0.5, max_distance_m=2.5)
        spec = CacheSpec(
            config=cache_config,
            people=people[:1],
            people_sha256=[person_digest(people[0])],
            scenes=[Scene(people[0], 0.0, Light())],
            scene_person=[0],
            arcs=[0],
        )
        for _ in build(Path(tmp), spec):
            pass
        cached = CachedActiveFaceEnv(Path(tmp), setup=1, episode_steps=10**9)
        cached.reset(seed=0)
        cached_rate = _steps_per_s(cached.step, rng.integers(0, 3, CACHED_STEPS))
    return {
        "render_fps_policy": round(render_fps, 1),
        "policy_px": [config.policy_width_px, config.policy_height_px],
        "render_ms_hires": round(statistics.median(hires_ms), 1),
        "hires_px": [config.hires_width_px, config.hires_height_px],
        "env_steps_per_s_live": round(live_rate, 2),
        "env_steps_per_s_cached": round(cached_rate, 0),
        "cached_vs_live": round(cached_rate / live_rate, 0),
        "machine": describe_machine(),
    }
