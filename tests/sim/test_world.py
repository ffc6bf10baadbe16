"""Action geometry on the grid and the camera poses it gives in the world."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from activeface.actions import Action, actions_for
from activeface.sim.person_scene import Light
from activeface.sim.settings import WorldConfig
from activeface.sim.world import GridPose, Scene, World, apply_action

pytestmark = pytest.mark.slow

CONFIG = WorldConfig()


def test_forward_and_backward_move_one_tenth_of_a_metre_within_the_limits() -> None:
    pose = GridPose(50, 3)
    assert apply_action(pose, Action.FORWARD, CONFIG).distance_m == pytest.approx(4.9)
    assert apply_action(pose, Action.BACKWARD, CONFIG).distance_m == pytest.approx(5.1)
    assert apply_action(pose, Action.STAY, CONFIG) == pose
    nearest = GridPose(CONFIG.min_radius_steps, 0)
    farthest = GridPose(CONFIG.max_radius_steps, 0)
    assert apply_action(nearest, Action.FORWARD, CONFIG) == nearest
    assert apply_action(farthest, Action.BACKWARD, CONFIG) == farthest


def test_arc_moves_keep_the_radius_and_go_all_the_way_round() -> None:
    pose = GridPose(30, 0)
    for _ in range(CONFIG.arc_positions):
        pose = apply_action(pose, Action.LEFT, CONFIG)
        assert pose.radius_steps == 30
    assert pose == GridPose(30, 0)
    assert apply_action(GridPose(30, 0), Action.RIGHT, CONFIG).arc_steps == 1
    assert apply_action(GridPose(30, 0), Action.LEFT, CONFIG).arc_steps == 71


def test_setups_have_the_papers_action_sets() -> None:
    assert actions_for(1) == (Action.STAY, Action.FORWARD, Action.BACKWARD)
    assert len(actions_for(2)) == 5
    with pytest.raises(ValueError):
        actions_for(3)


def test_camera_stays_on_the_circle_aimed_at_the_eyes(people: list[Path]) -> None:
    with World(CONFIG) as world:
        world.set_scene(Scene(people[0], 40.0, Light()))
        eye = world.eye_m
        for grid in (GridPose(10, 0), GridPose(10, 9), GridPose(73, 40), GridPose(200, 71)):
            pose = world.pose(grid)
            dx, dy = eye[0] - pose.x_m, eye[1] - pose.y_m
            assert math.hypot(dx, dy) == pytest.approx(grid.distance_m, abs=1e-9)
            assert pose.z_m == pytest.approx(eye[2])
            assert math.degrees(math.atan2(dy, dx)) % 360 == pytest.approx(pose.heading_deg % 360)
        # Arc 0 is in front of the face: along the person's heading from the eyes.
        front = world.pose(GridPose(20, 0))
        assert math.degrees(math.atan2(front.y_m - eye[1], front.x_m - eye[0])) == pytest.approx(
            40.0
        )
        # Moving to the drone's own left turns it clockwise seen from above.
        left = world.pose(apply_action(GridPose(20, 0), Action.LEFT, CONFIG))
        assert left.arc_deg == pytest.approx(-5.0)


def test_the_policy_frame_shows_the_person_centered_and_changes_with_distance(
    people: list[Path],
) -> None:
    with World(CONFIG) as world:
        world.set_scene(Scene(people[0], 0.0, Light()))
        near = world.render_policy(GridPose(10, 0))
        far = world.render_policy(GridPose(100, 0))
        assert near.shape == (300, 400, 3)
        assert world.render_hires(GridPose(10, 0)).shape == (768, 1024, 3)
        # Near, the person fills the centre: it differs from the far view there.
        center = (slice(100, 200), slice(150, 250))
        assert abs(float(near[center].mean()) - float(far[center].mean())) > 5


def test_invalid_world_configs_are_refused() -> None:
    with pytest.raises(ValueError):
        WorldConfig(min_distance_m=2.0, max_distance_m=1.0)
    with pytest.raises(ValueError):
        WorldConfig(arc_step_deg=7.0)
    with pytest.raises(ValueError, match="observation_resize"):
        WorldConfig(observation_resize="bicubic")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        WorldConfig(room_side_m=20.0, max_distance_m=15.0)
