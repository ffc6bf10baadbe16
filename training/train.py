"""``activeface train``: PPO with the paper's network on a render cache, read top to bottom.

1. Load the render cache once; split its people into training and held-out identities (the
   gallery always holds everyone, so held-out people are still impostors for the others).
2. Vectorise ``envs`` cached envs over the training scenes. In the paper's task (every *stay*
   rewarded) rewards are normalised, since the value head is tanh and returns must stay within
   its range; with ``stay_ends_episode`` a return is one confidence in [0, 1] and is left as is.
3. Optionally warm-start the network on the oracle's moves (:mod:`activeface.training.warm_start`).
4. PPO (Adam) with :class:`PaperPolicy`; TensorBoard logs, periodic checkpoints with the
   normaliser, a progress bar, ``--resume`` from the latest checkpoint, and every ``eval_every``
   steps a greedy evaluation on the held-out people's cached scenes as a fraction of the oracle
   (``evaluations.json``; the best one is kept as ``best.zip``).
5. Save ``final.zip``, evaluate ``best.zip`` on the held-out people, write ``summary.json``.
"""

from __future__ import annotations

import json
import re
import time
import warnings
from pathlib import Path
from typing import Any

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from activeface.actions import STEP_BUDGET
from activeface.decision import SIMULATED_CUTOFF_DISTANCE
from activeface.machine import code_commit, describe_machine
from activeface.sim.env import CachedActiveFaceEnv
from activeface.sim.render_cache import RenderCache
from activeface.sim.settings import PAPER_GRID
from activeface.training.episodes import evaluate_on_cache
from activeface.training.options import TrainOptions
from activeface.training.policy import PaperPolicy
from activeface.training.warm_start import warm_start


def split_people(cache: RenderCache, holdout: int) -> tuple[list[int], list[int]]:
    """(training scene indices, held-out scene indices) by person."""
    people = len(cache.people)
    if not 0 <= holdout < people:
        raise ValueError(f"holdout must be in [0, {people - 1}] for {people} people")
    held = set(range(people - holdout, people))
    train = [i for i, p in enumerate(cache.scene_person) if p not in held]
    test = [i for i, p in enumerate(cache.scene_person) if p in held]
    return train, test


def latest_checkpoint(out: Path) -> Path | None:
    """The checkpoint with the most steps under ``out/checkpoints``."""
    found = list((out / "checkpoints").glob("ppo_*_steps.zip"))
    if not found:
        return None
    return max(found, key=lambda p: int(re.findall(r"_(\d+)_steps", p.name)[0]))


class HeldOutEvaluation(BaseCallback):
    """Greedy episodes on the held-out scenes every ``every`` steps (and before the first):
    logged to TensorBoard and ``out/evaluations.json``; the best by mean confidence (the
    fraction of the oracle, whose starts are fixed) is saved as ``out/best.zip``."""

    def __init__(self, evaluate: Any, out: Path, every: int, resume: bool) -> None:
        super().__init__()
        self._evaluate = evaluate
        self._out = out
        self._every = every
        self._next = 0
        past = out / "evaluations.json"
        self.history: list[dict[str, Any]] = (
            json.loads(past.read_text()) if resume and past.exists() else []
        )
        self.best: float | None = max((e["mean_confidence"] for e in self.history), default=None)

    def _run(self) -> None:
        result = self._evaluate(self.model)
        entry = {
            "steps": int(self.num_timesteps),
            "mean_confidence": round(result["mean_confidence"], 4),
            "success_rate": round(result["success_rate"], 4),
            "oracle_fraction": result["oracle_fraction"],
        }
        self.history.append(entry)
        for key in ("mean_confidence", "success_rate"):
            self.logger.record(f"held_out/{key}", entry[key])
        if entry["oracle_fraction"] is not None:
            self.logger.record("held_out/oracle_fraction", entry["oracle_fraction"])
        (self._out / "evaluations.json").write_text(json.dumps(self.history, indent=1))
        if self.best is None or entry["mean_confidence"] > self.best:
            self.best = entry["mean_confidence"]
            self.model.save(self._out / "best.zip")

    def _on_training_start(self) -> None:
        self._run()
        self._next = self.num_timesteps + self._every if self._every > 0 else 2**62

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._run()
            self._next = self.num_timesteps + self._every
        return True

    def _on_training_end(self) -> None:
        if self.history[-1]["steps"] != self.num_timesteps:
            self._run()


