"""``activeface/ActiveFace-v0``: the paper's task as a gymnasium env, live or from a render cache.

Observation: the policy camera frame, uint8 (H, W, 3), resized to ``config.observation_size``
when that differs (as the edge resizes frames for a policy). Actions: :func:`activeface.actions.
actions_for` ``setup`` (setup 1: stay/forward/backward, the person centred in front; setup 2:
all five from any angle). Reward (eq. 3): on *stay*, the real recognizer runs on the recognition
camera's frame against the gallery of every person the env knows; the reward is the confidence
``1 - d/a`` when the nearest identity is the episode's person and ``d < a``, else 0. Other actions
get 0. Episodes are truncated after ``episode_steps`` (1,000) steps. By default they never
terminate early (the paper's task: every *stay* is rewarded); with ``stay_ends_episode`` a *stay*
ends the episode, so its return is the one recognition the drone commits to (what the
evaluation scores, see :mod:`activeface.training.episodes`).

``info``: ``pose`` (a :class:`activeface.protocol.Pose` as a dict), ``distance_m``, ``arc_deg``,
``person`` (index into ``people``), ``recognition`` (on *stay*: faces, nearest, distance,
reward; else None).

Two implementations share the episode logic: :class:`ActiveFaceEnv` renders and recognises live;
:class:`CachedActiveFaceEnv` serves the same frames and recognitions from a
:class:`activeface.sim.render_cache.RenderCache`, for the cache's scenes only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from activeface.actions import Action, actions_for
from activeface.decision import SIMULATED_CUTOFF_DISTANCE
from activeface.sim.person_scene import random_light
from activeface.sim.render_cache import RenderCache
from activeface.sim.reward import Recognition
from activeface.sim.settings import RADIUS_STEP_M, RecognitionMode, WorldConfig
from activeface.sim.world import GridPose, Scene, apply_action

EPISODE_STEPS = 1000
#: Start distances (m) drawn uniformly on the 0.1 m grid, per setup.
DEFAULT_START_DISTANCE_M = {1: (1.0, 20.0), 2: (1.0, 8.0)}

Observation = NDArray[np.uint8]


class _ActiveFaceBase(gym.Env[Observation, np.int64]):
    """Episode logic; subclasses provide scenes, frames and recognitions."""

    metadata = {"render_modes": ["rgb_array"]}  # noqa: RUF012 (gymnasium's declaration)

    def __init__(
        self,
        *,
        setup: int,
        config: WorldConfig,
        people: list[Path],
        start_distance_m: tuple[float, float] | None,
        episode_steps: int,
        cutoff_distance: float,
        stay_ends_episode: bool,
        render_mode: str | None,
    ) -> None:
        self.setup = setup
        self.stay_ends_episode = stay_ends_episode
        self.actions = actions_for(setup)
        self.config = config
        self.people = people
        self.episode_steps = episode_steps
        self.cutoff_distance = cutoff_distance
        self.render_mode = render_mode
        low_m, high_m = start_distance_m or DEFAULT_START_DISTANCE_M[setup]
        self._start_steps = (
            max(config.min_radius_steps, round(low_m / RADIUS_STEP_M)),
            min(config.max_radius_steps, round(high_m / RADIUS_STEP_M)),
        )
        if self._start_steps[0] > self._start_steps[1]:
            raise ValueError(f"start distance range {start_distance_m} is outside the limits")
        width_px, height_px = config.observation_size
        self.observation_space = gym.spaces.Box(0, 255, (height_px, width_px, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(len(self.actions))
        self._grid = GridPose(self._start_steps[0], 0)
        self._steps = 0
        self._person = 0
        self._frame: Observation | None = None

    # -- subclass hooks ------------------------------------------------------------------------

    def _choose_scene(self, options: dict[str, Any]) -> int:
        """Set up the episode's scene from ``options`` / ``self.np_random``; the person index."""
        raise NotImplementedError

    def _observe(self, grid: GridPose) -> Observation:
        raise NotImplementedError

    def _recognize(self, grid: GridPose) -> Recognition:
        raise NotImplementedError

    def _pose_info(self, grid: GridPose) -> dict[str, Any]:
        raise NotImplementedError

    # -- gymnasium API -------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        """Start an episode. ``options`` (all optional): ``distance_m``, ``arc_deg`` (start pose,
        snapped to the grid) and the subclass's scene options."""
        super().reset(seed=seed)
        options = options or {}
        self._person = self._choose_scene(options)
        if "distance_m" in options:
            radius = round(float(options["distance_m"]) / RADIUS_STEP_M)
            radius = min(max(radius, self.config.min_radius_steps), self.config.max_radius_steps)
        else:
            radius = int(self.np_random.integers(self._start_steps[0], self._start_steps[1] + 1))
        if "arc_deg" in options:
            arc = round(float(options["arc_deg"]) / self.config.arc_step_deg)
        elif self.setup == 1:
            arc = 0
        else:
            arc = int(self.np_random.integers(0, self.config.arc_positions))
        self._grid = GridPose(radius, arc % self.config.arc_positions)
        self._steps = 0
        self._frame = self._observe(self._grid)
        return self._frame.copy(), self._info(None)

    def step(
        self, action: np.int64 | int
    ) -> tuple[Observation, SupportsFloat, bool, bool, dict[str, Any]]:
        chosen = self.actions[int(action)]
        recognition: dict[str, Any] | None = None
        reward = 0.0
        if chosen is Action.STAY:
            result = self._recognize(self._grid)
            reward = result.reward(self._person, self.cutoff_distance)
            recognition = {
                "faces": result.faces,
                "nearest": result.nearest,
                "distance": result.distance,
                "reward": reward,
            }
        else:
            moved = apply_action(self._grid, chosen, self.config)
            if moved != self._grid:
                self._grid = moved
                self._frame = self._observe(moved)
        assert self._frame is not None
        self._steps += 1
        terminated = self.stay_ends_episode and chosen is Action.STAY
        truncated = not terminated and self._steps >= self.episode_steps
        # A copy: callers keep frames, and a stay (or a cached env) returns the same pixels.
        return self._frame.copy(), reward, terminated, truncated, self._info(recognition)

    def render(self) -> Observation | None:
        return self._frame

    def _info(self, recognition: dict[str, Any] | None) -> dict[str, Any]:
        info = self._pose_info(self._grid)
        return {
            **info,
            "distance_m": info["pose"]["radius_m"],
            "arc_deg": info["pose"]["arc_deg"],
            "person": self._person,
            "grid": (self._grid.radius_steps, self._grid.arc_steps),
            "recognition": recognition,
        }


