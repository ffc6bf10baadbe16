"""``activeface train --recipe``: people -> cache -> train -> export, resumable, from seeds."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import pytest

from activeface.process import python_argv
from activeface.sim.settings import WorldConfig
from activeface.training.recipes import (
    RECIPES,
    CacheDigestMismatch,
    RecipeMismatch,
    RecipePaths,
    recipe_named,
    run_recipe,
)

pytestmark = pytest.mark.integration


def test_a_recipe_runs_every_stage_then_resumes_without_redoing_them(
    people: list[Path], small_world: WorldConfig, tmp_path: Path
) -> None:
    identity = json.loads((people[0] / "identity.json").read_text())
    recipe = recipe_named(
        "setup1",
        world=small_world,
        people_seed=identity["seed"],
        people_count=len(people),
        scenes_per_person=1,
        train={
            **RECIPES["setup1"].train,
            "steps": 128, "envs": 2, "holdout": 1, "episode_steps": 20, "n_steps": 64,
            "batch_size": 64, "epochs": 1, "warm_start_epochs": 1, "eval_every": 0,
            "eval_starts_m": [1.0],
        },
    )  # fmt: skip
    # The fixture's people root holds seed_<seed>/person_XX: the people stage reuses it.
    paths = RecipePaths(
        run=tmp_path / "run",
        people_root=people[0].parent.parent,
        cache_root=tmp_path / "cache",
        models=tmp_path / "models",
        recognitions=tmp_path / "recognitions",
    )
    started = time.perf_counter()
    record = run_recipe(recipe, paths, until="export")
    elapsed_s = time.perf_counter() - started
    stages = record["stages"]
    assert list(stages) == ["people", "cache", "train", "export"]
    # Each stage's own time (rounded to 0.1 s), together within the call's: not made up, not in ms.
    assert stages["cache"]["wall_s"] > 0 and stages["train"]["wall_s"] > 0
    assert sum(stage["wall_s"] for stage in stages.values()) <= elapsed_s + 0.2
    assert stages["people"]["count"] == 3 and stages["cache"]["scenes"] == 3
    card = json.loads((tmp_path / "models" / "policy-setup1.json").read_text())
    assert card["training"]["recipe"] == "setup1"
    assert card["training"]["cache"]["content_sha256"] == stages["cache"]["content_sha256"]
    assert set(card["files"]) == {"policy-setup1.onnx", "policy-setup1.int8.onnx"}

    # Again: nothing is rebuilt or retrained, the same cache content is found.
    again = run_recipe(recipe, paths, until="export")["stages"]
    assert again["cache"]["content_sha256"] == stages["cache"]["content_sha256"]
    assert again["train"] == stages["train"]  # not retrained: the record is the first run's
    saved = json.loads((paths.run / "recipe.json").read_text())
    assert saved["stages"]["export"]["files"] == card["files"]

    # A fresh clone: the cache is gone, the committed recognition table and digest are there.
    # The cache comes back from the table alone, to the same content.
    assert paths.table(recipe).is_file() and paths.digest(recipe).is_file()
    shutil.rmtree(paths.cache_root)
    rebuilt = run_recipe(recipe, paths, until="cache")["stages"]["cache"]
    assert rebuilt["rows_recognised"] == 0
    assert rebuilt["rows_from_table"] == stages["cache"]["rows_recognised"] > 0
    assert rebuilt["content_sha256"] == stages["cache"]["content_sha256"]
    # A digest that does not match what is built is an error, not a silent new cache.
    committed = paths.digest(recipe).read_text()
    paths.digest(recipe).write_text(json.dumps({"content_sha256": "0" * 64, "poses": 1}))
    with pytest.raises(CacheDigestMismatch, match="committed"):
        run_recipe(recipe, paths, until="cache")
    paths.digest(recipe).write_text(committed)

    # Other training options, or another recipe, in the same run directory: refused, not mixed.
    changed = replace(recipe, train={**recipe.train, "gamma": 0.9})
    with pytest.raises(RecipeMismatch, match="gamma"):
        run_recipe(changed, paths, until="export")
    with pytest.raises(RecipeMismatch, match="setup1"):
        run_recipe(replace(recipe, name="setup2"), paths, until="people")


def test_the_shipped_recipes_train_on_the_deployed_cameras() -> None:
    for name, recipe in RECIPES.items():
        assert name == f"setup{recipe.setup}"
        assert recipe.world.observation_size == (160, 120)
        assert (recipe.world.hires_width_px, recipe.world.hires_height_px) == (1024, 768)
        assert recipe.train["stay_ends_episode"] and recipe.train["holdout"] >= 2
        assert recipe.eval_humans_seed != recipe.people_seed
    with pytest.raises(ValueError, match="no recipe"):
        recipe_named("setup3")
    with pytest.raises(ValueError, match="no stage"):
        run_recipe(RECIPES["setup1"], RecipePaths(run=Path("unused")), until="deploy")


def test_train_without_a_recipe_names_the_missing_flags() -> None:
    result = subprocess.run(
        python_argv("-m", "activeface", "train", "--setup", "1"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "--steps, --out, --cache" in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1
