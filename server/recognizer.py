"""Face recognition pipeline: detect -> 5-point landmarks -> aligned chip -> 128-D embedding.

A backend supplies the three model stages (``detect``, ``landmarks``, ``embed``); the pipeline
around them (alignment, ordering, timing) is shared, so backends differ only in how they run the
networks. Images are RGB uint8 arrays of shape (height, width, 3).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import dlib
import numpy as np
from numpy.typing import NDArray
from PIL import Image

from activeface.server import model_files
from activeface.server.imaging import RgbImage, detection_copy
from activeface.server.onnx.pyramid import levels_below_face_size
from activeface.server.settings import DetectorName, ServerSettings

#: Side of the aligned face chip in pixels and dlib's padding around the landmarks' face box.
CHIP_SIZE_PX = 150
CHIP_PADDING = 0.25

#: Images whose shorter side (after upsampling) is below this skip the MMOD network: it cannot
#: run on them (ONNX Runtime refuses sides up to 6 px, dlib-bin raises up to ~9 px and once
#: corrupted its heap), and its 80 px window finds no face there (the smallest image a face was
#: found in here was 70 px).
MMOD_MIN_SIDE_PX = 32

#: Id of the embedding space; stored with every gallery embedding. Backends that reproduce
#: dlib's ResNet numerically share it, so their galleries are interchangeable.
DLIB_RESNET_MODEL_ID = "dlib_face_recognition_resnet_model_v1"


#: The detector that found a face: its score's scale (MMOD's confidence, HOG's SVM margin).
FaceDetectorName = Literal["mmod", "hog"]


@dataclass(frozen=True)
class Detection:
    """A face box in pixels (x1, y1 inclusive top-left; x2, y2 exclusive bottom-right)."""

    x1: int
    y1: int
    x2: int
    y2: int
    score: float
    detector: FaceDetectorName
    """Which detector found the face: the scale of ``score``."""

    @property
    def area_px(self) -> int:
        return max(0, self.x2 - self.x1) * max(0, self.y2 - self.y1)

    @property
    def short_side_px(self) -> int:
        """The box's shorter side (px): the face size that ``min_face_px`` bounds."""
        return max(0, min(self.x2 - self.x1, self.y2 - self.y1))


Landmarks = NDArray[np.float32]
"""Five (x, y) landmarks in pixels, shape (5, 2), dlib's 5-point order."""

Embeddings = NDArray[np.float32]
"""Face embeddings, shape (n, 128)."""


class FaceBackend(Protocol):
    """The model stages a recognizer backend provides."""

    name: str
    model_id: str
    detector: str

    def detect(self, image: RgbImage, min_face_px: int = 0) -> list[Detection]:
        """Face boxes in ``image``, any order. ``min_face_px`` (px; 0: the backend's own) is the
        smallest face searched for (:meth:`_DlibStages.detect`): the work that only finds
        smaller faces is skipped, and below MMOD's window the HOG band is added."""
        ...

    def landmarks(self, image: RgbImage, detection: Detection) -> Landmarks:
        """The 5 landmarks of the face in ``detection``."""
        ...

    def embed(self, chips: list[RgbImage]) -> Embeddings:
        """Embeddings of aligned ``CHIP_SIZE_PX`` square chips, shape (len(chips), 128)."""
        ...


def _to_dlib_rect(detection: Detection) -> dlib.rectangle:
    # dlib rectangles are inclusive on both corners.
    return dlib.rectangle(detection.x1, detection.y1, detection.x2 - 1, detection.y2 - 1)


def _from_dlib_corners(
    left: int, top: int, right: int, bottom: int, score: float, detector: FaceDetectorName
) -> Detection:
    return Detection(left, top, right + 1, bottom + 1, score, detector)


#: dlib's frontal (HOG) face detector: its detection window (px) and pyramid (``pyramid_down<6>``:
#: each level is 5/6 of the one above).
HOG_WINDOW_PX = 80
HOG_PYRAMID_DOWN = 6

#: dlib's MMOD face detector's window (px): its top pyramid level finds faces from ~60-80 px of
#: the image it runs on (measured on the shipped photos: none at 50 px, half at 60, all at 70).
MMOD_WINDOW_PX = 80

