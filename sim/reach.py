"""Where the recognizer can find a face: a geometric rule that lets a cache build skip the rest.

Most poses of a setup-2 grid can never yield a recognition: the simulated people's faces are
found only from the front half of the head and recognised only within about +-45 degrees of the
front and to ~4.5-4.8 m. A :class:`ReachRule` decides per pose, from what the scene already
knows and before anything is rendered, whether the recognizer could find a face there: the
camera's angle off the face's forward direction (:func:`off_axis_deg`) and its distance from the
eyes. Outside the rule's reach a cache records "no face" without rendering the recognition
window or running the recognizer.

The rule must be conservative. Its bounds were chosen from full computations of whole grids
(docs/training.md: the farthest angle and distance at which any face was found, plus a margin),
and ``activeface bench cache`` checks it again on every run: it recognises a sample of skipped
poses with the full computation and reports ``skip_missed``, the skipped poses it recognised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ReachRule:
    """The reach of the recognizer on the simulated people; stored in a cache's manifest, so
    caches built with other bounds are other caches.

    Distance enters as the face's height in recognition-camera pixels
    (:func:`activeface.sim.world.face_height_px`: what the detector sees of it), so one rule
    holds for every camera size and field of view."""

    max_off_axis_deg: float
    """Poses further than this (degrees) off the face's forward direction are skipped (90: the
    camera is level with the ears)."""
    min_face_height_px: float
    """Poses where the face is shorter than this (recognition-camera pixels) are skipped."""

    def __post_init__(self) -> None:
        if not 0 < self.max_off_axis_deg <= 180:
            raise ValueError("max_off_axis_deg must be in (0, 180]")
        if self.min_face_height_px < 0:
            raise ValueError("min_face_height_px must not be negative")

    def reaches(self, off_axis_deg: float, face_height_px: float) -> bool:
        """Whether the recognizer could find a face seen from ``off_axis_deg`` off its forward
        direction at a height of ``face_height_px``."""
        return off_axis_deg <= self.max_off_axis_deg and face_height_px >= self.min_face_height_px


def off_axis_deg(
    camera_m: tuple[float, float, float],
    eye_m: tuple[float, float, float],
    face_heading_deg: float,
) -> float:
    """Angle in degrees, in [0, 180], between the face's forward direction (level, at world
    heading ``face_heading_deg`` from +x) and the direction from the eyes to the camera."""
    dx, dy, dz = (c - e for c, e in zip(camera_m, eye_m, strict=True))
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    if norm == 0:
        return 0.0
    heading = math.radians(face_heading_deg)
    cosine = (dx * math.cos(heading) + dy * math.sin(heading)) / norm
    return math.degrees(math.acos(max(-1.0, min(1.0, cosine))))


SIMULATED_REACH = ReachRule(max_off_axis_deg=100.0, min_face_height_px=26.0)
"""The reach rule of the simulated people and recognizer (:mod:`activeface.sim.reward`'s
pipeline at the simulator's cut-off). On full computations of whole setup-2 grids (0.5-8 m x 72
arcs, docs/training.md) the recognizer recognised anyone (nearest identity within the cut-off)
only to 65 degrees off the front and 4.5 m (a face of ~37 px at 1024x768); it found unrecognised
faces to 135 degrees, but past 100 degrees only ten, none nearer the gallery than 0.52. So the
rule keeps 100 degrees (35 past the farthest recognition; the nearest identities of faces found
at 80-95 degrees came within 0.44-0.48 of the gallery) and faces down to 26 px (6.4 m at
1024x768, a face 30 % smaller than the smallest recognised)."""
