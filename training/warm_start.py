"""Warm start: behaviour cloning of the oracle's moves on a render cache, before PPO.

A deviation from the paper (which trains by PPO alone), documented in docs/training.md with the
pure-PPO result of the same budget beside it. The far field is an exploration problem: from
20 m a drone moves ~160 times before its first reward, so PPO from scratch rarely sees one.

The targets come from the cached rewards (the real recognizer on rendered pixels), for the task
PPO then trains on, where a *stay* ends the episode (``stay_ends_episode``): the value of a pose
is the best discounted confidence reachable from it, ``V(p) = max(r(p), gamma * max_q V(q))``
over the poses ``q`` one move away, found by value iteration on the pose grid. The moves whose
value equals ``V(p)`` (or *stay*, when ``r(p)`` does) are the optimal actions; the policy is
fitted to put its probability on that set (``-log sum_{a optimal} pi(a|s)``) and its value head
to ``V``. No geometry enters: which pose is best is the recognizer's verdict.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from stable_baselines3 import PPO

from activeface.actions import Action, actions_for
from activeface.reporting import progress_console
from activeface.sim.oracle import cache_setup
from activeface.sim.render_cache import RenderCache
from activeface.sim.world import GridPose

#: Poses an epoch's accuracy is measured on (an even spread; every *stay* pose besides).
ACCURACY_POSES = 4096


def _neighbor_values(values: NDArray[np.float64], action: Action) -> NDArray[np.float64]:
    """The value of the pose each grid pose reaches with ``action`` (rows: radius steps from the
    nearest; columns: every arc position in order). A move past the radius limits stays put."""
    if action is Action.FORWARD:
        return np.concatenate([values[:1], values[:-1]])
    if action is Action.BACKWARD:
        return np.concatenate([values[1:], values[-1:]])
    if action is Action.LEFT:
        return np.roll(values, 1, axis=1)
    if action is Action.RIGHT:
        return np.roll(values, -1, axis=1)
    return values


def smooth_over_distance(rewards: NDArray[np.float64], radius_steps: int) -> NDArray[np.float64]:
    """``rewards`` (rows: radius steps) averaged over the ``2 * radius_steps + 1`` nearest rows
    (fewer at the ends). One pose's reward is noisy (the framing moves the embedding by up to
    0.3 of confidence); the policy cannot see that noise, so it is taught the pose whose
    neighbourhood is best, which is where a new person's best view is likely to be."""
    if radius_steps <= 0:
        return rewards
    padded = np.concatenate([np.zeros((1, rewards.shape[1])), np.cumsum(rewards, axis=0)])
    rows = np.arange(rewards.shape[0])
    low = np.maximum(rows - radius_steps, 0)
    high = np.minimum(rows + radius_steps + 1, rewards.shape[0])
    smoothed: NDArray[np.float64] = (padded[high] - padded[low]) / (high - low)[:, None]
    return smoothed


def optimal_actions(
    rewards: NDArray[np.float64], setup: int, gamma: float
) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """(mask (rows, cols, n_actions) of the optimal actions at each pose, values (rows, cols))
    for the stay-ends-the-episode task on one scene's reward grid (see the module docstring).
    Where nothing is ever recognised every action is optimal (the mask teaches nothing)."""
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    actions = actions_for(setup)
    values = rewards.copy()
    # Values only grow and are bounded by max(rewards): at most rows + cols sweeps are needed.
    for _ in range(sum(rewards.shape) + 1):
        moved = np.max([_neighbor_values(values, a) for a in actions[1:]], axis=0)
        updated = np.maximum(rewards, gamma * moved)
        if np.array_equal(updated, values):
            break
        values = updated
    q = np.stack(
        [rewards if a is Action.STAY else gamma * _neighbor_values(values, a) for a in actions],
        axis=-1,
    )
    # A move against a radius limit leaves the pose as it is: never the way to anywhere.
    q[0, :, actions.index(Action.FORWARD)] = -np.inf
    q[-1, :, actions.index(Action.BACKWARD)] = -np.inf
    mask = (q >= values[..., None] - 1e-9) | (values == 0)[..., None]
    return mask, values


