"""The oracle's moves for behaviour cloning: values and optimal actions on reward grids."""

from __future__ import annotations

import numpy as np
import pytest

from activeface.training.warm_start import optimal_actions

STAY, FORWARD, BACKWARD, LEFT, RIGHT = range(5)


def column(*rewards: float) -> np.ndarray:
    """A setup-1 grid: rows from the nearest radius step outwards, one arc column."""
    return np.array(rewards, dtype=np.float64)[:, None]


def test_setup1_moves_towards_the_best_pose_and_stays_there() -> None:
    mask, values = optimal_actions(column(0.0, 0.2, 0.6, 0.3, 0.0, 0.0), setup=1, gamma=0.9)
    assert values[:, 0] == pytest.approx([0.486, 0.54, 0.6, 0.54, 0.486, 0.4374])
    # Row 0 is the nearest pose: its forward move stays put, so only backward approaches.
    assert mask[:, 0].tolist() == [
        [False, False, True],
        [False, False, True],
        [True, False, False],
        [False, True, False],
        [False, True, False],
        [False, True, False],
    ]


def test_a_weak_view_close_by_beats_a_slightly_better_one_far_away() -> None:
    mask, values = optimal_actions(column(0.5, 0.0, 0.0, 0.0, 0.55), setup=1, gamma=0.9)
    assert mask[0, 0].tolist() == [True, False, False]
    assert values[0, 0] == pytest.approx(0.5)
    # With no discount the better view wins from everywhere.
    mask, _ = optimal_actions(column(0.5, 0.0, 0.0, 0.0, 0.55), setup=1, gamma=1.0)
    assert mask[0, 0].tolist() == [False, False, True]


def test_setup2_arcs_wrap_around_and_ties_keep_both_ways() -> None:
    rewards = np.zeros((2, 8))
    rewards[0, 0] = 0.8
    mask, values = optimal_actions(rewards, setup=2, gamma=0.9)
    assert mask[0, 7].tolist() == [False, False, False, False, True]  # right wraps to arc 0
    assert mask[0, 1].tolist() == [False, False, False, True, False]
    assert mask[0, 4].tolist() == [False, False, False, True, True]  # opposite: either way
    # One step out and one along the arc: forward or left, both reach the best in two moves.
    assert mask[1, 1].tolist() == [False, True, False, True, False]
    assert values[1, 1] == pytest.approx(0.8 * 0.81)


def test_a_scene_never_recognized_teaches_nothing() -> None:
    mask, values = optimal_actions(np.zeros((4, 6)), setup=2, gamma=0.99)
    assert mask.all() and not values.any()


def test_gamma_must_be_a_discount() -> None:
    with pytest.raises(ValueError, match="gamma"):
        optimal_actions(column(0.1, 0.2), setup=1, gamma=0.0)


def test_stay_poses_get_their_share_of_the_loss() -> None:
    from activeface.training.warm_start import stay_weights

    mask = np.zeros((100, 3), bool)
    mask[:, 1] = True  # forward everywhere...
    mask[:2] = [True, False, False]  # ...but at two poses, where only staying is optimal
    mask[2] = True  # a pose that teaches nothing (every action optimal) is not a stay pose
    weights = stay_weights(mask, stay_share=0.25)
    assert weights[:2].sum() / weights.sum() == pytest.approx(0.25)
    assert (weights[2:] == 1.0).all()
    assert (stay_weights(mask[2:], stay_share=0.25) == 1.0).all()  # no stay pose at all


def test_smoothing_averages_the_nearest_radius_steps() -> None:
    from activeface.training.warm_start import smooth_over_distance

    rewards = column(0.0, 0.3, 0.9, 0.3, 0.0, 0.6, 0.6, 0.6)
    smoothed = smooth_over_distance(rewards, 1)[:, 0]
    assert smoothed == pytest.approx([0.15, 0.4, 0.5, 0.4, 0.3, 0.4, 0.6, 0.6])
    # A lone spike loses to a broad plateau once smoothed: that is where the policy is sent.
    assert np.argmax(rewards[:, 0]) == 2 and np.argmax(smoothed) == 6
    assert smooth_over_distance(rewards, 0) is rewards
