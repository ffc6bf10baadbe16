"""``activeface train``: PPO with the paper's network on a render cache, read top to bottom.

1. Load the render cache once; split its people into training and held-out identities (the
   gallery always holds everyone, so held-out people are still impostors for the others).
2. Vectorise ``envs`` cached envs over the training scenes; normalise rewards (the value head is
   tanh, so returns must stay within its range).
3. PPO (Adam, lr 3e-4) with :class:`PaperPolicy`; TensorBoard logs, periodic checkpoints with the
   normaliser, a progress bar, ``--resume`` from the latest checkpoint.
4. Save ``final.zip``, evaluate greedily on the held-out people, write ``summary.json``.
"""

from __future__ import annotations

import json
import re
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from activeface.machine import describe_machine
from activeface.sim.env import CachedActiveFaceEnv
from activeface.sim.oracle import PAPER_GRID
from activeface.sim.render_cache import RenderCache
from activeface.training.episodes import evaluate_on_cache
from activeface.training.policy import PaperPolicy


@dataclass
class TrainOptions:
    setup: int
    steps: int
    out: Path
    cache: Path
    seed: int = 0
    envs: int = 8
    holdout: int = 3
    """The last ``holdout`` people of the cache are never trained on."""
    episode_steps: int = 1000
    n_steps: int = 256
    batch_size: int = 256
    epochs: int = 4
    learning_rate: float = 3e-4
    gamma: float = 0.99
    ent_coef: float = 0.01
    checkpoint_every: int = 100_000
    torch_threads: int = 2
    resume: bool = False
    eval_starts_m: list[float] = field(default_factory=list)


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
            )
            env.reset(seed=options.seed * 1000 + rank)
            return Monitor(env)

        return thunk

    venv = DummyVecEnv([make_env(rank) for rank in range(options.envs)])
    checkpoint = latest_checkpoint(out) if options.resume else None
    normaliser_path = out / "checkpoints" / "ppo_vecnormalize_{}_steps.pkl"
    if checkpoint is not None:
        steps_done = int(re.findall(r"_(\d+)_steps", checkpoint.name)[0])
        env = VecNormalize.load(str(normaliser_path).format(steps_done), venv)
        model = PPO.load(checkpoint, env=env, device="cpu")
    else:
        env = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=options.gamma)
        model = PPO(
            PaperPolicy,
            env,
            learning_rate=options.learning_rate,
            n_steps=options.n_steps,
            batch_size=options.batch_size,
            n_epochs=options.epochs,
            gamma=options.gamma,
            ent_coef=options.ent_coef,
            seed=options.seed,
            tensorboard_log=str(out / "tensorboard"),
            device="cpu",
            verbose=0,
        )
    remaining = max(0, options.steps - model.num_timesteps)
    # SB3's progress bar is tqdm's rich bar, which warns that it is experimental.
    warnings.filterwarnings("ignore", message="rich is experimental")
    model.learn(
        total_timesteps=remaining,
        callback=CheckpointCallback(
            save_freq=max(1, options.checkpoint_every // options.envs),
            save_path=str(out / "checkpoints"),
            name_prefix="ppo",
            save_vecnormalize=True,
        ),
        progress_bar=True,
        reset_num_timesteps=checkpoint is None,
    )
    model.save(out / "final.zip")
    env.save(str(out / "vecnormalize.pkl"))
    wall_s = time.perf_counter() - started

    starts = options.eval_starts_m or list(PAPER_GRID[options.setup][0])
    evaluation = evaluate_on_cache(
        lambda frame: int(model.predict(frame, deterministic=True)[0]),
        cache,
        setup=options.setup,
        scenes=held_scenes or train_scenes,
        starts_m=[float(s) for s in starts],
        max_steps=400,
    )
    summary = {
        "setup": options.setup,
        "steps": int(model.num_timesteps),
        "wall_s": round(wall_s, 1),
        "steps_per_s": round(remaining / wall_s, 1) if wall_s else None,
        "cache": str(options.cache),
        "observation_px": list(cache.config.observation_size),
        "hires_px": [cache.config.hires_width_px, cache.config.hires_height_px],
        "recognition": cache.spec.recognition,
        "arc_step_deg": cache.config.arc_step_deg,
        "people": [str(p) for p in cache.people],
        "train_people": sorted({cache.scene_person[i] for i in train_scenes}),
        "held_out_people": sorted({cache.scene_person[i] for i in held_scenes}),
        "evaluation_held_out": evaluation,
        "options": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(options).items()},
        "machine": describe_machine(),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