#: With the HOG band on (``min_face_px`` below MMOD's window), MMOD skips its levels that only
#: find faces below this (px at the detector's scale; one level of slack is kept, so it searches
#: from its 115 px level, finding faces from ~95 px): HOG upsampled once already scans every
#: size, and MMOD's two top levels are half its cost. Measured in one run (CPU shared), 640x480:
#: MMOD alone 140 ms, MMOD + band 220 ms, MMOD from 96 px + band 193 ms, this 161 ms.
BAND_MMOD_MIN_FACE_PX = 120

#: The HOG band reports boxes scoring above this (dlib's ``adjust_threshold``; its own default
#: is 0): measured on the recall scenes (the shipped photos' faces of 40-80 px on 320x240 to
#: 1920x1080 backgrounds), the faces scored 0.63-1.5 and the only two boxes that were no face
#: 0.16 and 0.19, both on 1920x1080 images (the band scans 4x the pixels MMOD does).
HOG_BAND_MIN_SCORE = 0.3

#: A band (HOG) box whose intersection with an MMOD box is more than this share of the smaller
#: of the two boxes is that MMOD face found again, and dropped.
SAME_FACE_COVER = 0.5


def hog_levels_skipped(min_face_px: int, upsample: int) -> int:
    """Top pyramid levels (of the image upsampled ``upsample`` times) that only find faces
    smaller than ``min_face_px``, less one level of slack (the rule MMOD prunes by)."""
    return levels_below_face_size(HOG_WINDOW_PX, HOG_PYRAMID_DOWN, min_face_px * 2**upsample)


def _same_face(a: Detection, b: Detection) -> bool:
    inter_w = min(a.x2, b.x2) - max(a.x1, b.x1)
    inter_h = min(a.y2, b.y2) - max(a.y1, b.y1)
    if inter_w <= 0 or inter_h <= 0:
        return False
    return inter_w * inter_h > SAME_FACE_COVER * min(a.area_px, b.area_px)


MmodCall = Callable[[RgbImage, float], list[Detection]]
"""A backend's MMOD network on an image, skipping the levels below a face size (px; 0: none)."""


