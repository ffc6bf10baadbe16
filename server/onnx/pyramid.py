"""Geometry of dlib's tiled image pyramid (``input_rgb_image_pyramid``).

Shared by the ONNX pyramid graph (:mod:`activeface.server.onnx.export`) and the numpy
replica (:mod:`activeface.server.onnx.runtime`), so both lay the levels out identically.
All sizes are in pixels; rectangles are dlib-style ``(left, top, right, bottom)`` with
inclusive corners.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

__all__ = [
    "Rect",
    "clamp_level_range",
    "levels_below_face_size",
    "pyramid_layout",
    "pyramid_level_sizes",
]

#: (left, top, right, bottom), inclusive integer corners.
Rect = tuple[int, int, int, int]


def pyramid_level_sizes(nr: int, nc: int, n: int = 6, min_height: int = 5) -> list[tuple[int, int]]:
    """(rows, cols) of each level of ``pyramid_down<n>``.

    Level 0 is the image, then ``floor((n-1)/n * size)`` (double arithmetic, like dlib)
    until a level is empty or shorter than ``min_height`` rows.
    """
    rate = (n - 1.0) / n
    sizes = [(nr, nc)]
    while True:
        nr, nc = math.floor(rate * nr), math.floor(rate * nc)
        if nr * nc == 0 or nr < min_height:
            break
        sizes.append((nr, nc))
    return sizes


def levels_below_face_size(
    window_px: float, n: int, min_face_px: float, n_levels: int | None = None
) -> int:
    """Top levels of a ``pyramid_down<n>`` that only find faces below ``min_face_px``.

    Level k of a detector with a ``window_px`` window reports boxes of about
    ``window_px * (n / (n - 1))**k`` px of level 0. Levels are skipped while the *next* level's
    box is still smaller than ``min_face_px``: the largest level whose boxes are smaller is kept
    as one step of slack. ``n_levels``, when given, keeps at least the last level.
    """
    ratio = n / (n - 1.0)
    skipped = 0
    while (n_levels is None or skipped < n_levels - 1) and window_px * ratio ** (
        skipped + 1
    ) < min_face_px:
        skipped += 1
    return skipped


def clamp_level_range(n_levels: int, first_level: int, last_level: int | None) -> tuple[int, int]:
    """The inclusive level range ``[first, last]`` actually used for a requested range.

    ``last_level=None`` means the smallest level; out-of-range values are clamped so that
    at least one level (the last existing one) is always kept.
    """
    last = n_levels - 1 if last_level is None else min(last_level, n_levels - 1)
    return min(first_level, last), last


def pyramid_layout(
    sizes: Sequence[tuple[int, int]], padding: int, outer_padding: int
) -> tuple[list[Rect], int, int]:
    """dlib's tiled-pyramid layout (``compute_tiled_image_pyramid_details``).

    Levels go down a first column (left aligned) until the remaining ones can be stacked
    bottom-up along the right edge, next to the smaller levels of the first column.  Levels
    of the second column that would overlap level 0 are dropped (so the very smallest levels
    may be missing).

    Args:
        sizes: (rows, cols) per level, level 0 first.
        padding: gap between tiles, in pixels.
        outer_padding: border around the whole canvas, in pixels.
    Returns:
        (rects, canvas_rows, canvas_cols); one rect per kept level (a prefix of ``sizes``).
    """
    if not sizes:
        return [], 0, 0
    hs = [s[0] for s in sizes]
    ws = [s[1] for s in sizes]
    total_height = sum(h + padding for h in hs) - 2 * padding
    height = 0
    prev_width = 0
    for h, w in zip(hs, ws, strict=True):
        if w <= ws[0] - prev_width - padding and (height - hs[0]) * 2 >= (total_height - hs[0]):
            break
        height += h + padding
        prev_width = w
    height -= padding
    width = ws[0]
    out_nr = height + outer_padding * 2
    out_nc = width + outer_padding * 2
    rects: list[Rect] = []
    y = outer_padding
    i = 0
    while y < height + outer_padding and i < len(sizes):
        rects.append((outer_padding, y, outer_padding + ws[i] - 1, y + hs[i] - 1))
        y += hs[i] + padding
        i += 1
    y -= padding
    l0, t0, r0, b0 = rects[0]
    while i < len(sizes):
        # right/bottom corner at (outer_padding+width-1, y-1), growing up and left
        x2, y2 = outer_padding + width - 1, y - 1
        x1, y1 = x2 - (ws[i] - 1), y2 - (hs[i] - 1)
        if not (x1 > r0 or x2 < l0 or y1 > b0 or y2 < t0):
            break  # would intersect level 0
        rects.append((x1, y1, x2, y2))
        y -= hs[i] + padding
        i += 1
    return rects, out_nr, out_nc
