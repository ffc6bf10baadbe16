"""The paper's recognition decision (eq. 2-4), shared by the server, the env reward and evaluation.

A query embedding ``y`` is compared with every enrolled embedding ``y_k`` by Euclidean distance
``d = ||y - y_k||`` (eq. 2). The nearest identity is accepted when ``d < a`` (the cut-off
distance) with confidence ``c = 1 - d / a`` (eq. 4); otherwise the face is unknown and ``c = 0``.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

#: dlib's documented operating point for real photos (LFW): same person when d < 0.6.
DEFAULT_CUTOFF_DISTANCE = 0.6

#: The cut-off for simulated (rendered MakeHuman) people, used by the server, the env's reward
#: and the evaluation whenever they work on them. Rendered faces sit closer together in dlib's
#: embedding space than real ones; at 0.6 most impostor pairs would be accepted. Calibrated on
#: held-out build seeds, see docs/humans.md.
SIMULATED_CUTOFF_DISTANCE = 0.43

#: The detector for simulated people: dlib's HOG upsampled once (rendered faces at 2 m are ~40 px
#: at 640x480, below MMOD's ~80 px), with MMOD (also upsampled once) on images where HOG finds
#: nothing: HOG misses some faces under raking light that MMOD finds.
SIMULATED_DETECTOR: Final = "hog+mmod"
SIMULATED_UPSAMPLE: Final = 1


def confidence(distance: float, cutoff_distance: float) -> float:
    """Confidence of a match at Euclidean ``distance`` for cut-off ``cutoff_distance`` (eq. 4).

    Returns a value in ``[0, 1)``: ``1 - d/a`` when ``d < a``, else ``0``.
    """
    if distance < 0:
        raise ValueError(f"distance must be non-negative, got {distance}")
    return float(confidences(np.float64(distance), cutoff_distance))


def confidences(distances: NDArray[np.float64], cutoff_distance: float) -> NDArray[np.float64]:
    """:func:`confidence` of every distance at once (any shape): ``1 - d/a`` where ``d < a``,
    0 elsewhere, also where ``d`` is NaN (no face)."""
    if cutoff_distance <= 0:
        raise ValueError(f"cutoff_distance must be positive, got {cutoff_distance}")
    with np.errstate(invalid="ignore"):
        return np.where(distances < cutoff_distance, 1.0 - distances / cutoff_distance, 0.0)
