"""``activeface train --recipe setup1|setup2``: one command from seeds to a shipped policy.

Stages, each timed and each resuming where an interrupted run stopped:

1. **people**: ``humans build`` of the recipe's seed and count (the people root is reused when
   it is complete);
2. **cache**: the render cache of those people (``sim cache build`` with the reach rule; rows
   already built are kept), its recognitions taken from and added to the recipe's committed
   recognition table (``training/recognitions/<recipe>.npz``), so that a fresh clone renders only
   the frames; the finished cache's content sha256 is checked against the committed
   ``<recipe>.digest.json`` (written by the first complete build);
3. **train**: :func:`activeface.training.train.train` with the recipe's options (``--resume``
   from the latest checkpoint);
4. **export**: ONNX, int8 and the model card into ``models/``;
5. **evaluate**: the policy on the paper's table for the setup with the live simulator and the
   real full-frame recognizer, on people of another seed (never trained on); the export is then
   redone with that evaluation in its card (same weights, new card and metadata). The baselines
   do not depend on the policy and are left to ``activeface eval`` (docs/results.md).

``recipe.json`` in the run directory records each stage's wall time and what identifies its
output: the people's sha256, the cache's content sha256, the card's files.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from activeface.actions import STEP_BUDGET
from activeface.errors import ActivefaceError
from activeface.sim.reach import SIMULATED_REACH, ReachRule
from activeface.sim.settings import WorldConfig

if TYPE_CHECKING:
    from activeface.sim.render_cache import RenderCache
    from activeface.training.options import TrainOptions

STAGES = ("people", "cache", "train", "export", "evaluate")


class RecipeMismatch(ActivefaceError, ValueError):
    """A recipe run directory that holds another recipe's or other options' work."""


class CacheDigestMismatch(ActivefaceError, ValueError):
    """A recipe's cache whose content differs from the digest committed beside its table."""


@dataclass(frozen=True)
class Recipe:
    """Everything a shipped policy is made from (sizes in the units their names say)."""

    name: str
    setup: int
    scenes_per_person: int
    world: WorldConfig
    """The cache's world: camera sizes (observation, recognition), distance range, arc step."""
    train: dict[str, Any]
    """:class:`activeface.training.train.TrainOptions` fields besides setup, out and cache."""
    table: str
    people_seed: int = 1
    people_count: int = 40
    """People of ``people_seed``: the last ``train["holdout"]`` are held out of training."""
    reach: ReachRule | None = SIMULATED_REACH
    cache_seed: int = 1
    eval_humans_seed: int = 2
    eval_humans: int = 4
    eval_gallery: int = 6
    eval_max_steps: int = STEP_BUDGET
    cache_workers: int = 2


def _world(max_distance_m: float) -> WorldConfig:
    """The deployed cameras (1024x768 recognition, 400x300 policy frames seen at 160x120)."""
    return WorldConfig(
        observation_width_px=160,
        observation_height_px=120,
        hires_width_px=1024,
        hires_height_px=768,
        max_distance_m=max_distance_m,
    )


#: The levers, documented with their measured effect in docs/training.md.
_TRAIN_COMMON: dict[str, Any] = {
    "seed": 1,
    "envs": 8,
    "holdout": 4,
    "episode_steps": STEP_BUDGET,
    "stay_ends_episode": True,
    "gamma": 0.995,
    "learning_rate": 1e-4,
    "clip_range": 0.1,
    "ent_coef": 0.001,
    "warm_start_epochs": 6,
    "eval_every": 25_000,
}

RECIPES: dict[str, Recipe] = {
    "setup1": Recipe(
        name="setup1",
        setup=1,
        scenes_per_person=4,
        world=_world(20.0),
        train={**_TRAIN_COMMON, "steps": 100_000},
        table="table1",
    ),
    "setup2": Recipe(
        name="setup2",
        setup=2,
        scenes_per_person=2,
        world=_world(8.0),
        train={**_TRAIN_COMMON, "steps": 300_000, "warm_start_epoch_poses": 40_000},
        table="table2",
    ),
}


@dataclass(frozen=True)
class RecipePaths:
    """Where a recipe run keeps its outputs (all relative to the working directory)."""

    run: Path
    people_root: Path = Path("people")
    cache_root: Path = Path("cache")
    models: Path = Path("models")
    recognitions: Path = Path("training/recognitions")
    """The recipes' recognition tables and cache digests (committed in the repository)."""

    def people(self, recipe: Recipe) -> Path:
        return self.people_root / f"seed_{recipe.people_seed}"

    def cache(self, recipe: Recipe) -> Path:
        return self.cache_root / recipe.name

    def policy(self, recipe: Recipe) -> Path:
        return self.models / f"policy-{recipe.name}.onnx"

    def table(self, recipe: Recipe) -> Path:
        return self.recognitions / f"{recipe.name}.npz"

    def digest(self, recipe: Recipe) -> Path:
        return self.recognitions / f"{recipe.name}.digest.json"


