"""ONNX Runtime runners for dlib's face networks, plus numpy replicas of dlib's glue.

* :class:`ResnetEmbedder` -- 128-D face embeddings from aligned 150x150 chips.
* :class:`MmodDetector` -- dlib's CNN face detector (``cnn_face_detection_model_v1``).
* what dlib does around the detector network, in numpy: :mod:`.preprocess` (resizing, the tiled
  pyramid) and :mod:`.decode` (boxes, NMS).

The runners take ONNX models made by :mod:`activeface.server.onnx.export` (converting
dlib's ``.dat`` files is the model cache's job) and read everything else they need from the
models' metadata.
"""

from __future__ import annotations

import dataclasses
import os
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import onnx
import onnx.compose
import onnxruntime as ort
from numpy.typing import NDArray
from PIL import Image

from activeface.server.heap import LARGE_REQUEST_PIXELS
from activeface.server.onnx.decode import MmodDetection, scores_to_detections
from activeface.server.onnx.export import (
    EMBEDDING_KIND,
    MmodMetadata,
    build_pyramid_model,
    read_metadata,
)
from activeface.server.onnx.preprocess import tiled_pyramid
from activeface.server.onnx.pyramid import (
    Rect,
    levels_below_face_size,
    pyramid_level_sizes,
)

__all__ = [
    "MmodDetector",
    "OnnxModelSource",
    "ResnetEmbedder",
    "create_session",
]

#: An ONNX model: a path to a ``.onnx`` file, its bytes, or the model itself.
OnnxModelSource = str | os.PathLike[str] | bytes | onnx.ModelProto


# ----------------------------------------------------------------------------------------
# Sessions
# ----------------------------------------------------------------------------------------


def create_session(
    model: onnx.ModelProto | bytes,
    intra_op_num_threads: int = 0,
    providers: Sequence[str] | None = None,
) -> ort.InferenceSession:
    """An ONNX Runtime session with all graph optimisations.

    Args:
        model: the model or its serialised bytes.
        intra_op_num_threads: threads per operator; 0 = ONNX Runtime's default.
        providers: execution providers in order of preference; None = CPU only.
    """
    so = ort.SessionOptions()
    so.intra_op_num_threads = intra_op_num_threads
    # One request runs one graph; parallelism across requests comes from the callers.
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Several sessions (embedder, detector, per-size pyramids) share the cores: threads that
    # spin after a run would steal them from the next session's run.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    data = model.SerializeToString() if isinstance(model, onnx.ModelProto) else model
    chosen = list(providers) if providers is not None else ["CPUExecutionProvider"]
    return ort.InferenceSession(data, so, providers=chosen)


def _load_onnx(source: OnnxModelSource) -> onnx.ModelProto:
    if isinstance(source, onnx.ModelProto):
        return source
    if isinstance(source, bytes):
        return onnx.load_from_string(source)
    return onnx.load(os.fspath(source))


# ----------------------------------------------------------------------------------------
# Embeddings
# ----------------------------------------------------------------------------------------


class ResnetEmbedder:
    """128-D face embeddings, numerically equal to
    ``dlib.face_recognition_model_v1.compute_face_descriptor(chip)`` (num_jitters=0) up to
    ~1e-6.  Thread-safe (ONNX Runtime sessions may be run concurrently).

    Args:
        model: a model from :func:`activeface.server.onnx.export.build_embedding_model`.
        intra_op_num_threads, providers: see :func:`create_session`.
    """

    def __init__(
        self,
        model: OnnxModelSource,
        intra_op_num_threads: int = 2,
        providers: Sequence[str] | None = None,
    ) -> None:
        self.model = _load_onnx(model)
        kind = read_metadata(self.model).get("kind")
        if kind != EMBEDDING_KIND:
            raise ValueError(f"not a dlib ResNet embedding model (kind {kind!r})")
        self.session = create_session(self.model, intra_op_num_threads, providers)

    def embed(self, chips: NDArray[np.uint8]) -> NDArray[np.float32]:
        """uint8 RGB chips [N,150,150,3] (or one chip [150,150,3]) -> float32 [N,128]."""
        chips = np.asarray(chips, dtype=np.uint8)
        if chips.ndim == 3:
            chips = chips[None]
        if chips.shape[0] == 0:
            return np.zeros((0, 128), np.float32)
        out = self.session.run(["embeddings"], {"chips": np.ascontiguousarray(chips)})[0]
        return np.asarray(out, dtype=np.float32)


# ----------------------------------------------------------------------------------------
# Detector
# ----------------------------------------------------------------------------------------


_SHRINK_ARENA = ort.RunOptions()
_SHRINK_ARENA.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")


