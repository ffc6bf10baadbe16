"""The oracle: the best confidence any policy can reach within a step budget, from a cache.

A policy's episode is scored by its last recognition (see :mod:`activeface.training.episodes`),
so the best any policy can do from a start pose is to fly, in the fewest moves, to the pose with
the highest cached reward among those it can reach with ``budget - 1`` moves, and stay there.
That is a breadth-first search over the action grid. :func:`oracle_grid` runs it for every start
pose of a scene at once, one BFS layer per move (the best reward within k moves of every pose
is the best of its own and its neighbours' within k - 1); :func:`oracle_path` runs the plain
BFS from one start with the env's own action geometry and returns the actions.

Setup 1 (a cache of arc 0 only) moves forward and backward; setup 2 also along the arc.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activeface.actions import Action, actions_for
from activeface.sim.render_cache import RenderCache
from activeface.sim.settings import PAPER_GRID, RADIUS_STEP_M
from activeface.sim.world import GridPose, apply_action


@dataclass(frozen=True)
class OracleGrid:
    """The oracle from every start pose of one scene; arrays (n_radius_steps, n_arcs) laid out
    as :meth:`RenderCache.rewards`."""

    confidence: NDArray[np.float64]
    """Best confidence reachable within the budget (0: none)."""
    steps: NDArray[np.int64]
    """Steps to it, the final stay included (the fewest); 0 where the confidence is 0."""


def cache_setup(cache: RenderCache) -> int:
    """2 when the cache holds every arc position, else 1 (arc 0 only)."""
    return 2 if len(cache.spec.arcs) == cache.config.arc_positions else 1


def oracle_grid(rewards: NDArray[np.float64], budget: int, setup: int) -> OracleGrid:
    """The oracle for every start of a reward grid (see the module docstring)."""
    if budget < 1:
        raise ValueError(f"budget must be at least 1 step (the stay), got {budget}")
    best = rewards.copy()
    moves = np.zeros(rewards.shape, np.int64)
    for move in range(1, budget):
        grown = best.copy()
        np.maximum(grown[1:], best[:-1], out=grown[1:])  # one step forward reaches row r - 1
        np.maximum(grown[:-1], best[1:], out=grown[:-1])  # one step backward reaches row r + 1
        if setup == 2:
            np.maximum(grown, np.roll(best, 1, axis=1), out=grown)
            np.maximum(grown, np.roll(best, -1, axis=1), out=grown)
        improved = grown > best
        if not improved.any():
            break
        moves[improved] = move
        best = grown
    return OracleGrid(best, np.where(best > 0, moves + 1, 0))


def oracle_path(
    cache: RenderCache, scene: int, start: GridPose, budget: int, cutoff_distance: float
) -> tuple[float, list[Action]]:
    """(best confidence, the actions reaching it, ending with STAY) from ``start``: a BFS over
    the poses the env's own moves (:func:`apply_action`) reach in at most ``budget - 1`` moves.
    Among poses of equal reward the first reached (fewest moves) wins; with no reward at all
    the path is a single STAY."""
    if budget < 1:
        raise ValueError(f"budget must be at least 1 step (the stay), got {budget}")
    setup = cache_setup(cache)
    rewards = cache.rewards(scene, cutoff_distance)
    arc_slot = {arc: slot for slot, arc in enumerate(cache.spec.arcs)}
    radius0 = cache.config.min_radius_steps

    def reward(pose: GridPose) -> float:
        return float(rewards[pose.radius_steps - radius0, arc_slot[pose.arc_steps]])

    parents: dict[GridPose, tuple[GridPose, Action] | None] = {start: None}
    frontier: deque[tuple[GridPose, int]] = deque([(start, 0)])
    best_pose, best_reward = start, reward(start)
    while frontier:
        pose, moves = frontier.popleft()
        if moves == budget - 1:
            continue
        for action in actions_for(setup)[1:]:
            moved = apply_action(pose, action, cache.config)
            if moved in parents:
                continue
            parents[moved] = (pose, action)
            frontier.append((moved, moves + 1))
            if reward(moved) > best_reward:
                best_pose, best_reward = moved, reward(moved)
    if best_reward <= 0:
        return 0.0, [Action.STAY]
    path = [Action.STAY]
    pose = best_pose
    while (link := parents[pose]) is not None:
        pose, action = link
        path.append(action)
    return best_reward, path[::-1]


def start_index(cache: RenderCache, distance_m: float, angle_deg: float) -> tuple[int, int] | None:
    """(row, column) of the start pose the env's reset snaps (distance_m, angle_deg) to, or
    None when the cache does not hold it (outside its radius range, or not arc 0 in setup 1)."""
    config = cache.config
    radius = round(distance_m / RADIUS_STEP_M)
    if not config.min_radius_steps <= radius <= config.max_radius_steps:
        return None
    arc = round(angle_deg / config.arc_step_deg) % config.arc_positions
    if arc not in cache.spec.arcs:
        return None
    return radius - config.min_radius_steps, cache.spec.arcs.index(arc)


def oracle_grids(
    cache: RenderCache, budget: int, cutoff_distance: float, scenes: list[int]
) -> dict[int, OracleGrid]:
    """:func:`oracle_grid` of each of ``scenes``."""
    setup = cache_setup(cache)
    return {
        scene: oracle_grid(cache.rewards(scene, cutoff_distance), budget, setup) for scene in scenes
    }


def oracle_cells(
    cache: RenderCache,
    grids: dict[int, OracleGrid],
    grid: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
) -> list[dict[str, Any]]:
    """Per start distance and angle of ``grid`` (default: the paper's grid of the cache's
    setup; starts the cache does not hold are left out), over the scenes of ``grids``: the mean
    best confidence, the fraction of scenes with a correct recognition in reach, and the mean
    steps to the best (scenes in reach only)."""
    distances_m, angles_deg = grid or PAPER_GRID[cache_setup(cache)]
    cells = []
    for distance_m in distances_m:
        for angle_deg in angles_deg:
            index = start_index(cache, distance_m, angle_deg)
            if index is None:
                continue
            best = np.array([g.confidence[index] for g in grids.values()])
            steps = np.array([g.steps[index] for g in grids.values()])
            cells.append(
                {
                    "distance_m": distance_m,
                    "angle_deg": angle_deg,
                    "confidence": round(float(best.mean()), 4),
                    "success_rate": round(float((best > 0).mean()), 4),
                    "steps": round(float(steps[best > 0].mean()), 1) if (best > 0).any() else None,
                    "scenes": len(grids),
                }
            )
    return cells


def oracle_report(cache: RenderCache, budget: int, cutoff_distance: float) -> dict[str, Any]:
    """The oracle of every start pose of every scene, and :func:`oracle_cells` on the paper's
    grid: what ``sim cache oracle --json`` prints.

    ``scenes[i]``: ``confidence`` and ``steps``, lists of rows (radius steps from
    ``radius_steps[0]``) of columns (``arc_steps``), and ``stay_reward``, the reward of staying
    at each pose (what the oracle maximises).
    """
    grids = oracle_grids(cache, budget, cutoff_distance, list(range(len(cache.scenes))))
    cells = oracle_cells(cache, grids)
    config = cache.config
    return {
        "setup": cache_setup(cache),
        "budget": budget,
        "cutoff_distance": cutoff_distance,
        "recognition": cache.spec.recognition,
        "mean_confidence": round(float(np.mean([c["confidence"] for c in cells])), 4)
        if cells
        else None,
        "cells": cells,
        "scenes": [
            {
                "scene": scene,
                "person": cache.scene_person[scene],
                "radius_steps": [config.min_radius_steps, config.max_radius_steps],
                "arc_steps": cache.spec.arcs,
                "best_any_start": round(float(oracle.confidence.max()), 4),
                "stay_reward": np.round(cache.rewards(scene, cutoff_distance), 4).tolist(),
                "confidence": np.round(oracle.confidence, 4).tolist(),
                "steps": oracle.steps.tolist(),
            }
            for scene, oracle in grids.items()
        ],
    }


def oracle_markdown(report: dict[str, Any]) -> str:
    """The per-cell summary as a markdown table."""
    cells = report["cells"]
    lines = [
        f"Oracle (setup {report['setup']}, budget {report['budget']} steps, cut-off "
        f"{report['cutoff_distance']}, {report['recognition']} recognition): mean "
        f"{report['mean_confidence']}",
        "",
        "| start (m) | angle (deg) | confidence | success | steps |",
        "| --- | --- | --- | --- | --- |",
    ]
    for cell in cells:
        steps = "-" if cell["steps"] is None else f"{cell['steps']:g}"
        lines.append(
            f"| {cell['distance_m']:g} | {cell['angle_deg']:g} | {cell['confidence']:.3f} | "
            f"{cell['success_rate']:.2f} | {steps} |"
        )
    return "\n".join(lines) + "\n"


def write_oracle_plot(report: dict[str, Any], path: Path) -> None:
    """Means over the scenes by pose: the reward of staying there and the oracle's best from
    there within the budget; curves over the distance (setup 1) or distance x angle maps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = report["scenes"]
    stay = np.mean([np.asarray(s["stay_reward"]) for s in scenes], axis=0)
    best = np.mean([np.asarray(s["confidence"]) for s in scenes], axis=0)
    low, high = scenes[0]["radius_steps"]
    distances_m = np.arange(low, high + 1) * RADIUS_STEP_M
    title = f"setup {report['setup']}, {len(scenes)} scenes, budget {report['budget']} steps"
    if report["setup"] == 1:
        figure, axes = plt.subplots(figsize=(7, 4))
        axes.plot(distances_m, stay[:, 0], label="reward of staying at the pose")
        axes.plot(distances_m, best[:, 0], label="oracle: best reachable from the pose")
        axes.set_xlabel("distance (m)")
        axes.set_ylabel("mean confidence")
        axes.set_ylim(0, 1)
        axes.legend()
        axes.set_title(f"Oracle, {title}")
    else:
        figure, panels = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
        extent = (0.0, 360.0, float(distances_m[0]), float(distances_m[-1]))
        for axes, grid, label in (
            (panels[0], stay, "reward of staying at the pose"),
            (panels[1], best, "oracle: best reachable from the pose"),
        ):
            image = axes.imshow(grid, origin="lower", aspect="auto", vmin=0, vmax=1, extent=extent)
            axes.set_xlabel("angle around the person (deg, 0: in front)")
            axes.set_title(label)
        panels[0].set_ylabel("distance (m)")
        figure.colorbar(image, ax=panels, label="mean confidence")
        figure.suptitle(f"Oracle, {title}")
    figure.savefig(str(path), dpi=100, bbox_inches="tight")
    plt.close(figure)
