"""A render cache's frames in memory, each held zlib-compressed: more scenes than RAM holds raw.

A setup-2 scene is 5,472 policy frames of 160x120: 315 MB raw, so 80 scenes would not fit a 24 GB
machine beside PPO. Rendered frames compress well (flat walls, floor and background): each frame
is kept as its own zlib stream and inflated on access, which costs tens of microseconds, a few
per cent of a PPO step. The pixels are exactly the rendered ones (lossless).
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

#: zlib level: 1 compresses these frames nearly as well as 6, several times faster.
ZLIB_LEVEL = 1


class CompressedFrames:
    """One scene's frames, shape (n_radius_steps, n_arcs, H, W, 3) uint8, compressed one by one."""

    def __init__(self, frames: NDArray[np.uint8]) -> None:
        if frames.ndim != 5 or frames.dtype != np.uint8:
            raise ValueError(f"frames must be uint8 (rows, arcs, H, W, 3), got {frames.shape}")
        self.shape: tuple[int, ...] = frames.shape
        count = frames.shape[0] * frames.shape[1]
        # A cache without policy frames holds frames of no pixels: nothing to keep for them.
        chunks = (
            [zlib.compress(frame.tobytes(), ZLIB_LEVEL) for frame in frames.reshape(count, -1)]
            if frames.size
            else []
        )
        self._offsets = np.cumsum([0, *(len(c) for c in chunks)], dtype=np.int64)
        self._blob = memoryview(b"".join(chunks))

    def _raw(self, index: int) -> bytes:
        if len(self._offsets) == 1:
            return b""
        return zlib.decompress(self._blob[self._offsets[index] : self._offsets[index + 1]])

    def frame(self, row: int, slot: int) -> NDArray[np.uint8]:
        """The frame at (row, slot), (H, W, 3), read-only."""
        data = self._raw(row * self.shape[1] + slot)
        frame: NDArray[np.uint8] = np.frombuffer(data, np.uint8).reshape(self.shape[2:])
        return frame

    def raw_bytes(self) -> Iterator[bytes]:
        """Every frame's raw bytes in C order: together, the bytes of the (rows, arcs, H, W, 3)
        array."""
        for index in range(self.shape[0] * self.shape[1]):
            yield self._raw(index)

    @property
    def nbytes(self) -> int:
        """Bytes held (compressed frames and their offsets; 0 for frames of no pixels)."""
        return len(self._blob) + (self._offsets.nbytes if len(self._blob) else 0)

    @property
    def raw_nbytes(self) -> int:
        return int(np.prod(self.shape))
