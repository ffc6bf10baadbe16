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

2. The reach rule (:data:`activeface.sim.reach.SIMULATED_REACH`), against the full computation:
   ``skip_sample`` random poses the rule skips (people of the seed, random heading and light,
   cycling through every arc, any distance the rule skips at that arc) recognised as a cache
   recognises them (the face window); ``skip_missed``: those the recognizer recognised (nearest
   identity within the cut-off, whoever it is), which must be 0; ``skip_missed_faces``: those
   where it found a face at all (unrecognised faces do not change a reward; the count says how
   close the rule cuts).

3. Speed: a setup-2 scene (0.5-8 m x 72 arcs, observations at ``obs_size``, window recognition)
   and a setup-1 scene (0.5-20 m, arc 0) built by :func:`activeface.sim.render_cache.build` on
   ``workers`` processes into a temporary directory, frames included: ``setup2_scene_s`` and
   ``setup1_scene_s`` with the reach rule, ``setup2_scene_unskipped_s`` the same setup-2 scene
   without it; ``setup2_frames_worker_s`` / ``setup2_recognition_worker_s``: the workers' seconds
   rendering policy frames / recognising in the first, summed over the workers (and
   ``setup2_unskipped_recognition_worker_s`` in the second); ``skipped_share``: the setup-2 scene's
   poses the rule skipped;
   ``skip_missed_scene``: of those, the ones the unskipped build recognised.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activeface.decision import SIMULATED_CUTOFF_DISTANCE
from activeface.machine import describe_machine
from activeface.reporting import progress_console
from activeface.sim.person_scene import Light, random_light
from activeface.sim.reach import SIMULATED_REACH, ReachRule
from activeface.sim.render_cache import BuildStats, RenderCache, within_reach
from activeface.sim.reward import Recognition, recognize_at
from activeface.sim.settings import RADIUS_STEP_M, WorldConfig
from activeface.sim.world import GridPose, Scene, centered_crop, eye_position_m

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


@dataclass(frozen=True)
class SkipCheck:
    """One pose the reach rule skips, recognised all the same (the face window)."""

    arc_steps: int
    distance_m: float
    faces: int
    recognised: bool
    """The nearest gallery identity within the simulator's cut-off, whoever it is."""


def _check_skipped(job: tuple[int, Scene, GridPose]) -> SkipCheck:
    _, scene, grid = job
    world = _worker["world"]
    world.set_scene(scene)
    result = recognize_at(world, _worker["recognizer"], grid, "window")
    return SkipCheck(
        arc_steps=grid.arc_steps,
        distance_m=grid.distance_m,
        faces=result.faces,
        recognised=result.distance is not None and result.distance < SIMULATED_CUTOFF_DISTANCE,
    )


