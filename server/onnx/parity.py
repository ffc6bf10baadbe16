"""MMOD detections of the ONNX conversion against dlib-bin's own, on frames of many sizes.

The frames: the shipped photos (Grace Hopper, Eileen Collins) pasted at random scales on plain
backgrounds of 320x240 to 1024x768, one or two people a frame, faces from ~80 to ~300 px.
Agreement: the same number of faces in every frame, each box with IoU >= 0.9 against dlib's and
a score within 1e-3; on every third frame also dlib's own pyramid reproduced bit for bit in
numpy (``pyramid="numpy"``). The tests check a few frames; ``activeface bench recognizer
--parity-frames 21`` checks the full sample (docs/benchmarks.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from activeface.samples import load_photo, to_array
from activeface.server.onnx.runtime import MmodDetector
from activeface.server.recognizer import DlibBackend, OnnxBackend

PEOPLE = ("grace_hopper", "eileen_collins")
SIZES = [(320, 240), (400, 300), (480, 360), (512, 384), (640, 480), (800, 600), (1024, 768)]
IOU_MIN = 0.9
SCORE_TOLERANCE = 1e-3

Box = tuple[int, int, int, int, float]
"""x1, y1, x2, y2 (inclusive corners, as dlib's rectangles), score."""


def parity_frames(count: int, seed: int = 5) -> list[NDArray[np.uint8]]:
    """``count`` frames, their sizes in turn from :data:`SIZES` (module docstring)."""
    frames = []
    rng = np.random.default_rng(seed)
    for index in range(count):
        width, height = SIZES[index % len(SIZES)]
        canvas = Image.new("RGB", (width, height), tuple(int(v) for v in rng.integers(30, 220, 3)))
        people = PEOPLE[: 1 + index % 2] if width >= 480 else PEOPLE[index % 2 : index % 2 + 1]
        for slot, person in enumerate(people):
            photo = load_photo(person)
            scale = float(rng.uniform(0.45, 0.95)) * height / photo.height
            resized = photo.resize((int(photo.width * scale), int(photo.height * scale)))
            x = slot * width // 2 + int(
                rng.integers(0, max(1, width // len(people) - resized.width))
            )
            y = int(rng.integers(0, max(1, height - resized.height)))
            canvas.paste(resized, (x, y))
        frames.append(to_array(canvas))
    return frames


def iou(a: tuple[int, ...] | tuple[float, ...], b: tuple[int, ...] | tuple[float, ...]) -> float:
    """Intersection over union of two (x1, y1, x2, y2) boxes."""
    inter_w = min(a[2], b[2]) - max(a[0], b[0])
    inter_h = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(0, inter_w) * max(0, inter_h)
    area = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / area)


def mmod_parity(
    dlib_mmod: DlibBackend,
    onnx_mmod: OnnxBackend,
    exact: MmodDetector,
    frames: list[NDArray[np.uint8]],
) -> dict[str, Any]:
    """The agreement of the module docstring over ``frames``: ``agree`` and its parts."""
    counts_equal = True
    ious: list[float] = []
    score_diffs: list[float] = []
    faces = 0
    for index, frame in enumerate(frames):
        reference = [(d.x1, d.y1, d.x2 - 1, d.y2 - 1, d.score) for d in dlib_mmod.detect(frame)]
        converted = [(d.x1, d.y1, d.x2 - 1, d.y2 - 1, d.score) for d in onnx_mmod.detect(frame)]
        candidates = [converted] + ([exact.detect(frame)] if index % 3 == 0 else [])
        for found in candidates:
            if len(found) != len(reference):
                counts_equal = False
                continue
            for ours, theirs in zip(found, reference, strict=True):
                ious.append(iou(ours[:4], theirs[:4]))
                score_diffs.append(abs(ours[4] - theirs[4]))
        faces += len(reference)
    iou_min = min(ious, default=0.0)
    score_diff_max = max(score_diffs, default=0.0)
    return {
        "frames": len(frames),
        "faces": faces,
        "counts_equal": counts_equal,
        "iou_min": round(iou_min, 4),
        "score_diff_max": float(f"{score_diff_max:.2e}"),
        "agree": counts_equal and iou_min >= IOU_MIN and score_diff_max <= SCORE_TOLERANCE,
    }
