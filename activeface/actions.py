"""The paper's action set, shared by the simulator, the trainer and the edge process.

Indices are part of the Zenoh contract (``cmd.action``) and of every exported policy's output
order, so they never change.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Literal


class Action(IntEnum):
    """0 stay (run recognition), 1/2 move 0.1 m towards/away from the person, 3/4 arc moves.

    ``LEFT`` and ``RIGHT`` are from the drone's point of view while it faces the person: the
    drone moves to its own left or right along the circle around the person at the current
    radius, turning to keep the camera aimed at the person.
    """

    STAY = 0
    FORWARD = 1
    BACKWARD = 2
    LEFT = 3
    RIGHT = 4

    @property
    def label(self) -> str:
        """Lower-case name as carried in ``cmd.action_name``."""
        return self.name.lower()


#: How far a forward or backward move goes, in m: the simulator's pose grid is spaced by it
#: (``activeface.sim.settings.RADIUS_STEP_M``), so every policy was trained on it.
STEP_M = 0.1
#: The angle around the person of a left or right move, in degrees: the simulator's default arc
#: step (``WorldConfig.arc_step_deg``; a policy's card names the one it was trained with).
ARC_STEP_DEG = 5.0
#: Commands in one evaluation episode or edge mission, the final stay included: the budget of
#: the tables, the oracle and the recipes' training episodes (docs/results.md).
STEP_BUDGET = 400

Setup = Literal[1, 2]

#: Setup 1: the person centred in front, only moving along the line of sight. Setup 2: all five.
SETUP_ACTIONS: dict[int, tuple[Action, ...]] = {
    1: (Action.STAY, Action.FORWARD, Action.BACKWARD),
    2: tuple(Action),
}


def actions_for(setup: int) -> tuple[Action, ...]:
    """The actions of ``setup`` (1 or 2), in index order; a policy for it outputs this many."""
    try:
        return SETUP_ACTIONS[setup]
    except KeyError:
        raise ValueError(f"setup must be 1 or 2, got {setup}") from None
