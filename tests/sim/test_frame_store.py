"""Frames held compressed: exactly the pixels put in, in the array's byte order, and smaller."""

from __future__ import annotations

import numpy as np
import pytest

from activeface.sim.frame_store import CompressedFrames


def test_every_frame_comes_back_exactly_and_the_raw_bytes_are_the_arrays() -> None:
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (4, 6, 12, 16, 3), dtype=np.uint8)
    frames[:, :, :6] = 90  # a flat half, as walls and floor are
    store = CompressedFrames(frames)
    for row in range(4):
        for slot in range(6):
            frame = store.frame(row, slot)
            np.testing.assert_array_equal(frame, frames[row, slot])
            assert not frame.flags.writeable
    assert b"".join(store.raw_bytes()) == frames.tobytes()
    assert store.raw_nbytes == frames.nbytes
    assert store.nbytes < frames.nbytes


def test_frames_of_no_pixels_and_bad_arrays() -> None:
    empty = CompressedFrames(np.zeros((2, 3, 0, 0, 3), np.uint8))
    assert empty.frame(1, 2).shape == (0, 0, 3) and b"".join(empty.raw_bytes()) == b""
    with pytest.raises(ValueError, match="uint8"):
        CompressedFrames(np.zeros((2, 3, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        CompressedFrames(np.zeros((1, 1, 2, 2, 3), np.float32))
