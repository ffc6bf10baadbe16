"""Options of training and evaluation: :class:`TrainOptions` (``activeface train``),
:class:`EvalOptions` (``activeface eval table1|table2``) and the other training commands'.

Plain models (library code builds them too, so they read no environment variables); the command
line is built from their fields. Nothing heavy is imported here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, cast

from pydantic import BaseModel, Field, model_validator

from activeface.actions import STEP_BUDGET
from activeface.client.settings import RuleCamera
from activeface.config import JsonOutput, cli
from activeface.server.settings import DetectorName
from activeface.sim.settings import PAPER_GRID
from activeface.training.rows import ALIASES, METHODS, RowName

Transport = Literal["local", "zenoh"]


class TrainOptions(BaseModel):
    """A PPO run on a render cache (:func:`activeface.training.train.train`)."""

    setup: Literal[1, 2] = Field(description="1: stay/forward/backward; 2: all five actions.")
    steps: int = Field(ge=1, description="Total environment steps.")
    out: Path = Field(description="Run directory, e.g. runs/s1.")
    cache: Path = Field(description="A `sim cache build` output.")
    seed: int = Field(default=0, description="PPO's and the envs' seed.")
    envs: int = Field(default=8, ge=1, description="Vectorised envs.")
    holdout: int = Field(
        default=3, ge=0, description="The cache's last N people, never trained on."
    )
    episode_steps: int = Field(default=1000, ge=1, description="Steps per training episode.")
    n_steps: int = Field(default=256, ge=1, description="PPO rollout length per env.")
    batch_size: int = Field(default=256, ge=1, description="PPO minibatch.")
    epochs: int = Field(default=4, ge=1, description="PPO epochs per rollout.")
    learning_rate: float = Field(default=3e-4, gt=0, description="Adam's learning rate.")
    gamma: float = Field(default=0.99, gt=0, le=1, description="Discount.")
    gae_lambda: float = Field(default=0.95, ge=0, le=1, description="GAE's lambda.")
    clip_range: float = Field(default=0.2, gt=0, description="PPO's clip range.")
    ent_coef: float = Field(default=0.01, ge=0, description="Entropy bonus.")
    stay_ends_episode: bool = Field(
        default=False,
        description="A stay ends the episode (its return is the one recognition committed to).",
    )
    warm_start_epochs: int = Field(
        default=0,
        ge=0,
        description="Epochs of behaviour cloning of the oracle's moves before PPO (0: PPO "
        "alone, the paper's).",
    )
    warm_start_epoch_poses: int | None = Field(
        default=None, ge=1, description="Poses per warm-start epoch, drawn anew (default: all)."
    )
    warm_start_smooth_steps: int = Field(
        default=0,
        ge=0,
        description="Warm-start targets from rewards averaged over +-N radius steps (0: as "
        "cached).",
    )
    warm_start_stay_share: float = Field(
        default=0.25,
        ge=0,
        le=1,
        description="The share of the warm-start loss given to the poses where staying is optimal.",
    )
    warm_start_augment: bool = Field(
        default=False,
        description="Vary the warm start's frames (brightness, contrast, mirroring).",
    )
    eval_every: int = Field(
        default=50_000,
        ge=0,
        description="Steps between held-out evaluations (0: only at the end; best.zip: the best).",
    )
    checkpoint_every: int = Field(default=100_000, ge=1, description="Steps between checkpoints.")
    torch_threads: int = Field(default=2, ge=1, description="PyTorch threads.")
    resume: bool = Field(default=False, description="Go on from the latest checkpoint.")
    eval_starts_m: list[float] = Field(
        default_factory=list,
        description="Start distances of the held-out evaluations (default: the paper's grid).",
    )
    recipe: str | None = Field(
        default=None,
        description="The recipe the run belongs to (set by `train --recipe`).",
        json_schema_extra=cli(internal=True),
    )


class TrainCommand(BaseModel):
    """``activeface train``'s own options; without ``--recipe`` the flags of
    :class:`TrainOptions` say what to train."""

    recipe: Literal["setup1", "setup2"] | None = Field(
        default=None,
        description="people -> cache -> train -> export -> evaluation of a shipped policy, from "
        "seeds (the other flags but --until, --out and --steps are then the recipe's).",
    )
    until: Literal["people", "cache", "train", "export", "evaluate"] = Field(
        default="evaluate", description="--recipe: the last stage to run."
    )


class ExportOptions(BaseModel):
    """``activeface export``."""

    run_dir: Path = Field(
        description="A `train --out` directory.",
        json_schema_extra=cli(positional=True, metavar="RUN"),
    )
    out: Path = Field(description="The ONNX file, e.g. models/policy-setup1.onnx.")


class PipelineBenchOptions(JsonOutput):
    """``activeface bench pipeline``."""

    policy: Path = Field(
        default=Path("models/policy-setup1.onnx"), description="The policy the edge runs."
    )
    humans: Path | None = Field(default=None, description="People root (default: one built).")
    distances_m: list[float] = Field(default=[2.0, 4.0], description="Start distances.")
    max_steps: int = Field(default=60, ge=1, description="Commands per episode.")


class RuleReachOptions(JsonOutput):
    """``activeface bench rule-reach`` (:mod:`activeface.training.bench_rule_reach`)."""

    humans_seed: int = Field(default=2, description="People of this seed (the tables').")
    humans: int = Field(default=4, ge=1, le=64, description="People.")
    seed: int = Field(default=0, description="Headings and lights, as eval's --seed.")
    distances_m: list[float] = Field(
        default=[1.0, 1.5, 2.0, 3.0, 4.0, 4.5, 5.0, 6.0, 7.0, 8.0],
        description="Distances from the face (0.5-20 m).",
    )
    angles_deg: list[float] = Field(default=[0.0], description="Angles around the person.")
    rule_detector: DetectorName = Field(
        default="hog", description="The detector on the policy frame (eval's --rule-detector)."
    )

    @model_validator(mode="after")
    def _on_the_grid(self) -> RuleReachOptions:
        if not all(0.5 <= d <= 20.0 for d in self.distances_m):
            raise ValueError("distances_m must be within 0.5-20 m")
        return self


class BenchCheckOptions(JsonOutput):
    """``activeface bench check`` (:mod:`activeface.training.bench_check`)."""

    accepted: Path = Field(
        default=Path("docs/benchmarks.accepted.json"),
        description="The accepted figures (JSON), compared with and, with --update, rewritten.",
    )
    tolerance: float = Field(
        default=0.25, gt=0, le=10, description="How much worse a figure may be (0.25: 25 %%)."
    )
    update: bool = Field(
        default=False, description="Record the measured figures as the accepted ones."
    )


@dataclass(frozen=True)
class Grid:
    setup: Literal[1, 2]
    distances_m: tuple[float, ...]
    angles_deg: tuple[float, ...]


GRIDS: dict[str, Grid] = {"table1": Grid(1, *PAPER_GRID[1]), "table2": Grid(2, *PAPER_GRID[2])}
QUICK_GRIDS: dict[str, Grid] = {
    "table1": Grid(1, (1, 4, 7, 15), (0,)),
    "table2": Grid(2, (3, 7), (0, 120, 240)),
}


class EvalOptions(BaseModel):
    """One of the paper's tables (:func:`activeface.training.tables.evaluate_table`)."""

    table: Literal["table1", "table2"] = Field(
        description="Which table (the subcommand).", json_schema_extra=cli(internal=True)
    )
    policy: Path | None = Field(
        default=None, description="The proposed agent (omitted: the other rows only)."
    )
    humans_seed: int = Field(
        default=2, description="People seed (never one the policies trained on)."
    )
    humans: int = Field(default=4, ge=1, description="People evaluated (--quick: 2).")
    gallery: int = Field(default=6, ge=1, description="Identities enrolled (at least humans).")
    episodes_per_cell: int = Field(
        default=1,
        ge=1,
        description="Episodes per person and cell (seeded headings and lights): more narrow "
        "the intervals (docs/results.md).",
        json_schema_extra=cli(aliases=["--episodes"]),
    )
    max_steps: int = Field(default=STEP_BUDGET, ge=1, description="Step budget of an episode.")
    stop_confidence: float | None = Field(
        default=None,
        gt=0,
        le=1,
        description="End an episode at a correct recognition this confident.",
    )
    transport: Transport = Field(
        default="local", description="local: envs in worker processes; zenoh: the deployed path."
    )
    workers: int = Field(
        default_factory=lambda: min(2, os.cpu_count() or 1),
        ge=1,
        description="Processes (local transport).",
    )
    quick: bool = Field(
        default=False,
        description="2 people and fewer starts: table1 1/4/7/15 m, table2 3/7 m x 0/120/240 deg.",
    )
    people_dir: Path | None = Field(
        default=None, description="An existing `humans build` root instead of --humans-seed."
    )
    seed: int = Field(default=0, description="Headings and lights.")
    methods: tuple[RowName, ...] = Field(
        default=METHODS,
        description="Rows (rule_based: rule_search; oracle: from a render cache of the scenes).",
        json_schema_extra=cli(metavar="ROW"),
    )
    rule_camera: RuleCamera = Field(
        default="recognition",
        description="Where the rule agents look for faces: the recognition camera (the "
        "recognizer's own detector, as far as it sees) or the 400x300 policy frame.",
    )
    rule_detector: DetectorName = Field(
        default="hog",
        description="The rule agents' face detector on the policy frame (--rule-camera "
        "policy), upsampled once.",
    )
    oracle_cache: Path | None = Field(
        default=None,
        description="The oracle row's render caches (default: the user cache dir's oracle/).",
    )
    distances_m: tuple[float, ...] | None = Field(
        default=None, description="Start distances instead of the table's."
    )
    angles_deg: tuple[float, ...] | None = Field(
        default=None, description="table2: start angles instead of the table's."
    )
    log_dir: Path | None = Field(
        default=None, description="zenoh transport: keep the child processes' logs here."
    )

    @model_validator(mode="before")
    @classmethod
    def _quick_people(cls, data: object) -> object:
        """--quick evaluates 2 people unless --humans says otherwise."""
        if isinstance(data, dict) and data.get("humans") is None:
            data = {k: v for k, v in data.items() if k != "humans"}
            if data.get("quick"):
                data["humans"] = 2
        return data

    @model_validator(mode="after")
    def _resolved(self) -> EvalOptions:
        rows = dict.fromkeys(cast(RowName, ALIASES.get(m, m)) for m in self.methods)
        self.methods = tuple(rows)
        self.gallery = max(self.gallery, self.humans)
        return self

    @property
    def grid(self) -> Grid:
        table = (QUICK_GRIDS if self.quick else GRIDS)[self.table]
        return Grid(
            table.setup,
            self.distances_m or table.distances_m,
            self.angles_deg
            if self.angles_deg is not None and table.setup == 2
            else table.angles_deg,
        )


class EvalCommand(EvalOptions):
    """``activeface eval table1|table2``: the evaluation and where its reports go."""

    json_path: Path | None = Field(
        default=None,
        description="Every cell and episode (partial results in it while the run goes on).",
        json_schema_extra=cli(aliases=["--json"]),
    )
    md_path: Path | None = Field(
        default=None, description="Markdown table.", json_schema_extra=cli(aliases=["--md"])
    )
    plot_path: Path | None = Field(
        default=None, description="PNG plot.", json_schema_extra=cli(aliases=["--plot"])
    )
