"""The camera keys of the robot drivers that publish a camera (``activeface camera`` and
``activeface ros2``), written once for both (docs/robots.md, "Frames").

- **camera/rgb**: :func:`fit_frame` fits a frame of any size and aspect to the policy camera's:
  the centred crop of :func:`crop_box`, then OpenCV's area resize (``INTER_AREA``: each output
  pixel the mean of the source area it covers, as a lower-resolution sensor would see it). The
  simulator renders its policy frames at that size, so nothing here has to match a training
  resize byte for byte (the edge's resize to the policy's input, which must, is
  :func:`activeface.frames.resize_frame`); OpenCV's is the fast one: ~1.8 ms for 960x720 ->
  400x300 here, against ~3 ms for the exact integer one. The channel order is kept: each driver
  converts to RGB after it, on the small frame (OpenCV gives BGR, ROS images come in several
  layouts).
- **camera/hires**: :func:`encode_hires` makes a reply (the full frame as a JPEG or raw rgb8,
  with its frame info); :class:`HiresQueryable` answers the queries from its own thread.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from activeface import protocol
from activeface.protocol import FrameInfo
from activeface.robots.settings import HiresEncoding
from activeface.samples import to_jpeg

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

#: The largest frame side camera/rgb and camera/hires may declare (protocol.FrameInfo's bound).
MAX_SIDE_PX = 16384
#: Queries waiting for the hires thread; a newer one pushes the oldest out (the asker times out).
HIRES_QUEUE = 4
#: The longest a hires reply in progress may hold up a driver's stop (an encoding takes ms).
HIRES_JOIN_S = 5.0
#: The error reply to a query that comes before the first published frame.
NO_FRAME_YET = json.dumps({"error": "no frame published yet"}).encode()


# -- camera/rgb: the fit to the policy camera ---------------------------------------------------


@lru_cache(maxsize=16)
def crop_box(
    width_px: int, height_px: int, out_width_px: int, out_height_px: int
) -> tuple[int, int, int, int]:
    """(x, y, width, height) in pixels: the largest centred crop of a ``width_px`` x
    ``height_px`` frame with the output's aspect (within half a pixel), so the resize to the
    output distorts nothing (1280x720 -> 400x300: 960x720 at x=160)."""
    if min(width_px, height_px, out_width_px, out_height_px) < 1:
        raise ValueError(f"cannot fit {width_px}x{height_px} to {out_width_px}x{out_height_px}")
    crop_width = min(width_px, math.floor(height_px * out_width_px / out_height_px))
    crop_height = min(height_px, max(1, round(crop_width * out_height_px / out_width_px)))
    crop_width = max(1, crop_width)
    return (width_px - crop_width) // 2, (height_px - crop_height) // 2, crop_width, crop_height


def fit_frame(image: NDArray[np.uint8], out_width_px: int, out_height_px: int) -> NDArray[np.uint8]:
    """``image`` (H, W, C) uint8 centre-cropped (:func:`crop_box`) and area-resized to
    (out_height_px, out_width_px, C) (enlarged, bilinear, when smaller); channel order kept."""
    import cv2

    x, y, width, height = crop_box(image.shape[1], image.shape[0], out_width_px, out_height_px)
    crop = image[y : y + height, x : x + width]
    if (width, height) == (out_width_px, out_height_px):
        return np.ascontiguousarray(crop)
    shrink = width >= out_width_px and height >= out_height_px
    fitted = cv2.resize(
        crop,
        (out_width_px, out_height_px),
        interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR,
    )
    # OpenCV drops a single channel's axis.
    return np.asarray(fitted.reshape(out_height_px, out_width_px, image.shape[2]), dtype=np.uint8)


# -- camera/hires -------------------------------------------------------------------------------


def encode_hires(
    rgb: NDArray[np.uint8],
    encoding: HiresEncoding,
    jpeg_quality: int,
    frame_id: int,
    stamp_ns: int,
    run_id: int,
) -> tuple[bytes, bytes]:
    """(payload, attachment) of a camera/hires reply: ``rgb`` (H, W, 3) uint8 RGB as a JPEG at
    ``jpeg_quality`` (1-100) or as raw rgb8, with its frame info (``stamp_ns``: the frame's
    capture time in ns; ``frame_id``: the last published camera/rgb frame's)."""
    if encoding == "rgb8":
        return protocol.encode_frame(rgb, frame_id, stamp_ns, run_id)
    height_px, width_px = rgb.shape[:2]
    info = FrameInfo(
        frame_id=frame_id, width=width_px, height=height_px, encoding="jpeg",
        stamp_ns=stamp_ns, run_id=run_id,
    )  # fmt: skip
    return to_jpeg(Image.fromarray(rgb), jpeg_quality), info.to_json_bytes()


@dataclass(frozen=True)
class HiresFrame:
    """What a camera/hires reply carries: ``frame_id``, the last published camera/rgb frame's
    id; ``stamp_ns``, the full frame's capture time (ns); ``rgb``, the full frame as
    (H, W, 3) uint8 RGB, called only when a reply is encoded (once per frame)."""

    frame_id: int
    stamp_ns: int
    rgb: Callable[[], NDArray[np.uint8]]


class HiresQueryable:
    """``activeface/<drone>/camera/hires`` answered from its own thread: each query gets one
    reply, :func:`encode_hires` of ``latest()``, or an error reply while that is None (no frame
    published yet). A frame is encoded once however many queries ask for it; at most
    :data:`HIRES_QUEUE` queries wait. ``count(outcome)`` is called once a query: ``replied``,
    ``empty`` (no frame yet) or ``failed`` (logged; the next query is answered).

    A context manager: declared on entry; undeclared and its thread ended on exit."""

    def __init__(
        self,
        session: zenoh.Session,
        drone: str,
        latest: Callable[[], HiresFrame | None],
        encoding: HiresEncoding,
        jpeg_quality: int,
        run_id: int,
        count: Callable[[str], None],
    ) -> None:
        self._session = session
        self._key = protocol.key(drone, protocol.CAMERA_HIRES)
        self._latest = latest
        self._encoding: HiresEncoding = encoding
        self._jpeg_quality = jpeg_quality
        self._run_id = run_id
        self._count = count
        self._encoded: tuple[tuple[int, int], bytes, bytes] | None = None  # (id, stamp), reply
        self._queryable: zenoh.Queryable[zenoh.handlers.Handler[zenoh.Query]] | None = None
        self._thread: threading.Thread | None = None

    def __enter__(self) -> HiresQueryable:
        import zenoh

        self._queryable = self._session.declare_queryable(
            self._key, zenoh.handlers.RingChannel(HIRES_QUEUE)
        )
        self._thread = threading.Thread(
            target=self._serve, args=(self._queryable,), name="camera-hires", daemon=True
        )
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        if self._queryable is not None:
            self._queryable.undeclare()  # type: ignore[no-untyped-call]  # ends the thread's loop
        if self._thread is not None:
            self._thread.join(HIRES_JOIN_S)

    def _reply(self, frame: HiresFrame) -> tuple[bytes, bytes]:
        """(payload, attachment) of ``frame``, encoded on its first query."""
        key = (frame.frame_id, frame.stamp_ns)
        if self._encoded is None or self._encoded[0] != key:
            payload, attachment = encode_hires(
                frame.rgb(), self._encoding, self._jpeg_quality, frame.frame_id,
                frame.stamp_ns, self._run_id,
            )  # fmt: skip
            self._encoded = (key, payload, attachment)
        return self._encoded[1], self._encoded[2]

    def _answer(self, query: zenoh.Query) -> str:
        frame = self._latest()
        if frame is None:
            query.reply_err(NO_FRAME_YET)
            return "empty"
        payload, attachment = self._reply(frame)
        query.reply(query.key_expr, payload, attachment=attachment)
        return "replied"

    def _serve(self, queryable: zenoh.Queryable[zenoh.handlers.Handler[zenoh.Query]]) -> None:
        """Answer queries until the queryable is undeclared (its channel then ends)."""
        for query in queryable:
            try:
                outcome = self._answer(query)
            except Exception:  # one bad reply must not end the queryable
                log.exception("camera/hires reply failed")
                outcome = "failed"
            finally:
                query.drop()  # type: ignore[no-untyped-call]  # finalise: the asker stops waiting
            self._count(outcome)