def check_cache_digest(path: Path, content_sha256: str, poses: int) -> None:
    """Record the cache's content sha256 at ``path`` the first time, compare it afterwards
    (:class:`CacheDigestMismatch` when it differs)."""
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"content_sha256": content_sha256, "poses": poses}) + "\n")
        return
    expected = json.loads(path.read_text())["content_sha256"]
    if expected != content_sha256:
        raise CacheDigestMismatch(
            f"the cache's content sha256 {content_sha256[:12]}... is not the {expected[:12]}... "
            f"committed in {path}: the frames or recognitions changed (renderer, people or code)"
        )


def _people_complete(root: Path, count: int) -> bool:
    return (root / f"person_{count - 1:02d}" / "identity.json").is_file()


@dataclass
class _RecipeRun:
    """One run of a recipe: its record (``recipe.json``), updated as each stage ends."""

    recipe: Recipe
    paths: RecipePaths
    record: dict[str, Any]

    @property
    def record_path(self) -> Path:
        return self.paths.run / "recipe.json"

    def save(self) -> None:
        self.record_path.write_text(json.dumps(self.record, indent=1))

    def stage_done(self, name: str, started: float, **facts: Any) -> None:
        from activeface.reporting import progress_console

        wall_s = round(time.perf_counter() - started, 1)
        previous = self.record["stages"].get(name, {})
        self.record["stages"][name] = {
            **facts,
            "wall_s": wall_s,
            "wall_s_all_runs": round(previous.get("wall_s_all_runs", 0.0) + wall_s, 1),
        }
        self.save()
        progress_console().print(f"[bold]{self.recipe.name}: {name}[/] done in {wall_s:.0f} s")


def _open_run(recipe: Recipe, paths: RecipePaths) -> _RecipeRun:
    """The run directory's record, refused when it is another recipe's."""
    paths.run.mkdir(parents=True, exist_ok=True)
    record_path = paths.run / "recipe.json"
    record: dict[str, Any] = (
        json.loads(record_path.read_text()) if record_path.exists() else {"stages": {}}
    )
    if record.get("recipe", recipe.name) != recipe.name:
        raise RecipeMismatch(f"{paths.run} holds recipe {record['recipe']!r}, not {recipe.name!r}")
    record["recipe"] = recipe.name
    return _RecipeRun(recipe, paths, record)


def _people_stage(run: _RecipeRun) -> list[Path]:
    from activeface.people import people_dirs
    from activeface.sim.humans import build_people

    started = time.perf_counter()
    recipe, paths = run.recipe, run.paths
    people_root = paths.people(recipe)
    if not _people_complete(people_root, recipe.people_count):
        build_people(seed=recipe.people_seed, count=recipe.people_count, out_root=paths.people_root)
    people = [p.resolve() for p in people_dirs(people_root)][: recipe.people_count]
    run.stage_done("people", started, seed=recipe.people_seed, count=len(people))
    return people


def _cache_stage(run: _RecipeRun, people: list[Path]) -> RenderCache:
    from activeface.sim.render_cache import (
        RenderCache,
        build_with_progress,
        check_manifest,
        plan_cache,
    )

    started = time.perf_counter()
    recipe, paths = run.recipe, run.paths
    spec = plan_cache(
        recipe.world,
        people,
        setup=recipe.setup,
        scenes_per_person=recipe.scenes_per_person,
        seed=recipe.cache_seed,
        reach=recipe.reach,
    )
    cache_dir = paths.cache(recipe)
    check_manifest(cache_dir, spec)
    stats = build_with_progress(
        cache_dir, spec, recipe.cache_workers, f"{recipe.name}: cache", paths.table(recipe)
    )
    cache = RenderCache.load(cache_dir)
    poses = len(spec.scenes) * spec.poses_per_scene
    content_sha256 = cache.content_digest()
    check_cache_digest(paths.digest(recipe), content_sha256, poses)
    run.stage_done(
        "cache",
        started,
        scenes=len(spec.scenes),
        poses=poses,
        content_sha256=content_sha256,
        people_sha256=spec.people_sha256,
        rows_recognised=stats.rows_recognised,
        rows_from_table=stats.rows_from_table,
    )
    return cache