class ActiveFaceEnv(_ActiveFaceBase):
    """The live env: PyBullet renders and the real recognizer at every step.

    Each reset draws a person from ``people`` (or ``person_indices``, a subset: hold people out
    of training this way), a heading for them, a light (:func:`random_light`) and a start pose.
    ``reset(options={"scene": Scene, "person": index})`` shows a given scene instead (the cache
    equality tests and the evaluation use it); ``person`` defaults to the index of
    ``scene.person_dir`` in ``people``. The gallery holds every person in ``people``.
    ``recognition``: the recognizer sees the full recognition frame (default, as deployed) or
    its centred face window (as render caches are built by default). ``recognizer_threads``:
    ONNX Runtime threads per network (0: every core; a pool of envs gives each its share).
    """

    def __init__(
        self,
        people: list[Path] | Path,
        *,
        setup: int = 2,
        config: WorldConfig | None = None,
        person_indices: list[int] | None = None,
        start_distance_m: tuple[float, float] | None = None,
        episode_steps: int = EPISODE_STEPS,
        cutoff_distance: float = SIMULATED_CUTOFF_DISTANCE,
        recognition: RecognitionMode = "full",
        stay_ends_episode: bool = False,
        render_mode: str | None = None,
        recognizer_threads: int = 0,
    ) -> None:
        from activeface.people import people_dirs
        from activeface.sim.reward import (
            SimulatedRecognizer,
            gallery_embeddings,
            simulated_recognizer,
        )
        from activeface.sim.world import World

        dirs = people_dirs(people) if isinstance(people, Path) else list(people)
        super().__init__(
            setup=setup,
            config=config or WorldConfig(),
            people=dirs,
            start_distance_m=start_distance_m,
            episode_steps=episode_steps,
            cutoff_distance=cutoff_distance,
            stay_ends_episode=stay_ends_episode,
            render_mode=render_mode,
        )
        self.person_indices = person_indices or list(range(len(dirs)))
        self.recognition = recognition
        self.world = World(self.config)
        recognizer = simulated_recognizer(threads=recognizer_threads)
        self.recognizer = SimulatedRecognizer(
            recognizer, gallery_embeddings(self.world, dirs, recognizer)
        )

    def _choose_scene(self, options: dict[str, Any]) -> int:
        scene = options.get("scene")
        if isinstance(scene, Scene):
            person = int(options.get("person", self.people.index(scene.person_dir)))
        else:
            person = self.person_indices[int(self.np_random.integers(len(self.person_indices)))]
            yaw_deg = float(self.np_random.uniform(0.0, 360.0))
            scene = Scene(self.people[person], yaw_deg, random_light(self.np_random))
        self.world.set_scene(scene)
        return person

    def _observe(self, grid: GridPose) -> Observation:
        return self.world.render_observation(grid)

    def _recognize(self, grid: GridPose) -> Recognition:
        from activeface.sim.reward import recognize_at

        return recognize_at(self.world, self.recognizer, grid, self.recognition)

    def _pose_info(self, grid: GridPose) -> dict[str, Any]:
        return {"pose": self.world.pose(grid).model_dump()}

    def faces_in_view(self) -> list[tuple[float, float, float, float]]:
        """The faces the recognition camera shows at the current pose, found by the
        recognizer's own detector (:func:`activeface.sim.reward.faces_at`): what a rule agent
        on the drone's best camera sees. Boxes as fractions of the frame, largest first."""
        from activeface.sim.reward import faces_at

        return faces_at(self.world, self.recognizer.pipeline, self._grid)

    def close(self) -> None:
        self.world.close()


