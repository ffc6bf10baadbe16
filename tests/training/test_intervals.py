"""The tables' 95 % intervals and paired comparisons (training/intervals.py): they cover the
mean, narrow as people and episodes grow, are reproducible, and pair episodes only with the same
scene and start."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from activeface.training.intervals import mean_ci95, paired

STARTS = [(1.0, 0.0), (4.0, 0.0), (7.0, 0.0)]


def _episodes(people: int, per_cell: int, seed: int, shift: float = 0.0) -> list[dict[str, Any]]:
    """Episodes of a row whose confidence depends on the person (some faces suit a policy
    better) and on chance per episode, as the tables' do."""
    rng = np.random.default_rng(seed)
    person_effect = rng.normal(0.0, 0.15, people)
    return [
        {"person": p, "distance_m": d, "angle_deg": a, "episode": k,
         "confidence": float(np.clip(0.5 + shift + person_effect[p] + rng.normal(0, 0.2), 0, 1))}
        for k in range(per_cell) for p in range(people) for d, a in STARTS
    ]  # fmt: skip


def _width(interval: list[float]) -> float:
    return interval[1] - interval[0]


def test_the_interval_covers_the_mean_and_is_reproducible() -> None:
    for seed in range(5):
        runs = _episodes(4, 1, seed)
        low, high = mean_ci95(runs)
        mean = float(np.mean([r["confidence"] for r in runs]))
        assert low < mean < high
        assert mean_ci95(runs) == [low, high]


def test_the_interval_narrows_as_people_and_episodes_grow() -> None:
    few = np.mean([_width(mean_ci95(_episodes(4, 1, seed))) for seed in range(4)])
    more_episodes = np.mean([_width(mean_ci95(_episodes(4, 8, seed))) for seed in range(4)])
    more_people = np.mean([_width(mean_ci95(_episodes(16, 1, seed))) for seed in range(4)])
    assert more_episodes < few and more_people < 0.7 * few


def test_an_incomplete_grid_is_refused() -> None:
    runs = _episodes(4, 2, 0)
    with pytest.raises(ValueError, match="every person x cell x episode"):
        mean_ci95(runs[:-1])


def test_paired_differences_count_wins_ties_and_losses_on_the_same_episodes() -> None:
    baseline = _episodes(4, 2, 1)
    better = [{**run, "confidence": min(1.0, run["confidence"] + 0.1)} for run in baseline]
    better[0]["confidence"] = baseline[0]["confidence"]  # one tie
    comparison = paired(better, baseline)
    assert comparison["episodes"] == len(baseline) == comparison["wins"] + comparison["ties"]
    assert comparison["ties"] >= 1 and comparison["losses"] == 0
    low, high = comparison["mean_difference_ci95"]
    assert 0 < low <= comparison["mean_difference"] <= high <= 0.1
    # Against itself: all ties, a zero interval.
    assert paired(baseline, baseline)["mean_difference_ci95"] == [0.0, 0.0]
    # Rows that did not run the same episodes cannot be paired.
    with pytest.raises(ValueError, match="same episodes"):
        paired(better, [*baseline[1:], {**baseline[0], "episode": 9}])


def test_a_large_table_bootstraps_in_bounded_memory() -> None:
    """40 people x 20 episodes x 3 starts: the draws are made in chunks (no 2 GB array)."""
    low, high = mean_ci95(_episodes(40, 20, 3))
    assert 0 < low < high < 1
