"""The oracle: the best confidence reachable within a step budget, checked three ways on a real
cache (replaying its path in the cached env, and against every reachable pose), and on random
reward grids against a brute-force search."""

from __future__ import annotations

import dataclasses
import json
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from activeface.actions import Action, actions_for
from activeface.cli import main
from activeface.decision import SIMULATED_CUTOFF_DISTANCE
from activeface.sim.env import CachedActiveFaceEnv
from activeface.sim.oracle import (
    oracle_cells,
    oracle_grid,
    oracle_grids,
    oracle_path,
    oracle_report,
)
from activeface.sim.reach import SIMULATED_REACH
from activeface.sim.render_cache import CacheSpec, RenderCache, build, plan_cache
from activeface.sim.settings import WorldConfig
from activeface.sim.world import GridPose, apply_action

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cache_dir(people: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Setup 2 over 0.5-2.5 m x 12 arcs of 30 degrees (small frames, window recognition)."""
    config = WorldConfig(
        policy_width_px=80, policy_height_px=60, hires_width_px=480, hires_height_px=360,
        min_distance_m=0.5, max_distance_m=2.5, arc_step_deg=30.0,
    )  # fmt: skip
    spec = plan_cache(config, people[:2], setup=2, seed=11)
    root = tmp_path_factory.mktemp("oracle_cache")
    assert sum(build(root, spec, workers=2)) == 2 * 21 * 12
    return root


def reachable(start: GridPose, moves: int, config: WorldConfig, setup: int) -> dict[GridPose, int]:
    """Every pose within ``moves`` moves of ``start`` and its fewest moves (plain BFS)."""
    seen = {start: 0}
    frontier = deque([start])
    while frontier:
        pose = frontier.popleft()
        if seen[pose] == moves:
            continue
        for action in actions_for(setup)[1:]:
            moved = apply_action(pose, action, config)
            if moved not in seen:
                seen[moved] = seen[pose] + 1
                frontier.append(moved)
    return seen


@pytest.mark.parametrize("budget", [1, 2, 6, 400])
def test_the_oracle_path_replays_in_the_cached_env_and_nothing_reachable_beats_it(
    cache_dir: Path, budget: int
) -> None:
    cache = RenderCache.load(cache_dir)
    env = CachedActiveFaceEnv(cache, setup=2, episode_steps=budget)
    config = cache.config
    rng = np.random.default_rng(budget)
    rewards_seen = 0.0
    for scene in range(len(cache.scenes)):
        rewards = cache.rewards(scene, SIMULATED_CUTOFF_DISTANCE)
        grid = oracle_grid(rewards, budget, setup=2)
        for _ in range(6):
            start = GridPose(
                int(rng.integers(config.min_radius_steps, config.max_radius_steps + 1)),
                int(rng.integers(config.arc_positions)),
            )
            row, col = start.radius_steps - config.min_radius_steps, start.arc_steps
            best, steps = float(grid.confidence[row, col]), int(grid.steps[row, col])
            assert best >= rewards[row, col]  # at least staying where it starts
            confidence, path = oracle_path(cache, scene, start, budget, SIMULATED_CUTOFF_DISTANCE)
            assert confidence == pytest.approx(best)
            assert path[-1] is Action.STAY and len(path) <= budget
            if best > 0:
                assert len(path) == steps
            # Replayed in the env, the path's last stay earns the reported confidence.
            env.reset(options={"scene_index": scene, "distance_m": start.distance_m,
                               "arc_deg": start.arc_steps * config.arc_step_deg})  # fmt: skip
            for action in path:
                _, reward, _, _, _ = env.step(env.actions.index(action))
            assert float(reward) == pytest.approx(best)
            # No pose within budget - 1 moves scores higher, none as high in fewer moves.
            within = reachable(start, budget - 1, config, setup=2)
            for pose, moves in within.items():
                value = rewards[pose.radius_steps - config.min_radius_steps, pose.arc_steps]
                assert value <= best + 1e-12
                if best > 0 and value == best:
                    assert moves + 1 >= steps
            rewards_seen = max(rewards_seen, best)
    assert rewards_seen > 0  # the cache holds recognitions, so the checks above had teeth


def test_the_layered_search_equals_brute_force_on_random_grids() -> None:
    config = WorldConfig(min_distance_m=0.5, max_distance_m=1.4, arc_step_deg=45.0)
    rng = np.random.default_rng(0)
    for setup, arcs in ((1, 1), (2, config.arc_positions)):
        for budget in (1, 2, 4, 9):
            rewards = np.where(rng.random((10, arcs)) < 0.2, rng.random((10, arcs)), 0.0)
            grid = oracle_grid(rewards, budget, setup)
            for row in range(10):
                for col in range(arcs):
                    start = GridPose(config.min_radius_steps + row, col)
                    within = reachable(start, budget - 1, config, setup)
                    values = {
                        p: rewards[p.radius_steps - config.min_radius_steps, p.arc_steps]
                        for p in within
                    }
                    best = max(values.values())
                    assert grid.confidence[row, col] == best
                    if best > 0:
                        fewest = min(within[p] for p, v in values.items() if v == best)
                        assert grid.steps[row, col] == fewest + 1
                    else:
                        assert grid.steps[row, col] == 0


def test_oracle_command_reports_every_start_and_the_papers_cells(
    cache_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plot = tmp_path / "oracle.png"
    md = tmp_path / "oracle.md"
    code = main(["sim", "cache", "oracle", str(cache_dir), "--budget", "50", "--json",
                 "--md", str(md), "--plot", str(plot)])  # fmt: skip
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["setup"] == 2 and report["budget"] == 50
    assert [len(s["confidence"]) for s in report["scenes"]] == [21, 21]
    assert all(len(row) == 12 for s in report["scenes"] for row in s["confidence"])
    cache_rewards = [
        RenderCache.load(cache_dir).rewards(s, SIMULATED_CUTOFF_DISTANCE) for s in (0, 1)
    ]
    for scene, rewards in zip(report["scenes"], cache_rewards, strict=True):
        assert np.allclose(scene["stay_reward"], rewards, atol=1e-4)
        assert (np.asarray(scene["confidence"]) >= np.asarray(scene["stay_reward"])).all()
    # The paper's Table II grid, as far as the cache reaches (3/5/7 m are beyond 2.5 m).
    assert report["cells"] == []
    assert plot.stat().st_size > 1000 and plot.read_bytes()[:4] == b"\x89PNG"
    assert "| start (m) |" in md.read_text()
    cache = RenderCache.load(cache_dir)
    assert oracle_report(cache, 50, SIMULATED_CUTOFF_DISTANCE)["scenes"] == report["scenes"]
    grids = oracle_grids(cache, 50, SIMULATED_CUTOFF_DISTANCE, [0, 1])
    cells = oracle_cells(cache, grids, ((1.0, 2.0, 9.0), (0.0, 90.0)))
    assert [c["distance_m"] for c in cells] == [1.0, 1.0, 2.0, 2.0]  # 9 m is not in the cache
    for cell in cells:
        row, col = round(cell["distance_m"] / 0.1) - 5, round(cell["angle_deg"] / 30)
        expected = np.mean([grids[s].confidence[row, col] for s in (0, 1)])
        assert cell["confidence"] == pytest.approx(expected, abs=1e-4)


def test_bad_oracle_invocations_fail_in_one_line_and_change_nothing(
    cache_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def refused(*args: str) -> str:
        with pytest.raises(SystemExit) as exit_info:
            code = main(["sim", "cache", "oracle", *args])
            raise SystemExit(code)
        assert exit_info.value.code == 2
        err = capsys.readouterr().err.strip()
        assert err and "\n" not in err and "Traceback" not in err
        return err

    assert "--budget" in refused(str(cache_dir), "--budget", "0")
    assert "--budget" in refused(str(cache_dir), "--budget", "many")
    assert "stdout" in refused(str(cache_dir), "--json", "--md")
    assert "no render cache" in refused(str(tmp_path / "missing"))
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "manifest.json").write_text('{"hello": "world"}')
    assert "version" in refused(str(foreign))
    # A corrupt row: refused, and neither the row nor anything else is rewritten.
    row = next(cache_dir.glob("scene_000/r*.npz"))
    original = row.read_bytes()
    before = {p: p.stat().st_mtime_ns for p in cache_dir.rglob("*")}
    row.write_bytes(original[:-7])
    try:
        before[row] = row.stat().st_mtime_ns
        assert "incomplete" in refused(str(cache_dir))
        assert {p: p.stat().st_mtime_ns for p in cache_dir.rglob("*")} == before
    finally:
        row.write_bytes(original)


def test_a_cache_refuses_another_recognition_mode_and_changed_people(
    cache_dir: Path, people: list[Path], tmp_path: Path
) -> None:
    spec = RenderCache.load(cache_dir).spec
    full = CacheSpec(**{**spec.__dict__, "recognition": "full"})
    with pytest.raises(ValueError, match="recognition"):
        list(build(cache_dir, full))
    # A copy of the cache whose person files are not those it was built from.
    import shutil

    moved_people = tmp_path / "people"
    for person in spec.people:
        shutil.copytree(person, moved_people / person.name)
    card = moved_people / spec.people[0].name / "identity.json"
    card.write_text(card.read_text() + " ")
    copy = tmp_path / "cache"
    shutil.copytree(cache_dir, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["people"] = [str(moved_people / p.name) for p in spec.people]
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="changed since the cache was built"):
        RenderCache.load(copy)
    shutil.rmtree(moved_people)
    with pytest.raises(ValueError, match="is gone"):
        RenderCache.load(copy)


def test_cache_commands_refuse_a_foreign_directory_in_one_line(
    cache_dir: Path, people: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    manifest = (cache_dir / "manifest.json").read_bytes()
    # Other settings than the cache in the directory (the default 0.5-8 m, 1024x768, ...).
    code = main(["sim", "cache", "build", "--humans", str(people[0].parent), "--people", "2",
                 "--out", str(cache_dir), "--setup", "2"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "other settings" in err and "config." in err
    assert (cache_dir / "manifest.json").read_bytes() == manifest
    assert main(["sim", "cache", "info", str(tmp_path)]) == 2
    assert "no render cache" in capsys.readouterr().err
    assert (
        main(["sim", "cache", "build", "--humans", str(tmp_path), "--out", str(tmp_path / "c")])
        == 2
    )
    assert "no people" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_a_cache_without_frames_has_the_same_recognitions_and_refuses_frames(
    cache_dir: Path, tmp_path: Path
) -> None:
    spec = RenderCache.load(cache_dir).spec
    # Two scenes' nearest rows only: enough to compare, a fraction of the build.
    near = WorldConfig(**{**spec.config.__dict__, "max_distance_m": 0.7})
    frameless = CacheSpec(**{**spec.__dict__, "config": near, "observations": False})
    root = tmp_path / "frameless"
    assert sum(build(root, frameless, workers=2)) == 2 * 3 * 12
    assert json.loads((root / "manifest.json").read_text())["observations"] is False
    with_frames, without = RenderCache.load(cache_dir), RenderCache.load(root)
    assert without.spec.observations is False and without.nbytes == 0
    assert frameless.scene_bytes_in_memory == 0 < spec.scene_bytes_in_memory
    for scene in range(2):
        for radius in frameless.radius_steps:
            for arc in spec.arcs:
                grid = GridPose(radius, arc)
                got = without.recognition(scene, grid)
                expected = with_frames.recognition(scene, grid)
                assert (got.faces, got.nearest) == (expected.faces, expected.nearest)
                if expected.distance is None:
                    assert got.distance is None
                else:
                    assert got.distance == pytest.approx(expected.distance, abs=1e-5)
    with pytest.raises(ValueError, match="no observations"):
        without.observation(0, GridPose(5, 0))
    # A cache with frames is another spec: its directory refuses the frameless build.
    with pytest.raises(ValueError, match="observations"):
        list(build(cache_dir, CacheSpec(**{**spec.__dict__, "observations": False})))
    # The manifest of a cache with frames does not name the field (its digests are unchanged).
    assert "observations" not in json.loads((cache_dir / "manifest.json").read_text())


def test_a_search_that_comes_round_again_unchanged_ends_the_episode(cache_dir: Path) -> None:
    """``rule_search`` with no face in sight arcs: once it is back where it started with the same
    memory, every later frame would repeat, so the episode ends after one revolution (12 arcs
    here) instead of the budget. A controller whose memory is unknown runs the whole budget, to
    the same confidence."""
    from activeface.client.controllers import RuleController
    from activeface.training.episodes import run_episode

    cache = RenderCache.load(cache_dir)
    env = CachedActiveFaceEnv(cache, setup=2, episode_steps=400)

    def fake_detector_that_sees_nobody(frame: np.ndarray) -> list[tuple[float, ...]]:
        return []

    rule = RuleController(fake_detector_that_sees_nobody, setup=2)
    start = {"scene_index": 0, "distance_m": 2.0, "arc_deg": 90.0}
    outcome = run_episode(env, rule, 400, **start)
    assert outcome.steps == cache.config.arc_positions + 1
    assert outcome.recognizer_calls == 0 and outcome.confidence == 0.0

    class UnknownMemory(RuleController):
        def memory(self) -> object:
            return None

    full = run_episode(env, UnknownMemory(fake_detector_that_sees_nobody, setup=2), 400, **start)
    assert full.steps == 400 and full.confidence == outcome.confidence


def test_the_cycle_rule_waits_for_a_recognition_free_cycle() -> None:
    from activeface.training.episodes import EpisodeTracker

    tracker = EpisodeTracker(max_steps=100)
    tracker.command(Action.RIGHT, True, "a", 0.0, memory=())
    tracker.command(Action.STAY, True, "b", 0.0, memory=())
    tracker.recognition(0.5)  # a recognition: what was seen before it may not repeat
    tracker.command(Action.LEFT, True, "b", 0.0, memory=())
    tracker.command(Action.RIGHT, True, "a", 0.0, memory=())
    assert not tracker.done
    tracker.command(Action.LEFT, True, "b", 0.0, memory=(0.5,))
    assert not tracker.done  # the same pose with another memory
    tracker.command(Action.RIGHT, True, "a", 0.0, memory=())
    assert tracker.done and tracker.confidence == 0.5
    unknown = EpisodeTracker(max_steps=100)
    for pose in "abab":
        unknown.command(Action.RIGHT, True, pose, 0.0)
    assert not unknown.done


def test_the_reach_rule_changes_no_reward_and_no_oracle_cell(
    cache_dir: Path, tmp_path: Path
) -> None:
    """The same spec built with the reach rule: skipped poses, yet the same reward at every pose
    and the same oracle from every start (the full-size check is in docs/benchmarks.md)."""
    full = RenderCache.load(cache_dir)
    list(build(tmp_path, dataclasses.replace(full.spec, reach=SIMULATED_REACH), workers=2))
    skipping = RenderCache.load(tmp_path)
    scenes = list(range(len(full.scenes)))
    for scene in scenes:
        assert 0 < skipping.skipped(scene).mean() < 1
        np.testing.assert_array_equal(
            skipping.rewards(scene, SIMULATED_CUTOFF_DISTANCE),
            full.rewards(scene, SIMULATED_CUTOFF_DISTANCE),
        )
    cells = ((1.0, 2.0), (0.0, 60.0, 120.0, 180.0, 240.0, 300.0))
    for budget in (10, 400):
        grids = [
            oracle_grids(c, budget, SIMULATED_CUTOFF_DISTANCE, scenes) for c in (full, skipping)
        ]
        for scene in scenes:
            np.testing.assert_array_equal(grids[0][scene].confidence, grids[1][scene].confidence)
            np.testing.assert_array_equal(grids[0][scene].steps, grids[1][scene].steps)
        assert oracle_cells(full, grids[0], cells) == oracle_cells(skipping, grids[1], cells)