def _run_scores(
    session: ort.InferenceSession, rgb: NDArray[np.uint8], shrink_arena: bool
) -> NDArray[np.float32]:
    """The merged pyramid + detector graph on a uint8 [H,W,3] image -> [n_windows,H',W'];
    ``shrink_arena``: give the run's arena memory back when it ends."""
    out = session.run(
        ["scores"], {"rgb": np.ascontiguousarray(rgb)}, _SHRINK_ARENA if shrink_arena else None
    )[0][0]
    return np.asarray(out, dtype=np.float32)


def _is_large(img: NDArray[np.uint8]) -> bool:
    """Whether a detection on ``img`` shrinks ONNX Runtime's arena after its run: the arena
    otherwise keeps each cached session's peak (~0.4 GB per million pixels) for good. Decided
    by the image the caller detects on, not by the (smaller) first level a pruned run starts
    from: a 1920x1080 copy pruned for the HOG band runs on 0.7 MP and kept ~0.4 GB."""
    return int(img.shape[0]) * int(img.shape[1]) > LARGE_REQUEST_PIXELS


@dataclass(frozen=True)
class _MergedPyramid:
    """Pyramid + detector session for one image size and level range."""

    session: ort.InferenceSession
    rects: list[Rect]
    levels: list[int]


class MmodDetector:
    """dlib's CNN face detector on ONNX Runtime.  Thread-safe.

    Args:
        model: a model from :func:`activeface.server.onnx.export.build_detector_model`.
        intra_op_num_threads, providers: see :func:`create_session`.
        min_face_size: speed option, in image pixels.  Level k of the pyramid reports boxes
            of about ``window * (N/(N-1))**k`` px (80, 96, 115, 138, 166, 199, ... for the
            face model).  Levels are skipped from the top while the *next* level's box is
            still smaller than ``min_face_size``, i.e. the largest level whose boxes are
            smaller than ``min_face_size`` is kept as one step of slack.  ``None`` = all.
        max_face_size: likewise drop the smallest levels whose box exceeds it by a step.
        pyramid: ``"numpy"`` = bit-exact replica of dlib's pyramid (slow, ~50-90 ms at
            640x480) feeding the dynamic-shape detector graph; ``"onnx"`` = pyramid built
            inside ONNX Runtime (Resize/Pad/Concat, one merged static-shape graph per input
            size, cached), equal to dlib up to float rounding.
        adjust_threshold: score threshold (dlib's python API uses 0).
        cache_size: number of per-size merged sessions kept for ``pyramid="onnx"`` (least
            recently used ones are dropped); at least 1.
    """

    def __init__(
        self,
        model: OnnxModelSource,
        intra_op_num_threads: int = 2,
        providers: Sequence[str] | None = None,
        min_face_size: float | None = None,
        max_face_size: float | None = None,
        pyramid: Literal["onnx", "numpy"] = "onnx",
        adjust_threshold: float = 0.0,
        cache_size: int = 4,
    ) -> None:
        if pyramid not in ("onnx", "numpy"):
            raise ValueError("pyramid must be 'onnx' or 'numpy'")
        if cache_size < 1:
            raise ValueError("cache_size must be at least 1")
        self.model = _load_onnx(model)
        self.meta = MmodMetadata.from_model(self.model)
        self.intra_op_num_threads = intra_op_num_threads
        self.providers = providers
        self.session = create_session(self.model, intra_op_num_threads, providers)
        self.min_face_size = min_face_size
        self.max_face_size = max_face_size
        self.pyramid = pyramid
        self.adjust_threshold = adjust_threshold
        self.cache_size = cache_size
        # key (rows, cols, first, last) -> merged session; most recently used last
        self._cache: OrderedDict[tuple[int, int, int, int], _MergedPyramid] = OrderedDict()
        self._cache_lock = threading.Lock()

    def level_range(self, n_levels: int, min_face_size: float | None = None) -> tuple[int, int]:
        """Pyramid levels [first, last] kept by the min/max face size options
        (``min_face_size``, when given, instead of the detector's own)."""
        n = self.meta.pyramid_down
        ratio = n / (n - 1.0)
        win = max(max(w, h) for w, h, _ in self.meta.windows)
        first, last = 0, n_levels - 1
        min_face_size = min_face_size or self.min_face_size
        if min_face_size:
            first = levels_below_face_size(win, n, min_face_size, n_levels)
        if self.max_face_size:
            while last > first and win * ratio ** (last - 1) > self.max_face_size:
                last -= 1
        return first, last

    def scores(self, canvas: NDArray[np.float32]) -> NDArray[np.float32]:
        """Run the network on a normalised canvas float32 [3,H,W] -> [n_windows,H',W']."""
        out = self.session.run(["scores"], {"image": canvas[None]})[0][0]
        return np.asarray(out, dtype=np.float32)

    def _merged(self, rows: int, cols: int, first: int, last: int) -> _MergedPyramid:
        key = (rows, cols, first, last)
        with self._cache_lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
        # Build outside the lock (hundreds of ms) so other sizes are not held up; if two
        # threads race on the same size, the first one stored wins.
        m = self.meta
        pyr, rects, levels = build_pyramid_model(
            rows,
            cols,
            m.mean_rgb,
            m.pyramid_down,
            m.pyramid_padding,
            m.pyramid_outer_padding,
            first,
            last,
        )
        merged = onnx.compose.merge_models(pyr, self.model, io_map=[("canvas", "image")])
        built = _MergedPyramid(
            create_session(merged, self.intra_op_num_threads, self.providers), rects, levels
        )
        with self._cache_lock:
            hit = self._cache.setdefault(key, built)
            self._cache.move_to_end(key)
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return hit

    def raw_detections(
        self, img: NDArray[np.uint8], min_face_size: float | None = None
    ) -> list[MmodDetection]:
        """Detections for a uint8 [H,W,3] RGB image at its own scale (no upsampling);
        ``min_face_size`` as in :meth:`level_range`."""
        n = self.meta.pyramid_down
        sizes = pyramid_level_sizes(img.shape[0], img.shape[1], n)
        first, last = self.level_range(len(sizes), min_face_size)
        if self.pyramid == "numpy":
            m = self.meta
            pyr = tiled_pyramid(
                img, m.mean_rgb, n, m.pyramid_padding, m.pyramid_outer_padding, first, last
            )
            if not pyr.rects:
                return []
            s, rects, levels = self.scores(pyr.canvas), pyr.rects, pyr.levels
        elif first > 0:
            return self._pruned_detections(img, sizes[first : last + 1], first)
        else:
            merged = self._merged(img.shape[0], img.shape[1], first, last)
            if not merged.rects:
                return []
            rects, levels = merged.rects, merged.levels
            s = _run_scores(merged.session, img, _is_large(img))
        return scores_to_detections(s, rects, levels, self.meta, self.adjust_threshold)

    def _pruned_detections(
        self, img: NDArray[np.uint8], kept: list[tuple[int, int]], first: int
    ) -> list[MmodDetection]:
        """Speed mode: shrink the image straight to the first kept level, detect from there.

        Chaining dlib's resizes through levels that are then thrown away costs a few ms of a
        pruned 640x480 detection; parity with dlib is given up once levels are skipped anyway.
        (Measured: building the canvas in numpy instead was slower than the in-graph pyramid.)
        """
        rows, cols = kept[0]
        small = np.asarray(
            Image.fromarray(img).resize((cols, rows), Image.Resampling.BILINEAR), dtype=np.uint8
        )
        merged = self._merged(rows, cols, 0, len(kept) - 1)
        if not merged.rects:
            return []
        found = scores_to_detections(
            _run_scores(merged.session, small, _is_large(img)),
            merged.rects,
            merged.levels,
            self.meta,
            self.adjust_threshold,
        )
        scale_x, scale_y = img.shape[1] / cols, img.shape[0] / rows
        return [
            dataclasses.replace(
                d,
                left=round(d.left * scale_x),
                top=round(d.top * scale_y),
                right=round((d.right + 1) * scale_x) - 1,
                bottom=round((d.bottom + 1) * scale_y) - 1,
            )
            for d in found
        ]

    def detect(
        self, image_rgb: NDArray[Any], upsample: int = 0, min_face_px: float = 0
    ) -> list[tuple[int, int, int, int, float]]:
        """Detect faces.

        Args:
            image_rgb: uint8 [H,W,3] RGB (or [H,W] grayscale; other dtypes are clipped to
                0..255).
            upsample: like dlib's ``upsample_num_times``; the image is enlarged 2x per step
                (bilinear; *not* bit-identical to dlib's pyramid_up) and boxes scaled back.
            min_face_px: this call's ``min_face_size``, in ``image_rgb``'s pixels (0: the
                detector's own).
        Returns:
            list of (left, top, right, bottom, score): dlib's inclusive integer corners in
            image pixels, sorted by descending score (dlib's order).
        """
        img = np.asarray(image_rgb)
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        if img.dtype != np.uint8:
            img = np.clip(img, 0, 255).astype(np.uint8)
        factor = 2**upsample
        if upsample:
            size = (img.shape[1] * factor, img.shape[0] * factor)
            img = np.asarray(Image.fromarray(img).resize(size, Image.Resampling.BILINEAR))
        dets = self.raw_detections(img, min_face_px * factor or None)
        if factor == 1:
            return [d.as_tuple() for d in dets]
        return [
            (
                round(d.left / factor),
                round(d.top / factor),
                round(d.right / factor),
                round(d.bottom / factor),
                d.score,
            )
            for d in dets
        ]
