"""The paper's policy/value network as a stable-baselines3 policy.

Input: uint8 frames, (3, H, W) after SB3's channel-first transpose, scaled to [0, 1].
Shared trunk: conv 16 filters 8x8 stride 4, ReLU; conv 32 filters 4x4 stride 2, ReLU; fully
connected 256, ReLU. Heads: policy logits (softmax over the setup's actions) and a value of one
unit with tanh, as in the paper; rewards are normalised during training so returns fit tanh's
range.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch
from stable_baselines3.common.policies import ActorCriticCnnPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

FEATURES = 256


class PaperCnn(BaseFeaturesExtractor):
    """The shared trunk; ``observation_space`` is SB3's channel-first uint8 image space."""

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = FEATURES) -> None:
        super().__init__(observation_space, features_dim)
        channels = int(observation_space.shape[0])
        self.convs = nn.Sequential(
            nn.Conv2d(channels, 16, kernel_size=8, stride=4),
            nn.ReLU(),
            nn.Conv2d(16, 32, kernel_size=4, stride=2),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = int(self.convs(torch.zeros(1, *observation_space.shape)).shape[1])
        self.fc = nn.Sequential(nn.Linear(flat, features_dim), nn.ReLU())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.fc(self.convs(observations))  # type: ignore[no-any-return]


class PaperPolicy(ActorCriticCnnPolicy):
    """SB3 actor-critic with :class:`PaperCnn`, linear heads and a tanh value head."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("features_extractor_class", PaperCnn)
        kwargs.setdefault("net_arch", {"pi": [], "vf": []})
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        # Tanh adds no parameters, so the optimizer built by super() still holds them all.
        self.value_net = nn.Sequential(self.value_net, nn.Tanh())  # type: ignore[assignment]
