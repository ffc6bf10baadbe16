"""``activeface export RUN --out models/policy-setupN.onnx``: the edge's policy artifact.

The ONNX graph takes one frame exactly as the Zenoh contract carries it once resized to the
model's input: ``frame``, uint8 (H, W, 3), RGB. Inside the graph: channel-first, float, / 255,
the paper's trunk and heads. Outputs: ``probs`` float32 (1, n_actions), softmax over the setup's
actions in :class:`activeface.actions.Action` order; ``value`` float32 (1, 1), in [-1, 1].
Frames of another size are resized by the edge with :func:`activeface.frames.resize_frame`
(what the model card's ``input.resize`` names), as the training observations were.

Beside it: ``<name>.int8.onnx`` (weights quantised to int8 by ONNX Runtime's dynamic
quantisation) and ``<name>.json``, the model card.
"""

from __future__ import annotations

import json
import logging
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

from activeface.actions import actions_for
from activeface.digests import sha256_file
from activeface.sim.render_cache import RenderCache

OPSET = 17


class _FramePolicy(nn.Module):
    """uint8 (H, W, 3) frame -> (probs, value), the SB3 policy's own layers."""

    def __init__(self, policy: ActorCriticPolicy) -> None:
        super().__init__()
        self.features = policy.features_extractor
        self.mlp = policy.mlp_extractor
        self.action_net = policy.action_net
        self.value_net = policy.value_net

    def forward(self, frame: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = frame.permute(2, 0, 1).unsqueeze(0).to(torch.float32) / 255.0
        latent_pi, latent_vf = self.mlp(self.features(x))
        return torch.softmax(self.action_net(latent_pi), dim=-1), self.value_net(latent_vf)


def sb3_probs(model: PPO, frames: NDArray[np.uint8]) -> NDArray[np.float32]:
    """Action probabilities of the SB3 policy for (N, H, W, 3) frames."""
    policy = model.policy
    with torch.no_grad():
        obs = torch.as_tensor(frames).permute(0, 3, 1, 2)
        distribution = policy.get_distribution(obs).distribution
        assert isinstance(distribution, torch.distributions.Categorical)
        probs: NDArray[np.float32] = distribution.probs.numpy().astype(np.float32)
        return probs


def onnx_probs(path: Path, frames: NDArray[np.uint8]) -> NDArray[np.float32]:
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return np.concatenate([session.run(["probs"], {"frame": f})[0] for f in frames])


def export_policy(run: Path, out: Path, frames_from: RenderCache | None = None) -> dict[str, Any]:
    """Export ``run``'s final model to ``out`` (+ int8 + card); returns the card."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    summary = json.loads((run / "summary.json").read_text())
    model = PPO.load(run / "final.zip", device="cpu")
    width_px, height_px = summary["observation_px"]
    wrapper = _FramePolicy(model.policy).eval()
    out.parent.mkdir(parents=True, exist_ok=True)
    example = torch.zeros((height_px, width_px, 3), dtype=torch.uint8)
    with warnings.catch_warnings():
        # The TorchScript exporter: the dynamo one needs onnxscript, which we do not install.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            wrapper,
            (example,),
            str(out),
            input_names=["frame"],
            output_names=["probs", "value"],
            opset_version=OPSET,
            dynamo=False,
        )
    int8 = out.with_suffix(".int8.onnx")
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.WARNING)  # the quantiser logs every tensor at INFO on the root logger
    try:
        # The fully connected layers hold ~97% of the weights; the convolutions stay float,
        # which keeps the int8 model's actions those of the float one (per-channel scales).
        quantize_dynamic(
            str(out),
            str(int8),
            weight_type=QuantType.QInt8,
            per_channel=True,
            op_types_to_quantize=["MatMul", "Gemm"],
        )
    finally:
        root.setLevel(level)

    cache = frames_from or RenderCache.load(Path(summary["cache"]))
    frames = sample_frames(cache, 1000, seed=0)
    reference = sb3_probs(model, frames[:100])
    fp32 = onnx_probs(out, frames[:100])
    full = onnx_probs(out, frames)
    quantised = onnx_probs(int8, frames)
    setup = int(summary["setup"])
    card = {
        "name": out.stem,
        "format": "onnx",
        "opset": OPSET,
        "input": {
            "name": "frame",
            "dtype": "uint8",
            "shape": [height_px, width_px, 3],
            "layout": "HWC RGB, one frame (no batch axis)",
            "resize": "activeface.frames.resize_frame (Pillow bilinear, antialiased) from any size",
        },
        "outputs": {
            "probs": "float32 (1, n_actions): softmax over actions",
            "value": "float32 (1, 1): state value, tanh",
        },
        "setup": setup,
        "actions": [a.label for a in actions_for(setup)],
        "arc_step_deg": summary["arc_step_deg"],
        "training": {
            "steps": summary["steps"],
            "wall_s": summary["wall_s"],
            "machine": summary["machine"],
            "cache": summary["cache"],
            "hires_px": summary["hires_px"],
            "recognition": summary.get("recognition", "full"),
            "people": summary["people"],
            "train_people": summary["train_people"],
            "held_out_people": summary["held_out_people"],
            "options": summary["options"],
        },
        "evaluation_held_out_cached": summary["evaluation_held_out"],
        "parity": {
            "onnx_vs_sb3_max_abs_diff_probs_100_frames": float(np.abs(fp32 - reference).max()),
            "int8_same_action_1000_frames": float(
                np.mean(full.argmax(axis=1) == quantised.argmax(axis=1))
            ),
        },
        "files": {
            out.name: {"sha256": sha256_file(out), "bytes": out.stat().st_size},
            int8.name: {"sha256": sha256_file(int8), "bytes": int8.stat().st_size},
        },
        "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    out.with_suffix(".json").write_text(json.dumps(card, indent=1))
    return card


def sample_frames(cache: RenderCache, count: int, seed: int) -> NDArray[np.uint8]:
    """``count`` observation frames drawn from the cache's scenes and poses."""
    rng = np.random.default_rng(seed)
    from activeface.sim.world import GridPose

    radii = list(cache.spec.radius_steps)
    frames = []
    for _ in range(count):
        scene = int(rng.integers(len(cache.scenes)))
        grid = GridPose(int(rng.choice(radii)), int(rng.choice(cache.spec.arcs)))
        frames.append(cache.observation(scene, grid))
    return np.stack(frames)