def train(options: TrainOptions) -> dict[str, Any]:
    torch.set_num_threads(options.torch_threads)
    started = time.perf_counter()
    out = options.out
    out.mkdir(parents=True, exist_ok=True)

    cache = RenderCache.load(options.cache)
    train_scenes, held_scenes = split_people(cache, options.holdout)

    def make_env(rank: int) -> Any:
        def thunk() -> Monitor:
            env = CachedActiveFaceEnv(
                cache,
                setup=options.setup,
                scene_indices=train_scenes,
                episode_steps=options.episode_steps,
                stay_ends_episode=options.stay_ends_episode,
            )
            env.reset(seed=options.seed * 1000 + rank)
            return Monitor(env)

        return thunk

    venv = DummyVecEnv([make_env(rank) for rank in range(options.envs)])
    checkpoint = latest_checkpoint(out) if options.resume else None
    normalizer_path = out / "checkpoints" / "ppo_vecnormalize_{}_steps.pkl"
    if checkpoint is not None:
        steps_done = int(re.findall(r"_(\d+)_steps", checkpoint.name)[0])
        env = VecNormalize.load(str(normalizer_path).format(steps_done), venv)
        model = PPO.load(checkpoint, env=env, device="cpu")
    else:
        env = VecNormalize(
            venv, norm_obs=False, norm_reward=not options.stay_ends_episode, gamma=options.gamma
        )
        model = PPO(
            PaperPolicy,
            env,
            learning_rate=options.learning_rate,
            n_steps=options.n_steps,
            batch_size=options.batch_size,
            n_epochs=options.epochs,
            gamma=options.gamma,
            gae_lambda=options.gae_lambda,
            clip_range=options.clip_range,
            ent_coef=options.ent_coef,
            seed=options.seed,
            tensorboard_log=str(out / "tensorboard"),
            device="cpu",
            verbose=0,
        )
    warm: dict[str, Any] | None = None
    if checkpoint is None and options.warm_start_epochs > 0:
        warm = warm_start(
            model,
            cache,
            train_scenes,
            held_scenes,
            gamma=options.gamma,
            epochs=options.warm_start_epochs,
            cutoff_distance=SIMULATED_CUTOFF_DISTANCE,
            epoch_poses=options.warm_start_epoch_poses,
            smooth_radius_steps=options.warm_start_smooth_steps,
            augmented=options.warm_start_augment,
            stay_share=options.warm_start_stay_share,
            seed=options.seed,
        )
        (out / "warm_start.json").write_text(json.dumps(warm, indent=1))
    elif (out / "warm_start.json").exists():
        warm = json.loads((out / "warm_start.json").read_text())
    starts = options.eval_starts_m or list(PAPER_GRID[options.setup][0])

    def evaluate(policy_model: PPO) -> dict[str, Any]:
        return evaluate_on_cache(
            lambda frame: int(policy_model.predict(frame, deterministic=True)[0]),
            cache,
            setup=options.setup,
            scenes=held_scenes or train_scenes,
            starts_m=[float(s) for s in starts],
            max_steps=STEP_BUDGET,
        )

    evaluations = HeldOutEvaluation(evaluate, out, options.eval_every, checkpoint is not None)
    remaining = max(0, options.steps - model.num_timesteps)
    # SB3's progress bar is tqdm's rich bar, which warns that it is experimental.
    warnings.filterwarnings("ignore", message="rich is experimental")
    model.learn(
        total_timesteps=remaining,
        callback=CallbackList(
            [
                CheckpointCallback(
                    save_freq=max(1, options.checkpoint_every // options.envs),
                    save_path=str(out / "checkpoints"),
                    name_prefix="ppo",
                    save_vecnormalize=True,
                ),
                evaluations,
            ]
        ),
        progress_bar=True,
        reset_num_timesteps=checkpoint is None,
    )
    model.save(out / "final.zip")
    env.save(str(out / "vecnormalize.pkl"))
    wall_s = time.perf_counter() - started

    best = PPO.load(out / "best.zip", device="cpu")
    evaluation = evaluate(best)
    summary = {
        "setup": options.setup,
        "steps": int(model.num_timesteps),
        "model": "best.zip",
        "wall_s": round(wall_s, 1),
        "steps_per_s": round(remaining / wall_s, 1) if wall_s else None,
        "cache": str(options.cache),
        "observation_px": list(cache.config.observation_size),
        "observation_resize": cache.config.observation_resize,
        "hires_px": [cache.config.hires_width_px, cache.config.hires_height_px],
        "recognition": cache.spec.recognition,
        "arc_step_deg": cache.config.arc_step_deg,
        "people": [str(p) for p in cache.people],
        "train_people": sorted({cache.scene_person[i] for i in train_scenes}),
        "held_out_people": sorted({cache.scene_person[i] for i in held_scenes}),
        "warm_start": warm,
        "evaluations": evaluations.history,
        "evaluation_held_out": evaluation,
        "options": options.model_dump(mode="json"),
        "machine": describe_machine(),
        "code_commit": code_commit(),
        "recipe": options.recipe,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