@dataclass
class WarmStartData:
    """Every cached pose of some scenes: indices into the cache, optimal-action masks, values."""

    index: NDArray[np.int64]
    """(N, 3): scene, row, column."""
    mask: NDArray[np.bool_]
    """(N, n_actions)."""
    value: NDArray[np.float32]
    """(N,)."""

    @classmethod
    def from_cache(
        cls,
        cache: RenderCache,
        scenes: list[int],
        gamma: float,
        cutoff_distance: float,
        smooth_radius_steps: int = 0,
    ) -> WarmStartData:
        setup = cache_setup(cache)
        if setup == 2 and list(cache.spec.arcs) != list(range(cache.config.arc_positions)):
            raise ValueError("a setup-2 cache must hold every arc position in order")
        indices, masks, values = [], [], []
        for scene in scenes:
            rewards = smooth_over_distance(
                cache.rewards(scene, cutoff_distance), smooth_radius_steps
            )
            mask, value = optimal_actions(rewards, setup, gamma)
            rows, cols = np.meshgrid(
                np.arange(mask.shape[0]), np.arange(mask.shape[1]), indexing="ij"
            )
            indices.append(np.stack([np.full(rows.size, scene), rows.ravel(), cols.ravel()], 1))
            masks.append(mask.reshape(-1, mask.shape[-1]))
            values.append(value.ravel())
        return cls(
            np.concatenate(indices),
            np.concatenate(masks),
            np.concatenate(values).astype(np.float32),
        )

    def frames(self, cache: RenderCache, rows: NDArray[np.int64]) -> torch.Tensor:
        """The observations of samples ``rows``, (B, 3, H, W) uint8 as SB3's policy takes them."""
        radius0, arcs = cache.config.min_radius_steps, cache.spec.arcs
        batch = np.stack(
            [
                cache.observation(int(s), GridPose(radius0 + int(r), arcs[int(c)]))
                for s, r, c in self.index[rows]
            ]
        )
        return torch.as_tensor(batch).permute(0, 3, 1, 2)


