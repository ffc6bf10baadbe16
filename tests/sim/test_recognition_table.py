"""The reach rule and the recognition table: a cache rebuilt from its table without the
recognizer, tables of other inputs refused in one line, the rule's geometry."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from activeface.cli import main
from activeface.sim.bench_cache import (
    check_skipped,
    missed_in_scene,
    skipped_jobs,
    time_scene_build,
)
from activeface.sim.reach import SIMULATED_REACH, ReachRule, off_axis_deg
from activeface.sim.recognition_table import (
    RecognitionTable,
    TableMismatch,
    identity_differences,
)
from activeface.sim.render_cache import (
    TABLE,
    BuildStats,
    RenderCache,
    build,
    plan_cache,
    table_identity,
    within_reach,
)
from activeface.sim.settings import WorldConfig
from activeface.sim.world import GridPose, eye_position_m


def test_off_axis_is_the_angle_between_the_faces_front_and_the_camera() -> None:
    eye = (1.0, 2.0, 1.6)
    assert off_axis_deg((3.0, 2.0, 1.6), eye, 0.0) == pytest.approx(0.0)
    assert off_axis_deg((1.0, 4.0, 1.6), eye, 0.0) == pytest.approx(90.0)
    assert off_axis_deg((-1.0, 2.0, 1.6), eye, 0.0) == pytest.approx(180.0)
    assert off_axis_deg((1.0, 4.0, 1.6), eye, 90.0) == pytest.approx(0.0)
    assert off_axis_deg((2.0, 3.0, 1.6), eye, -45.0) == pytest.approx(90.0)
    assert off_axis_deg((2.0, 2.0, 2.6), eye, 0.0) == pytest.approx(45.0)  # from above


def test_the_rule_reaches_only_near_the_front_and_where_the_face_is_large_enough() -> None:
    rule = ReachRule(max_off_axis_deg=80.0, min_face_height_px=24.0)
    assert rule.reaches(80.0, 24.0)
    assert not rule.reaches(80.5, 100.0)
    assert not rule.reaches(0.0, 23.9)
    with pytest.raises(ValueError):
        ReachRule(max_off_axis_deg=0.0, min_face_height_px=1.0)
    with pytest.raises(ValueError):
        ReachRule(max_off_axis_deg=90.0, min_face_height_px=-1.0)


def test_identity_differences_name_the_paths_that_changed() -> None:
    have = {"world": {"fov_deg": 60.0, "hires_width_px": 1024}, "people_sha256": ["a", "b"]}
    want = {"world": {"fov_deg": 60.0, "hires_width_px": 640}, "people_sha256": ["a", "c"]}
    assert identity_differences(have, want) == ["people_sha256[1]", "world.hires_width_px"]
    assert identity_differences(have, have) == []
    assert identity_differences({"a": [1]}, {"a": [1, 2]}) == ["a"]


@pytest.fixture(scope="module")
def world() -> WorldConfig:
    """Setup 2 at small frames over 0.5-4 m in 60-degree arcs: the face shrinks below the rule's
    bound (24 px) beyond ~3.2 m and three arcs of six face away, so the rule skips both ways."""
    return WorldConfig(
        policy_width_px=80, policy_height_px=60, hires_width_px=480, hires_height_px=360,
        observation_width_px=40, observation_height_px=30,
        min_distance_m=0.5, max_distance_m=4.0, arc_step_deg=60.0,
    )  # fmt: skip


@pytest.fixture(scope="module")
def built(
    people: list[Path], world: WorldConfig, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, list[Path]]:
    """A cache of two people (copied, so a test may alter them) with the reach rule; returns
    (its directory, the people)."""
    people_root = tmp_path_factory.mktemp("table_people")
    copies = [Path(shutil.copytree(p, people_root / p.name)) for p in people[:2]]
    spec = plan_cache(world, copies, setup=2, seed=5, reach=SIMULATED_REACH)
    root = tmp_path_factory.mktemp("table_cache")
    stats = BuildStats()
    assert sum(build(root, spec, workers=2, stats=stats)) == 2 * spec.poses_per_scene
    assert stats.rows_recognised == 2 * len(spec.radius_steps) and stats.rows_from_table == 0
    return root, copies


@pytest.mark.slow
def test_the_table_holds_every_row_and_the_skips_are_both_kinds(
    built: tuple[Path, list[Path]],
) -> None:
    root, _ = built
    cache = RenderCache.load(root)
    table = RecognitionTable.load(root / TABLE)
    assert table.done.all()
    table.check(table_identity(cache.spec), root / TABLE)
    skipped = cache.skipped(0)
    assert skipped[:, 3].all()  # 180 degrees: behind the head, at every distance
    assert skipped[-1].all()  # 4 m: the face is ~20 px
    assert not skipped[0, 0]
    for scene in range(len(cache.scenes)):
        np.testing.assert_array_equal(table.skipped[scene], cache.skipped(scene))
        # Skipped poses are recorded as "no face".
        assert np.isnan(cache.distances(scene)[cache.skipped(scene)]).all()


@pytest.mark.slow
def test_a_cache_rebuilds_from_its_table_without_the_recognizer(
    built: tuple[Path, list[Path]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    root, _ = built
    original = RenderCache.load(root)
    table_path = tmp_path / "committed.npz"
    shutil.copy(root / TABLE, table_path)
    before = table_path.read_bytes()
    # A fresh cache directory: the recognizer, once made in any process, would convert its
    # models into CACHE/models; that folder must never appear.
    fresh_cache = tmp_path / "user-cache"
    monkeypatch.setenv("ACTIVEFACE_CACHE_DIR", str(fresh_cache))
    rebuilt_root = tmp_path / "rebuilt"
    stats = BuildStats()
    list(build(rebuilt_root, original.spec, workers=2, table_path=table_path, stats=stats))
    assert stats.rows_recognised == 0
    assert stats.rows_from_table == len(original.scenes) * len(original.spec.radius_steps)
    assert not (fresh_cache / "models").exists()
    assert RenderCache.load(rebuilt_root).content_digest() == original.content_digest()
    assert table_path.read_bytes() == before  # nothing new to add: not rewritten


@pytest.mark.slow
def test_a_table_serves_a_cache_of_another_observation_size(
    built: tuple[Path, list[Path]], tmp_path: Path
) -> None:
    root, _ = built
    spec = RenderCache.load(root).spec
    other = dataclasses.replace(
        spec,
        config=dataclasses.replace(spec.config, observation_width_px=20, observation_height_px=15),
    )
    stats = BuildStats()
    list(build(tmp_path / "small", other, workers=1, table_path=root / TABLE, stats=stats))
    assert stats.rows_recognised == 0
    frame = RenderCache.load(tmp_path / "small").observation(0, GridPose(5, 0))
    assert frame.shape == (15, 20, 3)


def _cache_build(humans: Path, out: Path, table: Path, *extra: str) -> list[str]:
    return [
        "sim", "cache", "build", "--humans", str(humans), "--out", str(out),
        "--recognitions", str(table), "--people", "2", "--seed", "5",
        "--policy-size", "80x60", "--hires-size", "480x360", "--obs-size", "40x30",
        "--min-distance-m", "0.5", "--max-distance-m", "4.0", "--arc-step-deg", "60", *extra,
    ]  # fmt: skip


@pytest.mark.slow
def test_a_table_of_other_inputs_is_refused_in_one_line_and_nothing_is_written(
    built: tuple[Path, list[Path]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, people = built
    table_path = tmp_path / "table.npz"
    shutil.copy(root / TABLE, table_path)
    before = table_path.read_bytes()
    humans = people[0].parent

    def refused(out: Path, *extra: str) -> str:
        assert main(_cache_build(humans, out, table_path, *extra)) == 2
        error = capsys.readouterr().err.strip()
        assert "\n" not in error and "Traceback" not in error
        assert table_path.read_bytes() == before
        assert not out.exists()
        return error

    # Another spec: a bigger recognition camera.
    error = refused(tmp_path / "a", "--hires-size", "640x480")
    assert "world.hires_height_px" in error and "world.hires_width_px" in error
    # Another reach: every pose recognised.
    assert "reach" in refused(tmp_path / "b", "--no-reach")
    # Another recognizer: the table names other model digests.
    table = RecognitionTable.load(table_path)
    table.identity["recognizer"]["models"]["resnet"] = "0" * 64
    other_recognizer = tmp_path / "other-recognizer.npz"
    table.save(other_recognizer)
    assert main(_cache_build(humans, tmp_path / "c", other_recognizer)) == 2
    assert "recognizer.models.resnet" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
    # A person changed since the table was made.
    card = people[1] / "identity.json"
    original_card = card.read_text()
    try:
        card.write_text(json.dumps({**json.loads(original_card), "note": "edited"}))
        assert "people_sha256[1]" in refused(tmp_path / "d")
    finally:
        card.write_text(original_card)
    # Not a table at all.
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a table")
    assert main(_cache_build(humans, tmp_path / "e", garbage)) == 2
    assert "not a recognition table" in capsys.readouterr().err
    with pytest.raises(TableMismatch):
        RecognitionTable.load(garbage)


@pytest.mark.slow
def test_the_benchmarks_skip_checks_sample_skipped_poses_and_compare_whole_scenes(
    people: list[Path], world: WorldConfig
) -> None:
    jobs = skipped_jobs(people[:2], world, SIMULATED_REACH, 12, seed=1)
    assert len(jobs) == 12 and {grid.arc_steps for _, _, grid in jobs} == set(range(6))
    for person, scene, grid in jobs:
        eye_m = eye_position_m(json.loads((people[person] / "identity.json").read_text()), scene)
        assert not within_reach(SIMULATED_REACH, world, scene, eye_m, grid)
    checks = list(check_skipped(people[:2], world, SIMULATED_REACH, 12, seed=1, workers=2))
    assert len(checks) == 12 and not any(check.recognised for check in checks)

    _, skipping, skipping_stats = time_scene_build(people[:2], world, 2, 2, SIMULATED_REACH)
    _, full, full_stats = time_scene_build(people[:2], world, 2, 2, None)
    assert 0 < skipping_stats.recognition_s < full_stats.recognition_s
    assert skipping_stats.frames_s > 0 and full_stats.frames_s > 0
    assert skipping.skipped(0).any() and not full.skipped(0).any()
    assert missed_in_scene(skipping, full) == 0
    # Not trivially 0: the full build recognises the person somewhere, and a rule that skipped
    # everything would be counted as missing it.
    assert (full.distances(0) < 0.43).any()
    everything = RenderCache(
        dataclasses.replace(full.spec, reach=SIMULATED_REACH),
        *(list(column) for column in (full._observations, full._nearest, full._distance,
                                      full._faces)),
        [np.ones_like(full.skipped(0))],
    )  # fmt: skip
    assert missed_in_scene(everything, full) == int((full.distances(0) < 0.43).sum())