def skipped_jobs(
    people: list[Path], config: WorldConfig, reach: ReachRule, count: int, seed: int
) -> list[tuple[int, Scene, GridPose]]:
    """``count`` random (person, scene, pose) triples that ``reach`` skips: the arcs in turn
    (every one of them), a distance drawn among those the rule skips at that arc in that scene,
    a random person, heading and light."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5C1B]))
    cards = [json.loads((person / "identity.json").read_text()) for person in people]
    jobs: list[tuple[int, Scene, GridPose]] = []
    while len(jobs) < count:
        person = int(rng.integers(len(people)))
        scene = Scene(people[person], round(float(rng.uniform(0, 360)), 3), random_light(rng))
        arc = len(jobs) % config.arc_positions
        eye_m = eye_position_m(cards[person], scene)
        radii = [
            radius
            for radius in range(config.min_radius_steps, config.max_radius_steps + 1)
            if not within_reach(reach, config, scene, eye_m, GridPose(radius, arc))
        ]
        if radii:
            jobs.append((person, scene, GridPose(int(rng.choice(radii)), arc)))
    return jobs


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
    yield from _on_workers(
        people, config, workers, _check_pose, parity_jobs(people, config, poses, seed, max_arc_deg)
    )


def check_skipped(
    people: list[Path], config: WorldConfig, reach: ReachRule, count: int, seed: int, workers: int
) -> Iterator[SkipCheck]:
    """:func:`_check_skipped` on :func:`skipped_jobs` on ``workers`` processes, as each lands."""
    yield from _on_workers(
        people, config, workers, _check_skipped, skipped_jobs(people, config, reach, count, seed)
    )


def _on_workers(
    people: list[Path],
    config: WorldConfig,
    workers: int,
    function: Callable[[tuple[int, Scene, GridPose]], Any],
    jobs: list[tuple[int, Scene, GridPose]],
) -> Iterator[Any]:
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers, _init_worker, (people, config, workers)) as pool:
        yield from pool.imap_unordered(function, jobs)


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
    people: list[Path], config: WorldConfig, setup: int, workers: int, reach: ReachRule | None
) -> tuple[float, RenderCache, BuildStats]:
    """(seconds, the cache, its build's stats) to build one scene of the first person (window
    recognition, with ``reach``) from scratch on ``workers`` processes, frames included (the
    gallery, computed once per cache, not timed)."""
    from activeface.sim.render_cache import build, plan_cache, prepare

    # The whole gallery, one scene: the first person facing +x in the default light.
    spec = dataclasses.replace(
        plan_cache(config, people, setup=setup, reach=reach),
        scenes=[Scene(people[0], 0.0, Light())],
        scene_person=[0],
    )
    with tempfile.TemporaryDirectory() as tmp:
        prepare(Path(tmp), spec)
        stats = BuildStats()
        start = time.perf_counter()
        sum(build(Path(tmp), spec, workers=workers, stats=stats))
        return time.perf_counter() - start, RenderCache.load(Path(tmp)), stats


def missed_in_scene(skipping: RenderCache, full: RenderCache) -> int:
    """Poses of scene 0 that ``skipping`` skipped and ``full`` recognised (nearest identity
    within the simulator's cut-off)."""
    recognised = full.distances(0) < SIMULATED_CUTOFF_DISTANCE  # NaN (no face): False
    return int((skipping.skipped(0) & recognised).sum())


def run_cache_benchmark(
    humans_seed: int,
    *,
    people_count: int = 4,
    poses: int = 400,
    seed: int = 0,
    workers: int = 2,
    obs_size: tuple[int, int] = (160, 120),
    max_arc_deg: float = 180.0,
    skip_sample: int = 400,
) -> dict[str, Any]:
    """The report of the module docstring (people of ``humans_seed`` built once, cached)."""
    from activeface.people import ensure_people
    from activeface.reporting import track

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
    skips = list(
        track(
            check_skipped(people, setup2_config, SIMULATED_REACH, skip_sample, seed, workers),
            total=skip_sample,
            description="skipped poses, full computation",
            console=progress_console(),
        )
    )
    setup2_s, setup2, setup2_stats = time_scene_build(
        people, setup2_config, 2, workers, SIMULATED_REACH
    )
    unskipped_s, unskipped, unskipped_stats = time_scene_build(
        people, setup2_config, 2, workers, None
    )
    setup1_config = WorldConfig(observation_width_px=width_px, observation_height_px=height_px)
    setup1_s, setup1, _ = time_scene_build(people, setup1_config, 1, workers, SIMULATED_REACH)
    summary = parity_summary(checks)
    return {
        **summary,
        "setup2_scene_s": round(setup2_s, 1),
        "setup2_scene_unskipped_s": round(unskipped_s, 1),
        "skip_speedup": round(unskipped_s / setup2_s, 2),
        # Worker seconds, summed over the workers: where a setup-2 scene's time goes.
        "setup2_frames_worker_s": round(setup2_stats.frames_s, 1),
        "setup2_recognition_worker_s": round(setup2_stats.recognition_s, 1),
        "setup2_unskipped_recognition_worker_s": round(unskipped_stats.recognition_s, 1),
        "skipped_share": round(float(setup2.skipped(0).mean()), 4),
        "skip_missed_scene": missed_in_scene(setup2, unskipped),
        "skip_sample": len(skips),
        "skip_sample_arcs": len({check.arc_steps for check in skips}),
        "skip_missed": sum(check.recognised for check in skips),
        "skip_missed_faces": sum(check.faces > 0 for check in skips),
        "reach": dataclasses.asdict(SIMULATED_REACH),
        "setup1_scene_s": round(setup1_s, 1),
        "setup2_scene_poses": setup2.spec.poses_per_scene,
        "setup1_scene_poses": setup1.spec.poses_per_scene,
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
