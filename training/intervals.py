"""How sure a table's numbers are: 95 % bootstrap intervals over people and episodes, and paired
differences between two rows on the same scenes.

A row's mean confidence is the mean over the grid's cells of each cell's mean over its episodes
(every person, ``episodes_per_cell`` each). The people are the evaluation's unit of chance (a
policy may suit one face and not another), so the bootstrap is two-stage: people drawn with
replacement, then, for each drawn person, their episodes within each cell drawn with replacement
(nothing to draw with one episode a cell). The statistic is recomputed on each of
:data:`RESAMPLES` draws; the interval is the draws' 2.5th and 97.5th percentiles. Seeded: the
same episodes give the same interval.

Paired comparisons match episodes by (person, start distance, start angle, episode), so both rows
saw the same scene from the same start: each pair's difference is the learned row's confidence
minus the baseline's, counted as a win, tie or loss, and its mean bootstrapped the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: Bootstrap draws per interval.
RESAMPLES = 4000
#: The interval's coverage.
LEVEL = 0.95
#: Values drawn at once (a bound on the bootstrap's memory: 8 bytes each, twice).
CHUNK_VALUES = 4_000_000

EpisodeKey = tuple[int, float, float, int]
"""(person, start distance m, start angle deg, episode)."""


def episode_key(run: dict[str, Any]) -> EpisodeKey:
    return (int(run["person"]), float(run["distance_m"]), float(run["angle_deg"]),
            int(run["episode"]))  # fmt: skip


def _grid(values: dict[EpisodeKey, float]) -> NDArray[np.float64]:
    """The values as an array (people, cells, episodes), refused unless every person has every
    cell with the same episodes (as ``eval`` runs them)."""
    people = sorted({key[0] for key in values})
    cells = sorted({key[1:3] for key in values})
    episodes = sorted({key[3] for key in values})
    if len(values) != len(people) * len(cells) * len(episodes):
        raise ValueError("the episodes do not cover every person x cell x episode once")
    rows = [[[values[(p, d, a, e)] for e in episodes] for d, a in cells] for p in people]
    return np.array(rows, dtype=np.float64)


def _bootstrap(grid: NDArray[np.float64], seed: int) -> NDArray[np.float64]:
    """The statistic (mean over cells of the cell means) on each bootstrap draw, drawn in
    chunks so that memory stays ~:data:`CHUNK_VALUES` values whatever the table's size."""
    n_people, n_cells, n_episodes = grid.shape
    rng = np.random.default_rng(seed)
    per_draw = n_people * n_cells * n_episodes
    chunk = max(1, CHUNK_VALUES // per_draw)
    statistics = []
    for start in range(0, RESAMPLES, chunk):
        draws = min(chunk, RESAMPLES - start)
        people = rng.integers(0, n_people, size=(draws, n_people))
        episodes = rng.integers(0, n_episodes, size=(draws, n_people, n_cells, n_episodes))
        drawn = np.take_along_axis(grid[people], episodes, axis=3)
        statistics.append(drawn.mean(axis=(1, 3)).mean(axis=1))
    return np.concatenate(statistics)


def _interval(draws: NDArray[np.float64]) -> list[float]:
    tail = (1 - LEVEL) / 2 * 100
    low, high = np.percentile(draws, [tail, 100 - tail])
    return [round(float(low), 4), round(float(high), 4)]


def mean_ci95(
    runs: Sequence[dict[str, Any]], field: str = "confidence", seed: int = 0
) -> list[float]:
    """[low, high] of the 95 % bootstrap interval of the row's mean ``field``."""
    grid = _grid({episode_key(run): float(run[field]) for run in runs})
    return _interval(_bootstrap(grid, seed))


def paired(
    runs: Sequence[dict[str, Any]], baseline: Sequence[dict[str, Any]], seed: int = 0
) -> dict[str, Any]:
    """``runs`` against ``baseline`` episode by episode (module docstring): wins, ties, losses,
    the mean difference of confidence and its 95 % interval."""
    ours = {episode_key(run): float(run["confidence"]) for run in runs}
    theirs = {episode_key(run): float(run["confidence"]) for run in baseline}
    if ours.keys() != theirs.keys():
        raise ValueError("the two rows did not run the same episodes")
    differences = {key: ours[key] - theirs[key] for key in ours}
    values = np.array(list(differences.values()))
    return {
        "episodes": len(values),
        "wins": int((values > 0).sum()),
        "ties": int((values == 0).sum()),
        "losses": int((values < 0).sum()),
        "mean_difference": round(float(values.mean()), 4),
        "mean_difference_ci95": _interval(_bootstrap(_grid(differences), seed)),
    }
