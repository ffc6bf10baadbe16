"""ONNX Runtime runners for dlib's face networks, plus numpy replicas of dlib's glue.

* :class:`ResnetEmbedder` -- 128-D face embeddings from aligned 150x150 chips.
* :class:`MmodDetector` -- dlib's CNN face detector (``cnn_face_detection_model_v1``).
* :func:`tiled_pyramid`, :func:`dlib_resize_bilinear`, :func:`scores_to_detections`,
  :func:`nms` -- numpy re-implementations of what dlib does around the detector network
  (public so they can be tested on their own); :func:`pyramid_layout` and
  :func:`pyramid_level_sizes` are re-exported from :mod:`activeface.server.mmod_pyramid`.

The runners take ONNX models made by :mod:`activeface.server.onnx_export` (converting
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
from activeface.server.mmod_pyramid import (
    Rect,
    clamp_level_range,
    levels_below_face_size,
    pyramid_layout,
    pyramid_level_sizes,
)
from activeface.server.onnx_export import (
    EMBEDDING_KIND,
    MmodMetadata,
    build_pyramid_model,
    read_metadata,
)

__all__ = [
    "MmodDetection",
    "MmodDetector",
    "OnnxModelSource",
    "ResnetEmbedder",
    "TiledPyramid",
    "create_session",
    "dlib_resize_bilinear",
    "nms",
    "normalize_rgb",
    "pyramid_layout",
    "pyramid_level_sizes",
    "scores_to_detections",
    "tiled_pyramid",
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
        model: a model from :func:`activeface.server.onnx_export.build_embedding_model`.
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
# dlib image pyramid (numpy re-implementation)
# ----------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------
# Output decoding and NMS (loss_mmod_::to_label)
# ----------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------
# Detector
# ----------------------------------------------------------------------------------------


_SHRINK_ARENA = ort.RunOptions()
_SHRINK_ARENA.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")


def _run_scores(session: ort.InferenceSession, rgb: NDArray[np.uint8]) -> NDArray[np.float32]:
    """The merged pyramid + detector graph on a uint8 [H,W,3] image -> [n_windows,H',W']."""
    # ONNX Runtime's arena otherwise keeps each cached session's peak (~0.4 GB per million
    # pixels) for good.
    large = rgb.shape[0] * rgb.shape[1] > LARGE_REQUEST_PIXELS
    out = session.run(
        ["scores"], {"rgb": np.ascontiguousarray(rgb)}, _SHRINK_ARENA if large else None
    )[0][0]
    return np.asarray(out, dtype=np.float32)


@dataclass(frozen=True)
class _MergedPyramid:
    """Pyramid + detector session for one image size and level range."""

    session: ort.InferenceSession
    rects: list[Rect]
    levels: list[int]


class MmodDetector:
    """dlib's CNN face detector on ONNX Runtime.  Thread-safe.

    Args:
        model: a model from :func:`activeface.server.onnx_export.build_detector_model`.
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
            s = _run_scores(merged.session, img)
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
            _run_scores(merged.session, small),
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