class _DlibStages:
    """The dlib parts every backend shares: the 5-point landmarks and dlib's HOG detector, and
    the rule that picks the detectors' work from the smallest face size searched for.

    ``min_face_px`` (px; 0: none) is the backend's smallest face size, used by calls that do
    not give their own. dlib's objects keep per-call scratch state, so each call holds the lock.
    """

    def __init__(self, upsample: int, min_face_px: int = 0) -> None:
        self._upsample = upsample
        self._min_face_px = min_face_px
        self._lock = threading.Lock()
        self._hog = dlib.get_frontal_face_detector()
        self._shape_predictor = dlib.shape_predictor(str(model_files.five_point_dat()))

    def detect(
        self, image: RgbImage, detector: str, detect_mmod: MmodCall, min_face_px: int = 0
    ) -> list[Detection]:
        """Run ``detector`` ("hog", "mmod" or "hog+mmod") for faces from ``min_face_px`` (px;
        0: the backend's own). Both detectors skip the pyramid levels that only find smaller
        faces. "mmod" below MMOD's window (80 px / 2**upsample) adds the HOG band
        (:meth:`_mmod_and_hog_band`); 0 throughout keeps every detector's own range."""
        floor_px = min_face_px or self._min_face_px
        if detector == "mmod":
            if 0 < floor_px < MMOD_WINDOW_PX / 2**self._upsample:
                return self._mmod_and_hog_band(image, detect_mmod, floor_px)
            return self._mmod_if_large_enough(image, detect_mmod, floor_px)
        found = self.detect_hog(image, floor_px)
        if found or detector == "hog":
            return found
        return self._mmod_if_large_enough(image, detect_mmod, floor_px)

    def _mmod_if_large_enough(
        self, image: RgbImage, detect_mmod: MmodCall, min_face_px: float
    ) -> list[Detection]:
        if min(image.shape[:2]) * 2**self._upsample < MMOD_MIN_SIDE_PX:
            return []
        return detect_mmod(image, min_face_px)

    def _mmod_and_hog_band(
        self, image: RgbImage, detect_mmod: MmodCall, min_face_px: int
    ) -> list[Detection]:
        """MMOD from :data:`BAND_MMOD_MIN_FACE_PX`, and dlib's HOG on the grey image upsampled
        once more than MMOD's (its 80 px window: faces from 40 px / 2**upsample, every size
        above), from its first level that finds ``min_face_px``; the HOG boxes of faces MMOD
        found are dropped. Grey: 25 % cheaper than RGB, the same recall on the shipped photos
        (measured: 40-80 px faces on 320x240-1920x1080 backgrounds, 48/48 either way)."""
        mmod_floor_px = max(min_face_px, BAND_MMOD_MIN_FACE_PX / 2**self._upsample)
        mmod = self._mmod_if_large_enough(image, detect_mmod, mmod_floor_px)
        band_upsample = self._upsample + 1
        skipped = hog_levels_skipped(min_face_px, band_upsample)
        ratio = HOG_PYRAMID_DOWN / (HOG_PYRAMID_DOWN - 1)
        grey = np.asarray(Image.fromarray(image).convert("L"))
        band = self._hog_resized(grey, 2**band_upsample / ratio**skipped, HOG_BAND_MIN_SCORE)
        return mmod + [face for face in band if not any(_same_face(face, m) for m in mmod)]

    def detect_hog(self, image: RgbImage, min_face_px: int = 0) -> list[Detection]:
        """dlib's HOG detector, upsampled ``upsample`` times. With ``min_face_px``, the image
        goes straight to the first pyramid level that can find a face of that size (one level
        of slack below it, as MMOD prunes): the same level scales, resampled directly, so
        boxes agree statistically, not bit for bit, with the unpruned search."""
        skipped = hog_levels_skipped(min_face_px, self._upsample)
        if skipped == 0:
            with self._lock:
                rects, scores, _ = self._hog.run(image, self._upsample, 0.0)
            return self._hog_boxes(rects, scores, 1.0)
        ratio = HOG_PYRAMID_DOWN / (HOG_PYRAMID_DOWN - 1)
        return self._hog_resized(image, 2**self._upsample / ratio**skipped)

    def _hog_resized(
        self, image: NDArray[np.uint8], scale: float, min_score: float = 0.0
    ) -> list[Detection]:
        """HOG on ``image`` (RGB (H, W, 3) or grey (H, W)) resized by ``scale`` (bilinear),
        every level of that image's pyramid, boxes scoring above ``min_score``; boxes in
        ``image``'s pixels."""
        height, width = image.shape[:2]
        size = (round(width * scale), round(height * scale))
        if min(size) < HOG_WINDOW_PX:  # no window fits: nothing to find at these scales
            return []
        level = np.asarray(Image.fromarray(image).resize(size, Image.Resampling.BILINEAR))
        with self._lock:
            rects, scores, _ = self._hog.run(level, 0, min_score)
        return self._hog_boxes(rects, scores, scale)

    @staticmethod
    def _hog_boxes(rects: dlib.rectangles, scores: list[float], scale: float) -> list[Detection]:
        """dlib's boxes on an image ``scale`` times the size of the one asked about, in its px."""
        return [
            _from_dlib_corners(
                round(r.left() / scale),
                round(r.top() / scale),
                round((r.right() + 1) / scale) - 1,
                round((r.bottom() + 1) / scale) - 1,
                float(score),
                "hog",
            )
            for r, score in zip(rects, scores, strict=True)
        ]

    def landmarks(self, image: RgbImage, detection: Detection) -> Landmarks:
        with self._lock:
            shape = self._shape_predictor(image, _to_dlib_rect(detection))
        return np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float32)


