"""The moves of ``activeface mavlink`` as setpoints in the autopilot's local NED frame.

Frame: x north, y east, z down, metres from the autopilot's local origin; yaw in radians,
clockwise from north seen from above (PX4's and ArduPilot's ``LOCAL_POSITION_NED`` and
``ATTITUDE``). The camera looks along the vehicle's heading, level, at the person, who stands
``range_m`` ahead; every move keeps the altitude.

- forward / backward: ``step_m`` along the heading (the range shrinks / grows by it);
- left / right: ``arc_step_deg`` along the circle of radius ``range_m`` around the person, to
  the vehicle's own left / right, the heading turned by the same angle so that the camera stays
  on the person. The vehicle's own left, facing the person, is clockwise seen from above (as in
  the simulator, :func:`activeface.sim.world.apply_action`), so a left move turns the heading
  clockwise (yaw grows) and a right move anticlockwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from activeface.actions import Action


@dataclass(frozen=True)
class NedPose:
    """A position (m, local NED) and a heading (rad, clockwise from north, in (-pi, pi])."""

    north_m: float
    east_m: float
    down_m: float
    yaw_rad: float

    @property
    def altitude_m(self) -> float:
        """Height above the local origin (m)."""
        return -self.down_m


def wrap_rad(angle_rad: float) -> float:
    """``angle_rad`` in (-pi, pi]."""
    wrapped = math.remainder(angle_rad, math.tau)
    return math.pi if wrapped == -math.pi else wrapped


def along_heading(pose: NedPose, distance_m: float) -> NedPose:
    """``pose`` moved ``distance_m`` along its heading (negative: backwards), heading kept."""
    return NedPose(
        pose.north_m + distance_m * math.cos(pose.yaw_rad),
        pose.east_m + distance_m * math.sin(pose.yaw_rad),
        pose.down_m,
        pose.yaw_rad,
    )


def around_person(pose: NedPose, range_m: float, angle_deg: float) -> NedPose:
    """``pose`` moved ``angle_deg`` along the circle of radius ``range_m`` around the person
    ``range_m`` ahead of it (positive: to the vehicle's own left, clockwise from above), its
    heading turned by ``angle_deg`` to keep facing the person."""
    person_north_m = pose.north_m + range_m * math.cos(pose.yaw_rad)
    person_east_m = pose.east_m + range_m * math.sin(pose.yaw_rad)
    # The vehicle's bearing seen from the person is its heading reversed.
    bearing_rad = pose.yaw_rad + math.pi + math.radians(angle_deg)
    return NedPose(
        person_north_m + range_m * math.cos(bearing_rad),
        person_east_m + range_m * math.sin(bearing_rad),
        pose.down_m,
        wrap_rad(bearing_rad - math.pi),
    )


def move(
    pose: NedPose, action: Action, range_m: float, step_m: float, arc_step_deg: float
) -> tuple[NedPose, float]:
    """The setpoint after ``action`` from ``pose`` and the range (m) to the person there."""
    if action is Action.FORWARD:
        return along_heading(pose, step_m), range_m - step_m
    if action is Action.BACKWARD:
        return along_heading(pose, -step_m), range_m + step_m
    if action is Action.LEFT:
        return around_person(pose, range_m, arc_step_deg), range_m
    if action is Action.RIGHT:
        return around_person(pose, range_m, -arc_step_deg), range_m
    return pose, range_m
