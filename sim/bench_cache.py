"""``activeface bench cache``: face-window recognition against the full frame, and cache speed.

1. Parity, on ``poses`` random poses of people of one seed (0.5-8 m, random heading and
   light, an arc within +-``max_arc_deg`` of the face: any arc by default; 90 keeps to the
   half a face can be seen from, a stricter check since from behind neither finds a face),
   each run three ways by the same recognizer against the same gallery (every
   person's frontal 1 m full frame): the full 1024x768 frame (the deployed truth), the face
   window (:meth:`World.render_hires_window`), and the full frame less its left pixel column,
   whose difference from the full frame is the pipeline's own framing noise. Figures:

   - ``agreement``: poses where window and full agree on "recognised as the right person";
   - ``median_abs_reward_diff_recognized``: median |reward(window) - reward(full)| over the poses
     either recognised; ``framing_noise_median_abs_reward_diff``: the same for crop vs full;
   - ``bin_mean_reward_max_diff``: largest |mean reward difference| over 1 m distance bins;
   - ``pixel_equal_fraction_min`` / ``_mean``: pixels (all three channels) of the window equal
     to the centred crop of the full render;
   - ``window_pose_ms`` / ``full_pose_ms``: mean render + recognition time of a pose, per worker
     with every worker busy (``workers`` processes).

2. Speed: a setup-2 scene (0.5-8 m x 72 arcs, observations at ``obs_size``, window recognition)
   and a setup-1 scene (0.5-20 m, arc 0) built by :func:`activeface.sim.render_cache.build` on
   ``workers`` processes into a temporary directory: ``setup2_scene_s``, ``setup1_scene_s``.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activeface.decision import SIMULATED_CUTOFF_DISTANCE
from activeface.machine import describe_machine
from activeface.reporting import progress_console
from activeface.sim.person_scene import Light, random_light
from activeface.sim.reward import Recognition, recognize_at
from activeface.sim.settings import RADIUS_STEP_M, WorldConfig
from activeface.sim.world import GridPose, Scene, centered_crop

#: The parity poses' distance range (m): where setup 2 flies and faces are found.
PARITY_DISTANCE_M = (0.5, 8.0)


@dataclass(frozen=True)
class PoseCheck:
    """One pose recognised three ways (rewards by eq. 3) and timed."""

    distance_m: float
    reward_full: float
    reward_window: float
    reward_crop: float
    pixel_equal_fraction: float
    full_ms: float
    window_ms: float


_worker: dict[str, Any] = {}


def _init_worker(people: list[Path], config: WorldConfig, workers: int) -> None:
    from activeface.sim.reward import (
        SimulatedRecognizer,
        gallery_embeddings,
        simulated_recognizer,
        threads_per_worker,
    )
    from activeface.sim.world import World

    world = World(config)
    recognizer = simulated_recognizer(threads=threads_per_worker(workers))
    # Frames without a face run MMOD too: build its full-frame session before any timing.
    recognizer.run(np.zeros((config.hires_height_px, config.hires_width_px, 3), np.uint8))
    _worker["world"] = world
    _worker["recognizer"] = SimulatedRecognizer(
        recognizer, gallery_embeddings(world, people, recognizer)
    )


def _check_pose(job: tuple[int, Scene, GridPose]) -> PoseCheck:
    person, scene, grid = job
    world = _worker["world"]
    recognizer = _worker["recognizer"]
    world.set_scene(scene)
    world.render_policy(grid)  # the person's mesh and texture load outside the timings

    def reward(recognition: Recognition) -> float:
        return recognition.reward(person, SIMULATED_CUTOFF_DISTANCE)

    start = time.perf_counter()
    reward_full = reward(recognize_at(world, recognizer, grid, "full"))
    full_ms = (time.perf_counter() - start) * 1000
    start = time.perf_counter()
    reward_window = reward(recognize_at(world, recognizer, grid, "window"))
    window_ms = (time.perf_counter() - start) * 1000
    # The same renders again, untimed, for the pixel and framing checks (renders are
    # deterministic).
    full = world.render_hires(grid)
    window = world.render_hires_window(grid)
    crop = np.ascontiguousarray(full[:, 1:])
    expected = centered_crop(full, window.shape[1], window.shape[0])
    return PoseCheck(
        distance_m=grid.distance_m,
        reward_full=reward_full,
        reward_window=reward_window,
        reward_crop=reward(recognizer.recognize(crop)),
        pixel_equal_fraction=float(np.all(window == expected, axis=2).mean()),
        full_ms=full_ms,
        window_ms=window_ms,
    )


def parity_jobs(
    people: list[Path], config: WorldConfig, poses: int, seed: int, max_arc_deg: float
) -> list[tuple[int, Scene, GridPose]]:
    """``poses`` random (person index, scene, pose) triples: a distance in
    :data:`PARITY_DISTANCE_M`, an arc within +-``max_arc_deg`` of the face (180: anywhere),
    a random heading and light."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xBE4C]))
    low, high = (round(d / RADIUS_STEP_M) for d in PARITY_DISTANCE_M)
    arc_limit = int(max_arc_deg // config.arc_step_deg)
    jobs = []
    for _ in range(poses):
        person = int(rng.integers(len(people)))
        scene = Scene(people[person], round(float(rng.uniform(0, 360)), 3), random_light(rng))
        arc = int(rng.integers(-arc_limit, arc_limit + 1)) % config.arc_positions
        jobs.append((person, scene, GridPose(int(rng.integers(low, high + 1)), arc)))
    return jobs


def check_poses(
    people: list[Path],
    config: WorldConfig,
    poses: int,
    seed: int,
    workers: int,
    max_arc_deg: float = 180.0,
) -> Iterator[PoseCheck]:
    """:func:`_check_pose` on :func:`parity_jobs` on ``workers`` processes, as each lands."""
    jobs = parity_jobs(people, config, poses, seed, max_arc_deg)
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers, _init_worker, (people, config, workers)) as pool:
        yield from pool.imap_unordered(_check_pose, jobs)


