"""Frame resizing shared by training and the edge, so a policy sees the same pixels in both.

A policy's model card names the resize its training observations were made with
(``input.resize``); the edge resizes with the same one.

- ``area`` (the default since the setup-2 caches): each output pixel is the mean of the input
  area it covers, computed with integer weights and rounded half up, so every machine and every
  BLAS gives the same bytes. At the policy camera's 400x300 -> 160x120 it costs ~0.3 ms.
- ``pillow-bilinear``: Pillow's bilinear filter (antialiased when shrinking), ~0.85 ms at that
  size; the setup-1 policy shipped before the area resize was trained with it.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any, Literal, get_args

import numpy as np
from numpy.typing import NDArray
from PIL import Image
from threadpoolctl import ThreadpoolController

ResizeMethod = Literal["area", "pillow-bilinear"]
RESIZE_METHODS: tuple[ResizeMethod, ...] = get_args(ResizeMethod)

#: The largest divisor (input pixels per output pixel, in weight units) computed in float32:
#: its sums (< 2**24) are exact in any order of summation, and rounding by multiplication
#: stays exact while the quotient's fraction, >= 0.5/divisor from an integer, is far above
#: float32's error at values <= 256 (~6e-5). Beyond it, float64.
_FLOAT32_MAX_DIVISOR = 4096


def resize_frame(
    image: NDArray[np.uint8], width_px: int, height_px: int, method: ResizeMethod = "area"
) -> NDArray[np.uint8]:
    """``image`` (H, W, C) uint8 resized to (height_px, width_px, C); returned as is when it
    already has that size."""
    if image.ndim != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, C) uint8 frame, got {image.dtype} {image.shape}")
    if width_px < 1 or height_px < 1:
        raise ValueError(f"cannot resize to {width_px}x{height_px}")
    if image.shape[0] == height_px and image.shape[1] == width_px:
        return image
    if method == "area":
        return _area_resize(image, width_px, height_px)
    if method == "pillow-bilinear":
        resized = Image.fromarray(image).resize((width_px, height_px), Image.Resampling.BILINEAR)
        return np.asarray(resized, dtype=np.uint8)
    raise ValueError(f"unknown resize {method!r}: expected one of {', '.join(RESIZE_METHODS)}")


@lru_cache(maxsize=1)
def _thread_pools() -> ThreadpoolController:
    """The process's BLAS and OpenMP pools (found once: it scans the loaded libraries)."""
    return ThreadpoolController()


@lru_cache(maxsize=32)
def _block_weights(size_in: int, size_out: int) -> NDArray[np.int64]:
    """Integer area weights (p, q) of one block of p input pixels onto q output pixels, where
    p/q is size_in/size_out in lowest terms: in units where an input pixel is q long and an
    output pixel p long, weight (i, j) is the overlap of input i with output j (columns sum
    to p)."""
    common = math.gcd(size_in, size_out)
    p, q = size_in // common, size_out // common
    i = np.arange(p)[:, None]
    j = np.arange(q)[None, :]
    overlap = np.minimum((i + 1) * q, (j + 1) * p) - np.maximum(i * q, j * p)
    weights: NDArray[np.int64] = np.maximum(overlap, 0)
    return weights


@lru_cache(maxsize=32)
def _width_matrix(
    width_in: int, width_out: int, channels: int, dtype: np.dtype[Any]
) -> NDArray[np.floating[Any]]:
    """The width pass as one matrix on a block's interleaved pixels: (p*C, q*C)."""
    weights = _block_weights(width_in, width_out)
    return np.kron(weights, np.eye(channels, dtype=np.int64)).astype(dtype)


def _area_resize(image: NDArray[np.uint8], width_px: int, height_px: int) -> NDArray[np.uint8]:
    height_in, width_in, channels = image.shape
    p_w = _block_weights(width_in, width_px).shape[0]
    p_h = _block_weights(height_in, height_px).shape[0]
    divisor = p_w * p_h
    dtype = np.dtype(np.float32 if divisor <= _FLOAT32_MAX_DIVISOR else np.float64)
    blocks = image.reshape(height_in * (width_in // p_w), p_w * channels).astype(dtype)
    column_weights = _block_weights(height_in, height_px).T.astype(dtype)
    # One BLAS thread: these products are small, and a threaded BLAS on cores that other
    # processes keep busy took 7.9 ms instead of 0.3 ms (docs/benchmarks.md).
    with _thread_pools().limit(limits=1, user_api="blas"):
        rows = (blocks @ _width_matrix(width_in, width_px, channels, dtype)).reshape(
            height_in // p_h, p_h, width_px * channels
        )
        sums = np.matmul(column_weights, rows).reshape(height_px, width_px, channels)
    # floor((sum + d/2) / d) by multiplication (see _FLOAT32_MAX_DIVISOR): a float floor
    # division costs 3x the whole resize.
    means = (sums + dtype.type(divisor / 2)) * dtype.type(1 / divisor)
    resized: NDArray[np.uint8] = means.astype(np.uint8)
    return resized
