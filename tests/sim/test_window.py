"""Face-window recognition: the window is the full frame's centred crop, and it recognises
(statistically) as the full frame does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from activeface.sim.bench_cache import check_poses, parity_summary
from activeface.sim.person_scene import Light
from activeface.sim.settings import WorldConfig
from activeface.sim.world import (
    WINDOW_MARGIN,
    WINDOW_MIN_PX,
    GridPose,
    Scene,
    World,
    centered_crop,
    face_height_px,
    recognition_window_px,
)

pytestmark = pytest.mark.slow

CONFIG = WorldConfig()


def test_the_window_is_sized_from_the_distance_within_the_frame() -> None:
    for distance_m in (0.7, 1.0, 2.0, 3.3):
        width_px, height_px = recognition_window_px(CONFIG, distance_m)
        assert width_px == height_px
        assert WINDOW_MARGIN * face_height_px(CONFIG, distance_m) <= width_px
        assert width_px <= WINDOW_MARGIN * face_height_px(CONFIG, distance_m) + 2
    assert recognition_window_px(CONFIG, 20.0) == (WINDOW_MIN_PX, WINDOW_MIN_PX)
    # Nearer than the frame allows: clipped to the frame, side by side.
    small = WorldConfig(hires_width_px=480, hires_height_px=360)
    assert recognition_window_px(small, 0.25) == (480, 360)
    # Each side keeps the frame's parity, so the crop is centred exactly.
    odd = WorldConfig(hires_width_px=641, hires_height_px=481)
    for distance_m in (0.5, 1.3, 2.7, 8.0):
        width_px, height_px = recognition_window_px(odd, distance_m)
        assert width_px % 2 == 1 and height_px % 2 == 1
        assert width_px <= 641 and height_px <= 481


@pytest.mark.parametrize(
    "grid", [GridPose(6, 0), GridPose(13, 3), GridPose(31, 70), GridPose(80, 36)]
)
def test_window_pixels_equal_the_full_renders_centered_crop(
    people: list[Path], grid: GridPose
) -> None:
    with World(CONFIG) as world:
        world.set_scene(Scene(people[1], 75.0, Light(azimuth_deg=-20.0, elevation_deg=50.0)))
        full = world.render_hires(grid)
        window = world.render_hires_window(grid)
    assert window.shape[:2][::-1] == recognition_window_px(CONFIG, grid.distance_m)
    crop = centered_crop(full, window.shape[1], window.shape[0])
    assert np.all(window == crop, axis=2).mean() >= 0.995
    # Not trivially equal: the window shows the person, not an empty wall.
    assert window.std() > 10


def test_window_and_full_frame_recognize_alike_on_a_sample_of_poses(people: list[Path]) -> None:
    """A small sample of `activeface bench cache`'s parity check (docs/benchmarks.md has
    the 400-pose run): poses within 60 degrees of the face, 0.5-8 m."""
    checks = list(check_poses(people, CONFIG, poses=16, seed=3, workers=2, max_arc_deg=60.0))
    summary = parity_summary(checks)
    assert summary["poses"] == 16
    assert summary["pixel_equal_fraction_min"] >= 0.995
    assert summary["recognized_full"] > 0  # the sample holds recognitions to compare
    assert summary["agreement"] >= 0.8
    assert summary["median_abs_reward_diff_recognized"] <= 0.08


def test_the_rule_agents_see_in_the_window_what_the_full_frame_shows(people: list[Path]) -> None:
    """``faces_at`` (the rule agents' recognition camera): the face the detector finds in the
    whole 1024x768 frame, at the same place (as fractions of the frame), from the window; and
    nobody where nobody is recognisable."""
    from activeface.sim.reward import faces_at, simulated_recognizer

    recognizer = simulated_recognizer()
    with World(CONFIG) as world:
        world.set_scene(Scene(people[0], 0.0, Light()))
        near = GridPose(15, 0)  # 1.5 m in front
        found = faces_at(world, recognizer, near)
        full = recognizer.run(world.render_hires(near), embed=False).faces
        far = faces_at(world, recognizer, GridPose(80, 0))  # 8 m
        behind = faces_at(world, recognizer, GridPose(15, 36))  # 1.5 m, behind the head
    assert len(found) == len(full) == 1
    d = full[0].detection
    expected = (d.x1 / 1024, d.y1 / 768, d.x2 / 1024, d.y2 / 768)
    assert np.allclose(found[0], expected, atol=4 / 768), (found, expected)
    assert abs((found[0][0] + found[0][2]) / 2 - 0.5) < 0.05  # the camera aims at the eyes
    assert far == [] and behind == []