def parity_summary(checks: list[PoseCheck]) -> dict[str, float]:
    """The parity figures of the module docstring over ``checks``."""
    full = np.array([c.reward_full for c in checks])
    window = np.array([c.reward_window for c in checks])
    crop = np.array([c.reward_crop for c in checks])
    distance_m = np.array([c.distance_m for c in checks])

    def median_abs_diff(other: NDArray[np.float64]) -> float:
        either = (full > 0) | (other > 0)
        return float(np.median(np.abs(other - full)[either])) if either.any() else 0.0

    bins = np.floor(distance_m).astype(int)
    bin_diffs = [abs(window[bins == b].mean() - full[bins == b].mean()) for b in np.unique(bins)]
    pixels = np.array([c.pixel_equal_fraction for c in checks])
    return {
        "poses": len(checks),
        "agreement": round(float(((full > 0) == (window > 0)).mean()), 4),
        "median_abs_reward_diff_recognized": round(median_abs_diff(window), 4),
        "bin_mean_reward_max_diff": round(float(max(bin_diffs)), 4),
        "framing_noise_median_abs_reward_diff": round(median_abs_diff(crop), 4),
        "framing_noise_agreement": round(float(((full > 0) == (crop > 0)).mean()), 4),
        "recognized_full": round(float((full > 0).mean()), 4),
        "recognized_window": round(float((window > 0).mean()), 4),
        "pixel_equal_fraction_min": round(float(pixels.min()), 5),
        "pixel_equal_fraction_mean": round(float(pixels.mean()), 5),
        "window_pose_ms": round(float(np.mean([c.window_ms for c in checks])), 1),
        "full_pose_ms": round(float(np.mean([c.full_ms for c in checks])), 1),
    }


def time_scene_build(
    people: list[Path], config: WorldConfig, setup: int, workers: int
) -> tuple[float, int]:
    """(seconds, poses) to build one scene of the first person (window recognition) from
    scratch on ``workers`` processes (the gallery, computed once per cache, not timed)."""
    from activeface.sim.render_cache import build, plan_cache, prepare

    # The whole gallery, one scene: the first person facing +x in the default light.
    spec = dataclasses.replace(
        plan_cache(config, people, setup=setup),
        scenes=[Scene(people[0], 0.0, Light())],
        scene_person=[0],
    )
    with tempfile.TemporaryDirectory() as tmp:
        prepare(Path(tmp), spec)
        start = time.perf_counter()
        poses = sum(build(Path(tmp), spec, workers=workers))
        return time.perf_counter() - start, poses


def run_cache_benchmark(
    humans_seed: int,
    *,
    people_count: int = 4,
    poses: int = 400,
    seed: int = 0,
    workers: int = 2,
    obs_size: tuple[int, int] = (160, 120),
    max_arc_deg: float = 180.0,
) -> dict[str, Any]:
    """The report of the module docstring (people of ``humans_seed`` built once, cached)."""
    from rich.progress import track

    from activeface.people import ensure_people

    people = ensure_people(humans_seed, people_count)
    config = WorldConfig()
    checks = list(
        track(
            check_poses(people, config, poses, seed, workers, max_arc_deg),
            total=poses,
            description="window vs full frame",
            console=progress_console(),
        )
    )
    width_px, height_px = obs_size
    setup2_config = WorldConfig(
        observation_width_px=width_px,
        observation_height_px=height_px,
        min_distance_m=PARITY_DISTANCE_M[0],
        max_distance_m=PARITY_DISTANCE_M[1],
    )
    setup2_s, setup2_poses = time_scene_build(people, setup2_config, 2, workers)
    setup1_config = WorldConfig(observation_width_px=width_px, observation_height_px=height_px)
    setup1_s, setup1_poses = time_scene_build(people, setup1_config, 1, workers)
    summary = parity_summary(checks)
    return {
        **summary,
        "setup2_scene_s": round(setup2_s, 1),
        "setup1_scene_s": round(setup1_s, 1),
        "setup2_scene_poses": setup2_poses,
        "setup1_scene_poses": setup1_poses,
        "window_speedup": round(summary["full_pose_ms"] / summary["window_pose_ms"], 1),
        "max_arc_deg": max_arc_deg,
        "humans_seed": humans_seed,
        "people": len(people),
        "workers": workers,
        "obs_px": list(obs_size),
        "hires_px": [config.hires_width_px, config.hires_height_px],
        "date": time.strftime("%Y-%m-%d"),
        "machine": describe_machine(),
    }