class CachedActiveFaceEnv(_ActiveFaceBase):
    """The same task served from a render cache (no rendering, no recognizer: ~µs per step).

    ``cache_dir`` is a cache directory or an already loaded :class:`RenderCache` (vectorised
    envs share one in memory). Each reset draws one of the cache's scenes (``scene_indices``
    limits the draw: hold scenes or people out this way; ``reset(options={"scene_index": i})``
    picks one) and a start pose.
    """

    def __init__(
        self,
        cache_dir: Path | RenderCache,
        *,
        setup: int = 2,
        scene_indices: list[int] | None = None,
        start_distance_m: tuple[float, float] | None = None,
        episode_steps: int = EPISODE_STEPS,
        cutoff_distance: float = SIMULATED_CUTOFF_DISTANCE,
        stay_ends_episode: bool = False,
        render_mode: str | None = None,
    ) -> None:
        self.cache = (
            cache_dir if isinstance(cache_dir, RenderCache) else RenderCache.load(Path(cache_dir))
        )
        if setup == 2 and len(self.cache.spec.arcs) != self.cache.config.arc_positions:
            raise ValueError("this render cache holds arc 0 only (setup 1); build one for setup 2")
        super().__init__(
            setup=setup,
            config=self.cache.config,
            people=self.cache.people,
            start_distance_m=start_distance_m,
            episode_steps=episode_steps,
            cutoff_distance=cutoff_distance,
            stay_ends_episode=stay_ends_episode,
            render_mode=render_mode,
        )
        self.scene_indices = scene_indices or list(range(len(self.cache.scenes)))
        self._scene_index = self.scene_indices[0]
        self._poses: dict[tuple[int, GridPose], dict[str, float]] = {}

    def _choose_scene(self, options: dict[str, Any]) -> int:
        if "scene_index" in options:
            self._scene_index = int(options["scene_index"])
        else:
            pick = int(self.np_random.integers(len(self.scene_indices)))
            self._scene_index = self.scene_indices[pick]
        return self.cache.scene_person[self._scene_index]

    def _observe(self, grid: GridPose) -> Observation:
        return self.cache.observation(self._scene_index, grid)

    def _recognize(self, grid: GridPose) -> Recognition:
        return self.cache.recognition(self._scene_index, grid)

    def _pose_info(self, grid: GridPose) -> dict[str, Any]:
        # Memoised: building the pose costs more than the rest of a cached step.
        key = (self._scene_index, grid)
        pose = self._poses.get(key)
        if pose is None:
            pose = self._poses[key] = self.cache.pose(self._scene_index, grid).model_dump()
        return {"pose": dict(pose)}
