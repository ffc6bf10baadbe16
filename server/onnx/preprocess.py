"""What dlib does to an image before its networks see it, in numpy: bilinear resizing as
``dlib::resize_image``, mean subtraction, and the tiled image pyramid of the MMOD detector."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activeface.server.onnx.pyramid import (
    Rect,
    clamp_level_range,
    pyramid_layout,
    pyramid_level_sizes,
)


def _f32(x: Any) -> NDArray[np.float32]:
    return np.asarray(x, dtype=np.float32)


def dlib_resize_bilinear(
    src: NDArray[np.float32], out_rows: int, out_cols: int
) -> NDArray[np.float32]:
    """Bit-exact replica of dlib's float ``resize_image`` (bilinear, SSE path).

    dlib maps output pixel c to input x = c*(in-1)/(out-1) ("align corners").  Its SIMD
    loop accumulates x in float32 4 columns at a time and blends with float32 weights
    ``(1-ty)(1-tx)`` etc.; the last few columns (where x+1 would leave the image) take a
    scalar path mixing double and float.  Reproducing that keeps pyramid values identical.

    Args:
        src: float32 [C, rows, cols].
    Returns:
        float32 [C, out_rows, out_cols].
    """
    c_, in_r, in_c = src.shape
    out = np.empty((c_, out_rows, out_cols), np.float32)
    if out.size == 0 or src.size == 0:
        return out
    xs = (in_c - 1) / max(out_cols - 1, 1)
    ys = (in_r - 1) / max(out_rows - 1, 1)
    # rows: y accumulated in double
    y = np.add.accumulate(np.concatenate([[-ys], np.full(out_rows, ys)]))[1:]
    top = np.floor(y).astype(np.int64)
    bottom = np.minimum(top + 1, in_r - 1)
    tb = y - top
    tb32 = _f32(tb)[:, None]
    itb32 = _f32(1 - tb)[:, None]
    # SIMD columns: lane l starts at float32(-4*xs + l*xs), then += float32(4*xs) per group
    x0 = -4 * xs
    lanes = _f32([x0, x0 + xs, x0 + 2 * xs, x0 + 3 * xs])
    n_groups = (out_cols + 3) // 4 + 1
    step = np.full((n_groups, 4), np.float32(4 * xs), np.float32)
    step[0] = lanes + np.float32(4 * xs)
    gx = np.add.accumulate(step, axis=0, dtype=np.float32)  # sequential float32 sums
    gleft = gx.astype(np.int32)  # truncation (_mm_cvttps_epi32)
    gright = gleft + 1
    ok = gright[:, 3] < in_c
    n_simd = int(np.argmin(ok)) if not ok.all() else n_groups
    # dlib's loop only stops on the x test; for every pyramid_down<6> size up to 8000 px
    # it stops within the row (checked offline), so never more than out_cols columns.
    n_simd = min(n_simd, out_cols // 4)
    cs = n_simd * 4
    if cs:
        sx = gx[:n_simd].reshape(-1)
        left = gleft[:n_simd].reshape(-1)
        right = left + 1
        lr = (sx - left.astype(np.float32)).astype(np.float32)
        ilr = (np.float32(1) - lr).astype(np.float32)
        tl = src[:, top[:, None], left[None, :]]
        tr = src[:, top[:, None], right[None, :]]
        bl = src[:, bottom[:, None], left[None, :]]
        br = src[:, bottom[:, None], right[None, :]]
        acc = (itb32 * ilr) * tl
        acc += (itb32 * lr) * tr
        acc += (tb32 * ilr) * bl
        acc += (tb32 * lr) * br
        out[:, :, :cs] = acc
    if cs < out_cols:
        # scalar tail: x restarts from double arithmetic
        n_t = out_cols - cs
        xt = np.add.accumulate(np.concatenate([[-xs + cs * xs], np.full(n_t, xs)]))[1:]
        left_t = np.floor(xt).astype(np.int64)
        right_t = np.minimum(left_t + 1, in_c - 1)
        lr_t = _f32(xt - left_t)
        ilr_t = np.float32(1) - lr_t
        tl = src[:, top[:, None], left_t[None, :]]
        tr = src[:, top[:, None], right_t[None, :]]
        bl = src[:, bottom[:, None], left_t[None, :]]
        br = src[:, bottom[:, None], right_t[None, :]]
        upper = (ilr_t * tl + lr_t * tr).astype(np.float32).astype(np.float64)
        lower = (ilr_t * bl + lr_t * br).astype(np.float32).astype(np.float64)
        out[:, :, cs:] = ((1 - tb)[:, None] * upper + tb[:, None] * lower).astype(np.float32)
    return out


def normalize_rgb(image: NDArray[np.uint8], mean_rgb: Sequence[float]) -> NDArray[np.float32]:
    """uint8 [H,W,3] RGB (or [H,W] gray) -> float32 [3,H,W] = (pixel - mean)/256, like dlib."""
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    img = image.astype(np.float32)
    out = (img - np.asarray(mean_rgb, np.float32)) / np.float32(256.0)
    return np.ascontiguousarray(out.transpose(2, 0, 1))


@dataclass
class TiledPyramid:
    """A tiled pyramid canvas and where each level lives.

    Attributes:
        canvas: float32 [3, rows, cols] normalised values, 0 outside the tiles.
        rects: (left, top, right, bottom) inclusive per tile, in canvas pixels.
        levels: pyramid level index of each tile (0 = the input image).
    """

    canvas: NDArray[np.float32]
    rects: list[Rect]
    levels: list[int]


def tiled_pyramid(
    image_rgb: NDArray[np.uint8],
    mean_rgb: Sequence[float],
    n: int = 6,
    padding: int = 10,
    outer_padding: int = 11,
    first_level: int = 0,
    last_level: int | None = None,
) -> TiledPyramid:
    """dlib's ``input_rgb_image_pyramid::to_tensor`` for one image.

    Levels are computed from each other (level i from level i-1) in the normalised float
    domain by bilinear resizing, exactly like dlib.  ``first_level``/``last_level`` restrict
    the tiles to a sub-range of levels (speed option): the layout is then dlib's algorithm
    applied to the kept levels only, so results are identical to dlib except for faces whose
    receptive field reaches a neighbouring tile.

    Args:
        image_rgb: uint8 [H,W,3] RGB.
        mean_rgb: per-channel mean subtracted before dividing by 256.
        n: N of ``pyramid_down<N>``.
        padding, outer_padding: tiled-pyramid gaps, in pixels.
    """
    h, w = image_rgb.shape[:2]
    sizes = pyramid_level_sizes(h, w, n)
    first, last = clamp_level_range(len(sizes), first_level, last_level)
    rects, nr, nc = pyramid_layout(sizes[first : last + 1], padding, outer_padding)
    canvas = np.zeros((3, nr, nc), np.float32)
    level_img = normalize_rgb(image_rgb, mean_rgb)
    for i in range(1, first + 1):  # skipped levels are still chained, like dlib
        level_img = dlib_resize_bilinear(level_img, *sizes[i])
    for t, (left, top, right, bottom) in enumerate(rects):
        if t > 0:
            level_img = dlib_resize_bilinear(level_img, *sizes[first + t])
        canvas[:, top : bottom + 1, left : right + 1] = level_img
    return TiledPyramid(canvas, rects, [first + t for t in range(len(rects))])