def _train_stage(run: _RecipeRun, steps: int | None) -> TrainOptions:
    from activeface.training.options import TrainOptions
    from activeface.training.train import train

    started = time.perf_counter()
    recipe, paths = run.recipe, run.paths
    options = TrainOptions(
        setup=recipe.setup,
        out=paths.run / "train",
        cache=paths.cache(recipe),
        recipe=recipe.name,
        resume=(paths.run / "train" / "checkpoints").is_dir(),
        **{**recipe.train, **({"steps": steps} if steps is not None else {})},
    )
    # A run directory trained with other options is not this recipe's: refuse to go on with it.
    wanted = options.model_dump(mode="json", exclude={"resume"})
    before = run.record.get("train_options")
    if before is not None and before != wanted:
        changed = sorted(k for k in wanted if before.get(k) != wanted[k])
        raise RecipeMismatch(
            f"{options.out} was trained with other options ({', '.join(changed)}): "
            "give the recipe another --out"
        )
    run.record["train_options"] = wanted
    run.save()
    summary_path = options.out / "summary.json"
    done = summary_path.exists() and json.loads(summary_path.read_text())["steps"] >= options.steps
    if not done:
        summary = train(options)
        run.stage_done("train", started, steps=summary["steps"], train_wall_s=summary["wall_s"])
    return options


def _export_stage(run: _RecipeRun, options: TrainOptions, cache: RenderCache) -> None:
    from activeface.training.export import export_policy

    started = time.perf_counter()
    card = export_policy(options.out, run.paths.policy(run.recipe), frames_from=cache)
    run.stage_done("export", started, files=card["files"], parity=card["parity"])


def _evaluate_stage(run: _RecipeRun, options: TrainOptions, cache: RenderCache) -> None:
    """The live table with the policy alone, then the export again with it in the card."""
    from activeface.training.export import export_policy
    from activeface.training.options import EvalOptions
    from activeface.training.table_report import write_json, write_markdown, write_plot
    from activeface.training.tables import evaluate_table

    started = time.perf_counter()
    recipe, paths = run.recipe, run.paths
    policy = paths.policy(recipe)
    report = evaluate_table(
        EvalOptions(
            table=recipe.table,
            policy=policy,
            humans_seed=recipe.eval_humans_seed,
            humans=recipe.eval_humans,
            gallery=recipe.eval_gallery,
            max_steps=recipe.eval_max_steps,
            # The baselines do not depend on the policy: `activeface eval` runs them (results.md).
            methods=("proposed",),
        )
    )
    table_json = paths.run / f"{recipe.table}.json"
    write_json(report, table_json)
    write_markdown(report, paths.run / f"{recipe.table}.md")
    write_plot(report, paths.run / f"{recipe.table}.png")
    live = {
        "table": recipe.table,
        "people": {"seed": recipe.eval_humans_seed, "count": recipe.eval_humans},
        "gallery": recipe.eval_gallery,
        "max_steps": recipe.eval_max_steps,
        **{
            method: {
                key: result[key]
                for key in ("mean_confidence", "success_rate", "cells")
                if key in result
            }
            for method, result in report.items()
            if method != "meta"
        },
    }
    card = export_policy(options.out, policy, frames_from=cache, evaluation_live=live)
    run.stage_done("evaluate", started, table=str(table_json.name), files=card["files"])


def run_recipe(
    recipe: Recipe, paths: RecipePaths, *, until: str = "evaluate", steps: int | None = None
) -> dict[str, Any]:
    """Run ``recipe``'s stages up to and including ``until`` (see the module docstring);
    returns what ``recipe.json`` holds. ``steps`` overrides the recipe's training steps (for a
    quick try; the card records the steps)."""
    if until not in STAGES:
        raise ValueError(f"no stage {until!r}: one of {', '.join(STAGES)}")
    run = _open_run(recipe, paths)
    people = _people_stage(run)
    if until == "people":
        return run.record
    cache = _cache_stage(run, people)
    if until == "cache":
        return run.record
    options = _train_stage(run, steps)
    if until == "train":
        return run.record
    _export_stage(run, options, cache)
    if until == "export":
        return run.record
    _evaluate_stage(run, options, cache)
    return run.record


def recipe_named(name: str, **overrides: Any) -> Recipe:
    """A recipe of :data:`RECIPES` by name, with fields replaced."""
    if name not in RECIPES:
        raise ValueError(f"no recipe {name!r}: one of {', '.join(RECIPES)}")
    return replace(RECIPES[name], **overrides)
