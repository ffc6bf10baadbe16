"""The gymnasium env: API conformance, eq. 3's reward from the real recognizer, cache == live."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import activeface.sim  # noqa: F401  (registers the envs)
from activeface.actions import Action
from activeface.decision import SIMULATED_CUTOFF_DISTANCE, confidence
from activeface.sim.env import ActiveFaceEnv, CachedActiveFaceEnv
from activeface.sim.person_scene import Light
from activeface.sim.render_cache import CacheSpec, RenderCache, build, missing_rows, plan_cache
from activeface.sim.settings import WorldConfig
from activeface.sim.world import Scene

pytestmark = pytest.mark.slow

STAY, FORWARD, BACKWARD, LEFT, RIGHT = (int(a) for a in Action)


@pytest.fixture(scope="module")
def live(people: list[Path], small_world: WorldConfig) -> Iterator[ActiveFaceEnv]:
    env = ActiveFaceEnv(
        people[:2], setup=2, config=small_world, episode_steps=40, recognition="window"
    )
    yield env
    env.close()


@pytest.fixture(scope="module")
def cache_dir(
    people: list[Path], small_world: WorldConfig, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    spec = plan_cache(small_world, people[:2], setup=2, seed=3)
    root = tmp_path_factory.mktemp("cache")
    done = sum(build(root, spec, workers=2))
    assert done == len(spec.scenes) * len(spec.radius_steps) * len(spec.arcs)
    return root


def test_live_env_passes_gymnasiums_checker(live: ActiveFaceEnv) -> None:
    check_env(live, skip_render_check=True)
    assert live.observation_space.shape == (60, 80, 3)
    assert live.action_space.n == 5


def test_the_env_is_registered(people: list[Path], small_world: WorldConfig) -> None:
    env = gym.make("activeface/ActiveFace-v0", people=people[:1], setup=1, config=small_world)
    assert env.action_space.n == 3  # type: ignore[attr-defined]
    env.close()


def test_stay_rewards_the_recognizers_confidence_for_the_true_identity_only(
    live: ActiveFaceEnv, people: list[Path]
) -> None:
    # Not the gallery's view (heading 0, default light), so the distance is not 0.
    scene = Scene(people[0], 90.0, Light(azimuth_deg=30.0))
    _, info = live.reset(seed=0, options={"scene": scene, "distance_m": 1.0, "arc_deg": 0.0})
    assert info["person"] == 0
    _, reward, _, _, info = live.step(STAY)
    recognition = info["recognition"]
    assert recognition["nearest"] == 0
    assert reward == pytest.approx(confidence(recognition["distance"], SIMULATED_CUTOFF_DISTANCE))
    assert 0 < float(reward) < 1
    # The same frame, but the episode claims the other person: the match is then wrong.
    live.reset(options={"scene": scene, "person": 1, "distance_m": 1.0, "arc_deg": 0.0})
    _, reward, _, _, info = live.step(STAY)
    assert info["recognition"]["nearest"] == 0
    assert reward == 0.0
    # From behind there is no face and no reward.
    live.reset(options={"scene": scene, "distance_m": 1.0, "arc_deg": 180.0})
    _, reward, _, _, info = live.step(STAY)
    assert info["recognition"]["faces"] == 0
    assert reward == 0.0


def test_moves_give_no_reward_and_episodes_end_after_the_step_limit(
    live: ActiveFaceEnv, people: list[Path]
) -> None:
    live.reset(seed=1, options={"distance_m": 1.0})
    for step in range(1, live.episode_steps + 1):
        _, reward, terminated, truncated, info = live.step(FORWARD if step % 2 else BACKWARD)
        assert reward == 0.0 and not terminated and info["recognition"] is None
        assert truncated == (step == live.episode_steps)


def test_cached_env_equals_the_live_env_on_grid_poses(live: ActiveFaceEnv, cache_dir: Path) -> None:
    cached = CachedActiveFaceEnv(cache_dir, setup=2, episode_steps=40)
    rng = np.random.default_rng(5)
    for scene_index, scene in enumerate(cached.cache.scenes):
        start = {"distance_m": 1.0, "arc_deg": 0.0}
        live_obs, live_info = live.reset(options={"scene": scene, **start})
        obs, info = cached.reset(options={"scene_index": scene_index, **start})
        assert np.array_equal(obs, live_obs)
        assert info == live_info
        for action in [STAY, *rng.integers(0, 5, 30)]:
            live_step = live.step(int(action))
            cached_step = cached.step(int(action))
            assert np.array_equal(cached_step[0], live_step[0])  # bit for bit
            assert cached_step[1:] == live_step[1:]  # reward, flags, info (recognition too)


def test_cached_env_passes_the_checker_and_refuses_an_incomplete_cache(
    cache_dir: Path, tmp_path: Path
) -> None:
    check_env(CachedActiveFaceEnv(cache_dir), skip_render_check=True)
    spec = RenderCache.load(cache_dir).spec
    row = cache_dir / "scene_001" / f"r{spec.radius_steps[0]:04d}.npz"
    original = row.read_bytes()
    row.write_bytes(original[:-10])  # a truncated row fails its sha256
    try:
        assert missing_rows(cache_dir, spec) == [(1, spec.radius_steps[0])]
        with pytest.raises(ValueError, match="incomplete"):
            RenderCache.load(cache_dir)
        assert sum(build(cache_dir, spec)) == len(spec.arcs)  # resumes: only that row
        assert missing_rows(cache_dir, spec) == []
    finally:
        if missing_rows(cache_dir, spec):
            row.write_bytes(original)


def test_a_cache_directory_refuses_other_settings(cache_dir: Path) -> None:
    spec = RenderCache.load(cache_dir).spec
    other = CacheSpec(**{**spec.__dict__, "arcs": [0]})
    with pytest.raises(ValueError, match="other settings"):
        list(build(cache_dir, other))
