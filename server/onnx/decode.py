"""The MMOD detector's output decoded as dlib does it (``loss_mmod_::to_label``): score maps to
boxes, then non-maximum suppression."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from activeface.server.onnx.export import (
    MmodMetadata,
)
from activeface.server.onnx.pyramid import (
    Rect,
)


@dataclass
class MmodDetection:
    """A detection in dlib's convention: integer *inclusive* corners (left, top, right,
    bottom) in image pixels, like ``dlib.rectangle``; ``score`` is the raw network output
    (dlib's confidence); ``window`` indexes the detector window that fired."""

    left: int
    top: int
    right: int
    bottom: int
    score: float
    window: int = 0

    def as_tuple(self) -> tuple[int, int, int, int, float]:
        return (self.left, self.top, self.right, self.bottom, self.score)


def _lround(v: NDArray[np.float64]) -> NDArray[np.int64]:
    # std::lround: halves away from zero
    return (np.sign(v) * np.floor(np.abs(v) + 0.5)).astype(np.int64)


def _overlaps(a: NDArray[np.int64], b: NDArray[np.int64], iou: float, pcov: float) -> bool:
    """dlib ``test_box_overlap`` on integer inclusive rectangles (left, top, right, bottom)."""
    il, it = max(a[0], b[0]), max(a[1], b[1])
    ir, ib = min(a[2], b[2]), min(a[3], b[3])
    if ir < il or ib < it:
        return False
    inner = float((ir - il + 1) * (ib - it + 1))
    # (a+b) in dlib is the bounding rectangle of both, not the set union
    outer = float((max(a[2], b[2]) - min(a[0], b[0]) + 1) * (max(a[3], b[3]) - min(a[1], b[1]) + 1))
    area_a = float((a[2] - a[0] + 1) * (a[3] - a[1] + 1))
    area_b = float((b[2] - b[0] + 1) * (b[3] - b[1] + 1))
    return inner / outer > iou or inner / area_a > pcov or inner / area_b > pcov


def nms(
    boxes: NDArray[np.int64],
    scores: NDArray[np.float64],
    iou_thresh: float,
    percent_covered_thresh: float,
) -> list[int]:
    """dlib's greedy NMS.

    Visits boxes by descending score and keeps one unless it overlaps (dlib's
    ``test_box_overlap``) any box kept so far.

    Args:
        boxes: int64 [K,4] inclusive (left, top, right, bottom).
        scores: [K].
    Returns:
        Indices of the kept boxes, by descending score.
    """
    order = np.argsort(-scores, kind="stable")
    kept: list[int] = []
    for i in order:
        if not any(_overlaps(boxes[k], boxes[i], iou_thresh, percent_covered_thresh) for k in kept):
            kept.append(int(i))
    return kept


def scores_to_detections(
    scores: NDArray[np.float32],
    rects: Sequence[Rect],
    levels: Sequence[int],
    meta: MmodMetadata,
    adjust_threshold: float = 0.0,
) -> list[MmodDetection]:
    """``loss_mmod_::to_label`` for one sample.

    Each output location with ``score > adjust_threshold`` becomes the window centred on
    its input-tensor point; the tile (pyramid level) is the one containing the rounded
    centre (else the nearest tile), and the box is mapped to image space with
    ``pyramid_down<N>::point_up`` applied ``level`` times (``p*N/(N-1) + 0.3`` per level),
    then rounded with ``lround``.  Finally dlib's NMS.

    Args:
        scores: float32 [n_windows, H', W'], the detector output for one canvas.
        rects, levels: canvas rectangle and pyramid level of each tile.
        meta: the detector model's metadata.
        adjust_threshold: minimum score (exclusive).
    Returns:
        Detections in image pixels, by descending score.
    """
    n = meta.pyramid_down
    sx, sy = meta.out_to_in_scale
    ox, oy = meta.out_to_in_offset
    rect_arr = np.asarray(rects, np.float64)
    all_boxes: list[NDArray[np.int64]] = []
    all_scores: list[NDArray[np.float64]] = []
    all_win: list[NDArray[np.int64]] = []
    for k, (ww, wh, _label) in enumerate(meta.windows):
        rr, cc = np.nonzero(scores[k] > adjust_threshold)
        if rr.size == 0:
            continue
        px = cc * sx + ox
        py = rr * sy + oy
        hw, hh = (ww - 1) / 2.0, (wh - 1) / 2.0  # centered_drect(p, w, h)
        left, top, right, bottom = px - hw, py - hh, px + hw, py + hh
        # dpoint -> point rounding of the centre
        cx, cy = np.floor((left + right) / 2 + 0.5), np.floor((top + bottom) / 2 + 0.5)
        # nearest_rect: first tile containing the point, else the closest one
        nx = np.clip(cx[:, None], rect_arr[None, :, 0], rect_arr[None, :, 2])
        ny = np.clip(cy[:, None], rect_arr[None, :, 1], rect_arr[None, :, 3])
        dist = np.hypot(nx - cx[:, None], ny - cy[:, None])
        tile = np.argmin(dist, axis=1)  # contained => dist 0; argmin returns the first
        lv = np.asarray(levels)[tile]
        left, right = left - rect_arr[tile, 0], right - rect_arr[tile, 0]
        top, bottom = top - rect_arr[tile, 1], bottom - rect_arr[tile, 1]
        ratio = n / (n - 1.0)
        for _ in range(int(lv.max()) if lv.size else 0):
            m = lv > 0
            left = np.where(m, left * ratio + 0.3, left)
            top = np.where(m, top * ratio + 0.3, top)
            right = np.where(m, right * ratio + 0.3, right)
            bottom = np.where(m, bottom * ratio + 0.3, bottom)
            lv = lv - m
        all_boxes.append(
            np.stack([_lround(left), _lround(top), _lround(right), _lround(bottom)], axis=1)
        )
        all_scores.append(scores[k][rr, cc].astype(np.float64))
        all_win.append(np.full(rr.size, k, dtype=np.int64))
    if not all_boxes:
        return []
    boxes = np.concatenate(all_boxes)
    sc = np.concatenate(all_scores)
    win = np.concatenate(all_win)
    keep = nms(boxes, sc, meta.nms_iou_thresh, meta.nms_percent_covered_thresh)
    return [
        MmodDetection(
            int(boxes[i, 0]),
            int(boxes[i, 1]),
            int(boxes[i, 2]),
            int(boxes[i, 3]),
            float(sc[i]),
            int(win[i]),
        )
        for i in keep
    ]