class DlibBackend:
    """dlib-bin running the pretrained models of the ``face-recognition-models`` package.

    ``min_face_px`` (px; 0: the detectors' own ranges) is the smallest face searched for by
    calls that do not give their own (:meth:`_DlibStages.detect`)."""

    name = "dlib"
    model_id = DLIB_RESNET_MODEL_ID

    def __init__(
        self, detector: DetectorName = "mmod", upsample: int = 0, min_face_px: int = 0
    ) -> None:
        self.detector: str = detector
        self._upsample = upsample
        self._shared = _DlibStages(upsample, min_face_px)
        self._lock = threading.Lock()
        self._mmod = (
            dlib.cnn_face_detection_model_v1(str(model_files.mmod_dat()))
            if detector != "hog"
            else None
        )
        self._resnet = dlib.face_recognition_model_v1(str(model_files.resnet_dat()))

    def detect(self, image: RgbImage, min_face_px: int = 0) -> list[Detection]:
        return self._shared.detect(image, self.detector, self._detect_mmod, min_face_px)

    def _detect_mmod(self, image: RgbImage, min_face_px: float) -> list[Detection]:
        # dlib's own MMOD cannot skip pyramid levels: it searches every one (same faces, slower).
        assert self._mmod is not None
        with self._lock:
            found = self._mmod(image, self._upsample)
        return [
            _from_dlib_corners(
                d.rect.left(),
                d.rect.top(),
                d.rect.right(),
                d.rect.bottom(),
                float(d.confidence),
                "mmod",
            )
            for d in found
        ]

    def landmarks(self, image: RgbImage, detection: Detection) -> Landmarks:
        return self._shared.landmarks(image, detection)

    def embed(self, chips: list[RgbImage]) -> Embeddings:
        if not chips:
            return np.zeros((0, 128), dtype=np.float32)
        with self._lock:
            vectors = self._resnet.compute_face_descriptor(chips)
        return np.array([np.asarray(v) for v in vectors], dtype=np.float32)


class OnnxBackend:
    """dlib's MMOD detector and ResNet embedding converted to ONNX, run by ONNX Runtime.

    Numerically the same networks as :class:`DlibBackend` (see docs/benchmarks.md for the
    parity checks), so both share one ``model_id``. Landmarks (a regression-tree ensemble, ~1 ms)
    and the HOG detector stay dlib's. ``min_face_px`` (px; 0: the detectors' own ranges) is the
    smallest face searched for by calls that do not give their own (:meth:`_DlibStages.detect`);
    ``max_face_px`` (0: off) skips MMOD's levels that only find larger faces.
    """

    name = "onnx"
    model_id = DLIB_RESNET_MODEL_ID

    def __init__(
        self,
        model_paths: dict[str, Path],
        *,
        detector: DetectorName = "mmod",
        upsample: int = 0,
        threads: int = 0,
        providers: list[str] | None = None,
        min_face_px: int = 0,
        max_face_px: int = 0,
    ) -> None:
        from activeface.server.onnx.runtime import MmodDetector, ResnetEmbedder

        self.detector: str = detector
        self._upsample = upsample
        self._shared = _DlibStages(upsample, min_face_px)
        chosen = providers or default_providers()
        self._embedder = ResnetEmbedder(model_paths["resnet"], threads, chosen)
        self._mmod = (
            MmodDetector(
                model_paths["mmod"],
                threads,
                chosen,
                max_face_size=max_face_px or None,
            )
            if detector != "hog"
            else None
        )

    def detect(self, image: RgbImage, min_face_px: int = 0) -> list[Detection]:
        return self._shared.detect(image, self.detector, self._detect_mmod, min_face_px)

    def _detect_mmod(self, image: RgbImage, min_face_px: float) -> list[Detection]:
        assert self._mmod is not None
        return [
            _from_dlib_corners(*corners_and_score, "mmod")
            for corners_and_score in self._mmod.detect(image, self._upsample, min_face_px)
        ]

    def landmarks(self, image: RgbImage, detection: Detection) -> Landmarks:
        return self._shared.landmarks(image, detection)

    def embed(self, chips: list[RgbImage]) -> Embeddings:
        if not chips:
            return np.zeros((0, 128), dtype=np.float32)
        return self._embedder.embed(np.stack(chips)).astype(np.float32)


def default_providers() -> list[str]:
    """The fastest installed ONNX Runtime execution providers, CPU last."""
    import onnxruntime

    preferred = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    available = set(onnxruntime.get_available_providers())
    return [p for p in preferred if p in available] or ["CPUExecutionProvider"]


def align_chip(image: RgbImage, detection: Detection, landmarks: Landmarks) -> RgbImage:
    """dlib's face alignment: a ``CHIP_SIZE_PX`` square chip, the eyes and nose at fixed places."""
    parts = dlib.points([dlib.point(round(float(x)), round(float(y))) for x, y in landmarks])
    shape = dlib.full_object_detection(_to_dlib_rect(detection), parts)
    chip = dlib.get_face_chip(image, shape, CHIP_SIZE_PX, CHIP_PADDING)
    return np.ascontiguousarray(chip, dtype=np.uint8)