def augment(
    frames: torch.Tensor, mask: torch.Tensor, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """A random variant of a batch ((B, 3, H, W) uint8 frames, (B, n_actions) masks) for the
    warm start: brightness and contrast scaled by 0.75-1.25 and shifted by +-20 levels (lights
    the cache did not hold), and half the frames mirrored (a person seen from the mirrored
    heading). Mirroring swaps the drone's left and right, so in setup 2 those actions' columns
    swap too."""
    count = frames.shape[0]
    gain = torch.as_tensor(rng.uniform(0.75, 1.25, (count, 1, 1, 1)), dtype=torch.float32)
    offset = torch.as_tensor(rng.uniform(-20.0, 20.0, (count, 1, 1, 1)), dtype=torch.float32)
    mean = frames.float().mean(dim=(1, 2, 3), keepdim=True)
    varied = ((frames.float() - mean) * gain + mean + offset).clamp(0, 255).to(torch.uint8)
    flip = torch.as_tensor(rng.random(count) < 0.5)
    varied[flip] = varied[flip].flip(dims=[3])
    mask = mask.clone()
    if mask.shape[1] == len(actions_for(2)):
        left, right = actions_for(2).index(Action.LEFT), actions_for(2).index(Action.RIGHT)
        mask[flip, left], mask[flip, right] = mask[flip, right], mask[flip, left]
    return varied, mask


def stay_weights(mask: NDArray[np.bool_], stay_share: float) -> NDArray[np.float32]:
    """Per-sample loss weights giving the poses where *stay* is optimal ``stay_share`` of the
    total: they are ~1 % of the poses, and a policy that never stays recognises nobody."""
    stay = mask[:, 0] & ~mask.all(axis=1)
    fraction = float(stay.mean())
    if fraction == 0.0 or fraction >= stay_share:
        return np.ones(len(mask), np.float32)
    weight = stay_share / (1.0 - stay_share) * (1.0 - fraction) / fraction
    return np.where(stay, weight, 1.0).astype(np.float32)


def _losses(
    model: PPO,
    frames: torch.Tensor,
    mask: torch.Tensor,
    value: torch.Tensor,
    weight: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(policy loss, value loss, argmax-in-the-optimal-set per sample) of one batch."""
    distribution = model.policy.get_distribution(frames).distribution
    assert isinstance(distribution, torch.distributions.Categorical)
    log_probs = distribution.logits
    per_sample = -torch.logsumexp(log_probs.masked_fill(~mask, -torch.inf), dim=1)
    policy_loss = (per_sample * weight).sum() / weight.sum()
    value_loss = torch.nn.functional.mse_loss(model.policy.predict_values(frames).squeeze(1), value)
    hits = mask.gather(1, log_probs.argmax(dim=1, keepdim=True)).squeeze(1)
    return policy_loss, value_loss, hits


def accuracy(
    model: PPO,
    cache: RenderCache,
    data: WarmStartData,
    batch_size: int = 512,
    max_poses: int = ACCURACY_POSES,
) -> dict[str, float | None]:
    """``all``: the fraction of poses where the policy's most probable action is an optimal
    one; ``stay``: the same over the poses where only *stay* is. Over every pose, or over an
    even spread of ``max_poses`` of them plus every stay pose."""
    only_stay = data.mask[:, 0] & (data.mask.sum(axis=1) == 1)
    chosen = np.arange(len(data.index))
    if len(chosen) > max_poses:
        spread = np.linspace(0, len(chosen) - 1, max_poses).astype(np.int64)
        chosen = np.union1d(spread, np.flatnonzero(only_stay))
    hits = []
    with torch.no_grad():
        for start in range(0, len(chosen), batch_size):
            rows = chosen[start : start + batch_size]
            _, _, batch_hits = _losses(
                model,
                data.frames(cache, rows),
                torch.as_tensor(data.mask[rows]),
                torch.as_tensor(data.value[rows]),
                torch.ones(len(rows)),
            )
            hits.append(batch_hits.numpy())
    if not hits:
        return {"all": None, "stay": None}
    hit = np.concatenate(hits)
    stay = only_stay[chosen]
    return {
        "all": round(float(hit.mean()), 4),
        "stay": round(float(hit[stay].mean()), 4) if stay.any() else None,
    }


def warm_start(
    model: PPO,
    cache: RenderCache,
    train_scenes: list[int],
    held_scenes: list[int],
    *,
    gamma: float,
    epochs: int,
    cutoff_distance: float,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    stay_share: float = 0.25,
    epoch_poses: int | None = None,
    smooth_radius_steps: int = 0,
    augmented: bool = False,
    seed: int = 0,
) -> dict[str, Any]:
    """Fit ``model``'s policy and value heads to the oracle's actions and values on the poses
    of ``train_scenes`` for ``epochs`` passes (each over all of them, or over ``epoch_poses``
    drawn anew: setup 2 has ~130 k); returns per-epoch losses and accuracies (on the
    training poses and on ``held_scenes``' poses) and the wall time."""
    from activeface.reporting import Progress

    started = time.perf_counter()
    train_data = WarmStartData.from_cache(
        cache, train_scenes, gamma, cutoff_distance, smooth_radius_steps
    )
    held_data = WarmStartData.from_cache(
        cache, held_scenes, gamma, cutoff_distance, smooth_radius_steps
    )
    weights = stay_weights(train_data.mask, stay_share)
    optimizer = torch.optim.Adam(model.policy.parameters(), lr=learning_rate)
    rng = np.random.default_rng(seed)
    history: list[dict[str, Any]] = []
    model.policy.set_training_mode(True)
    with Progress(console=progress_console()) as progress:
        task = progress.add_task("warm start (oracle moves)", total=epochs)
        for epoch in range(epochs):
            order = rng.permutation(len(train_data.index))[:epoch_poses]
            losses = []
            for start in range(0, len(order), batch_size):
                rows = order[start : start + batch_size]
                frames = train_data.frames(cache, rows)
                mask = torch.as_tensor(train_data.mask[rows])
                if augmented:
                    frames, mask = augment(frames, mask, rng)
                policy_loss, value_loss, _ = _losses(
                    model,
                    frames,
                    mask,
                    torch.as_tensor(train_data.value[rows]),
                    torch.as_tensor(weights[rows]),
                )
                loss = policy_loss + 0.5 * value_loss
                optimizer.zero_grad()
                loss.backward()  # type: ignore[no-untyped-call]
                torch.nn.utils.clip_grad_norm_(model.policy.parameters(), 0.5)
                optimizer.step()
                losses.append(loss.item())
            model.policy.set_training_mode(False)
            history.append(
                {
                    "epoch": epoch + 1,
                    "loss": round(float(np.mean(losses)), 5),
                    "train_accuracy": accuracy(model, cache, train_data),
                    "held_out_accuracy": accuracy(model, cache, held_data),
                }
            )
            model.policy.set_training_mode(True)
            progress.update(task, advance=1)
            entry = history[-1]
            train_hits, held_hits = entry["train_accuracy"], entry["held_out_accuracy"]
            progress.console.print(
                f"warm start {entry['epoch']}/{epochs}: loss {entry['loss']:.3f}; optimal "
                f"action train {train_hits['all']} (stay {train_hits['stay']}), held out "
                f"{held_hits['all']} (stay {held_hits['stay']})",
                overflow="fold",
            )
    model.policy.set_training_mode(False)
    return {
        "epochs": epochs,
        "gamma": gamma,
        "learning_rate": learning_rate,
        "train_poses": len(train_data.index),
        "held_out_poses": len(held_data.index),
        "stay_optimal_fraction": round(float(train_data.mask[:, 0].mean()), 4),
        "stay_share": stay_share,
        "epoch_poses": epoch_poses or len(train_data.index),
        "smooth_radius_steps": smooth_radius_steps,
        "augmented": augmented,
        "history": history,
        "wall_s": round(time.perf_counter() - started, 1),
    }
