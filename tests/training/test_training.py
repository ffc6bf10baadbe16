"""PPO with the paper's network on a real (small) render cache, resume, and ONNX export parity."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from activeface.sim.render_cache import RenderCache, build, plan_cache
from activeface.sim.settings import WorldConfig
from activeface.training.export import export_policy, onnx_probs, sample_frames, sb3_probs
from activeface.training.options import TrainOptions
from activeface.training.policy import PaperCnn
from activeface.training.train import train

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def setup1_cache(
    people: list[Path], small_world: WorldConfig, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    spec = plan_cache(small_world, people, setup=1)
    root = tmp_path_factory.mktemp("cache_s1")
    for _ in build(root, spec, workers=2):
        pass
    return root


@pytest.fixture(scope="module")
def run(setup1_cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    options = TrainOptions(
        setup=1, steps=256, out=out, cache=setup1_cache, envs=2, holdout=1, episode_steps=50,
        n_steps=64, batch_size=64, epochs=1, checkpoint_every=128, eval_starts_m=[0.5, 1.0],
        stay_ends_episode=True, gamma=0.995, warm_start_epochs=3, eval_every=128,
    )  # fmt: skip
    train(options)
    return out


def test_the_trunk_is_the_papers() -> None:
    import gymnasium as gym

    trunk = PaperCnn(gym.spaces.Box(0, 255, (3, 120, 160), np.uint8))
    convs = [m for m in trunk.convs if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (16, (8, 8), (4, 4)),
        (32, (4, 4), (2, 2)),
    ]
    assert trunk.fc[0].out_features == 256
    assert trunk.fc[0].in_features == 32 * 13 * 18  # 160x120 -> 39x29 -> 18x13


def test_training_writes_a_model_checkpoints_logs_and_a_summary(run: Path) -> None:
    summary = json.loads((run / "summary.json").read_text())
    assert summary["steps"] == 256
    assert summary["held_out_people"] == [2] and summary["train_people"] == [0, 1]
    assert (run / "final.zip").exists() and (run / "vecnormalize.pkl").exists()
    assert sorted(p.name for p in (run / "checkpoints").glob("ppo_*_steps.zip")) == [
        "ppo_128_steps.zip",
        "ppo_256_steps.zip",
    ]
    assert any((run / "tensorboard").rglob("events.out.tfevents.*"))
    # Held-out evaluations before PPO (after the warm start) and every 128 steps, to the end;
    # best.zip is the best of them and is what the summary evaluates and export ships.
    history = json.loads((run / "evaluations.json").read_text())
    assert [e["steps"] for e in history] == [0, 128, 256]
    assert summary["model"] == "best.zip" and (run / "best.zip").exists()
    best = max(e["mean_confidence"] for e in history)
    assert summary["evaluation_held_out"]["mean_confidence"] == pytest.approx(best, abs=1e-4)
    warm = summary["warm_start"]
    assert [h["epoch"] for h in warm["history"]] == [1, 2, 3]
    assert warm["train_poses"] == 2 * 6 and warm["held_out_poses"] == 6  # 0.5-1 m
    assert len(summary["code_commit"]) >= 7
    evaluation = summary["evaluation_held_out"]
    assert len(evaluation["cells"]) == 2 and 0.0 <= evaluation["mean_confidence"] < 1.0
    # Beside the oracle of the same starts and budget, which no policy can beat.
    assert summary["recognition"] == "window"
    for cell in evaluation["cells"]:
        assert cell["confidence"] <= cell["oracle_confidence"] + 1e-4
    assert evaluation["oracle_mean_confidence"] > 0  # the held-out person is recognisable
    fraction = evaluation["oracle_fraction"]
    assert fraction == pytest.approx(
        evaluation["mean_confidence"] / evaluation["oracle_mean_confidence"]
    )


def test_resume_goes_on_from_the_latest_checkpoint(run: Path, setup1_cache: Path) -> None:
    options = TrainOptions(
        setup=1, steps=384, out=run, cache=setup1_cache, envs=2, holdout=1, episode_steps=50,
        n_steps=64, batch_size=64, epochs=1, checkpoint_every=128, eval_starts_m=[1.0],
        resume=True,
    )  # fmt: skip
    assert train(options)["steps"] == 384


def test_export_matches_sb3_and_takes_the_contracts_uint8_frame(
    run: Path, setup1_cache: Path, tmp_path: Path
) -> None:
    from stable_baselines3 import PPO

    out = tmp_path / "policy-test.onnx"
    card = export_policy(run, out)
    graph = onnx.load(str(out)).graph
    (frame,) = graph.input
    assert frame.name == "frame"
    assert frame.type.tensor_type.elem_type == onnx.TensorProto.UINT8
    assert [d.dim_value for d in frame.type.tensor_type.shape.dim] == [60, 80, 3]
    assert [o.name for o in graph.output] == ["probs", "value"]

    frames = sample_frames(RenderCache.load(setup1_cache), 100, seed=1)
    model = PPO.load(run / "best.zip", device="cpu")
    assert np.abs(onnx_probs(out, frames) - sb3_probs(model, frames)).max() <= 1e-5
    assert card["parity"]["onnx_vs_sb3_max_abs_diff_probs_100_frames"] <= 1e-5
    assert card["actions"] == ["stay", "forward", "backward"]
    assert card["input"]["shape"] == [60, 80, 3]
    int8 = out.with_suffix(".int8.onnx")
    assert int8.stat().st_size < out.stat().st_size
    assert onnx_probs(int8, frames[:5]).shape == (5, 3)


SHIPPED = Path(__file__).resolve().parents[2] / "models" / "policy-setup1.onnx"


def test_the_shipped_int8_policy_acts_as_the_float_one(people: list[Path]) -> None:
    from activeface.client.controllers import OnnxPolicy
    from activeface.sim.person_scene import random_light
    from activeface.sim.world import GridPose, Scene, World

    card = json.loads(SHIPPED.with_suffix(".json").read_text())
    for name, entry in card["files"].items():
        assert hashlib.sha256((SHIPPED.parent / name).read_bytes()).hexdigest() == entry["sha256"]
        assert entry["bytes"] <= 10 * 1024 * 1024
    assert card["parity"]["int8_same_action_1000_frames"] >= 0.99
    fp32, int8 = OnnxPolicy(SHIPPED), OnnxPolicy(SHIPPED.with_suffix(".int8.onnx"))
    rng = np.random.default_rng(0)
    same = total = 0
    with World() as world:  # people never trained on, in new lights and distances
        for person in people:
            for _ in range(70):
                world.set_scene(Scene(person, 30.0, random_light(rng)))
                frame = world.render_policy(GridPose(int(rng.integers(5, 201)), 0))
                same += int(np.argmax(fp32.probs(frame)) == np.argmax(int8.probs(frame)))
                total += 1
    assert same / total >= 0.99


def test_the_card_names_no_machine_path_and_binds_the_files(
    run: Path, setup1_cache: Path, tmp_path: Path
) -> None:
    from activeface.client.controllers import OnnxPolicy
    from activeface.model_card import PolicyCardError, card_digest

    out = tmp_path / "policy-card.onnx"
    card = export_policy(run, out)
    text = out.with_suffix(".json").read_text()
    assert str(tmp_path) not in text and str(setup1_cache) not in text and '"/' not in text
    assert [p["index"] for p in card["training"]["people"]] == [0, 1, 2]
    assert len(card["training"]["cache"]["content_sha256"]) == 64
    assert card["intended_use"] and card["limitations"] and "Apache-2.0" in card["licence"]
    metadata = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert metadata["setup"] == "1" and json.loads(metadata["input_shape"]) == [60, 80, 3]
    assert json.loads(metadata["actions"]) == ["stay", "forward", "backward"]
    assert metadata["card_sha256"] == card_digest(card)
    listed = card["onnx_metadata_props"]
    assert {k: v for k, v in metadata.items() if k != "card_sha256"} == {
        k: v for k, v in listed.items() if k != "card_sha256"
    }
    assert set(listed) == set(metadata)
    policy = OnnxPolicy(out)
    assert policy.setup == 1
    # The edge resizes frames as the cache made the training observations.
    assert card["input"]["resize"] == metadata["input_resize"] == "area"
    assert policy.input_resize == RenderCache.load(setup1_cache).config.observation_resize

    # A model that is not the card's (one byte changed) and a card edited after export.
    tampered = bytearray(out.read_bytes())
    tampered[-1] ^= 1
    out.write_bytes(bytes(tampered))
    with pytest.raises(PolicyCardError, match="does not match its model card"):
        OnnxPolicy(out)
    card = export_policy(run, out)
    card["setup"] = 2
    out.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(PolicyCardError, match="changed after"):
        OnnxPolicy(out)
    card["setup"], card["input"]["resize"] = 1, "bicubic"
    out.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(PolicyCardError, match=r"input\.resize 'bicubic'"):
        OnnxPolicy(out)
    out.with_suffix(".json").unlink()
    with pytest.raises(PolicyCardError, match="no model card"):
        OnnxPolicy(out.with_suffix(".int8.onnx"))


def test_the_train_command_passes_every_lever_on(setup1_cache: Path, tmp_path: Path) -> None:
    from activeface.cli import main

    out = tmp_path / "cli-run"
    assert main([
        "train", "--setup", "1", "--steps", "64", "--out", str(out), "--cache", str(setup1_cache),
        "--envs", "2", "--holdout", "1", "--episode-steps", "20", "--n-steps", "32",
        "--batch-size", "32", "--epochs", "1", "--stay-ends-episode", "--gamma", "0.98",
        "--learning-rate", "2e-4", "--clip-range", "0.15", "--ent-coef", "0.002",
        "--warm-start-epochs", "1", "--warm-start-stay-share", "0.5",
        "--warm-start-smooth-steps", "1", "--warm-start-augment", "--eval-every", "0",
    ]) == 0  # fmt: skip
    options = json.loads((out / "summary.json").read_text())["options"]
    assert options["stay_ends_episode"] and options["gamma"] == 0.98
    assert (options["learning_rate"], options["clip_range"], options["ent_coef"]) == (
        2e-4,
        0.15,
        0.002,
    )
    warm = json.loads((out / "warm_start.json").read_text())
    assert (warm["stay_share"], warm["smooth_radius_steps"], warm["augmented"]) == (0.5, 1, True)
    assert warm["gamma"] == 0.98