@dataclass(frozen=True)
class FaceObservation:
    detection: Detection
    landmarks: Landmarks
    embedding: NDArray[np.float32] | None
    """Shape (128,); None when the pipeline ran without the embedding stage."""


@dataclass(frozen=True)
class PipelineResult:
    faces: list[FaceObservation]
    """Largest face first."""
    detect_ms: float
    embed_ms: float


def _scaled(detection: Detection, scale: float) -> Detection:
    """A detection on a downscaled copy, in the original image's pixels."""
    return dataclasses.replace(
        detection,
        x1=math.floor(detection.x1 * scale),
        y1=math.floor(detection.y1 * scale),
        x2=math.ceil(detection.x2 * scale),
        y2=math.ceil(detection.y2 * scale),
    )


def clip_detection(detection: Detection, width: int, height: int) -> Detection:
    """The detection with its box clipped to the image (detectors may reach past the border)."""
    return dataclasses.replace(
        detection,
        x1=max(0, detection.x1),
        y1=max(0, detection.y1),
        x2=min(width, detection.x2),
        y2=min(height, detection.y2),
    )


class Recognizer:
    """Runs a backend's stages over an image and times them.

    Safe to call from several threads: backends serialise what is not thread-safe themselves
    (measured: serialising whole runs lowers throughput on 2 cores, see docs/benchmarks.md).
    """

    def __init__(self, backend: FaceBackend, detect_max_pixels: int | None = None) -> None:
        self.backend = backend
        self.detect_max_pixels = detect_max_pixels

    def run(
        self,
        image: RgbImage,
        *,
        embed: bool = True,
        min_face_px: int = 0,
        max_faces: int | None = None,
    ) -> PipelineResult:
        """Detect, align and embed the faces of ``image``; ``min_face_px``: the backend's speed
        hint (see :meth:`FaceBackend.detect`); ``max_faces``: only the largest this many are
        aligned and embedded (a crowd's cost bounded).

        Detection runs on a copy of at most ``detect_max_pixels`` pixels (its memory and time
        grow with the pixels); landmarks and chips come from the original pixels."""
        height, width = image.shape[:2]
        start = time.perf_counter()
        working = image
        if self.detect_max_pixels is not None:
            working = detection_copy(image, self.detect_max_pixels)
        scale = width / working.shape[1]  # original px per working px (>= 1)
        found = self.backend.detect(working, math.floor(min_face_px / scale))
        if working is not image:
            found = [_scaled(d, scale) for d in found]
            del working
        detections = sorted(found, key=lambda d: d.area_px, reverse=True)[:max_faces]
        landmarks = [self.backend.landmarks(image, d) for d in detections]
        detect_done = time.perf_counter()
        embeddings: list[NDArray[np.float32] | None] = [None] * len(detections)
        if embed and detections:
            chips = [align_chip(image, d, lm) for d, lm in zip(detections, landmarks, strict=True)]
            embeddings = list(self.backend.embed(chips))
        embed_done = time.perf_counter()
        faces = [
            FaceObservation(clip_detection(d, width, height), lm, e)
            for d, lm, e in zip(detections, landmarks, embeddings, strict=True)
        ]
        return PipelineResult(
            faces=faces,
            detect_ms=(detect_done - start) * 1000.0,
            embed_ms=(embed_done - detect_done) * 1000.0,
        )


def create_backend(settings: ServerSettings) -> FaceBackend:
    """The backend the settings name, with its models loaded (converted first if needed)."""
    if settings.backend == "dlib":
        return DlibBackend(
            detector=settings.detector,
            upsample=settings.upsample,
            min_face_px=settings.min_face_px,
        )
    from activeface.server.onnx.model_cache import ensure_models

    return OnnxBackend(
        ensure_models(settings.cache_dir),
        detector=settings.detector,
        upsample=settings.upsample,
        threads=settings.onnx_threads,
        providers=settings.onnx_providers or None,
        min_face_px=settings.min_face_px,
        max_face_px=settings.max_face_px,
    )
