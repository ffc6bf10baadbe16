"""Face recognition pipeline: detect -> 5-point landmarks -> aligned chip -> 128-D embedding.

A backend supplies the three model stages (``detect``, ``landmarks``, ``embed``); the pipeline
around them (alignment, ordering, timing) is shared, so backends differ only in how they run the
networks. Images are RGB uint8 arrays of shape (height, width, 3).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Protocol

import dlib
import face_recognition_models
import numpy as np
from numpy.typing import NDArray

from activeface.server.imaging import RgbImage
from activeface.server.settings import DetectorName

#: Side of the aligned face chip in pixels and dlib's padding around the landmarks' face box.
CHIP_SIZE_PX = 150
CHIP_PADDING = 0.25

#: Id of the embedding space; stored with every gallery embedding. Backends that reproduce
#: dlib's ResNet numerically share it, so their galleries are interchangeable.
DLIB_RESNET_MODEL_ID = "dlib_face_recognition_resnet_model_v1"


@dataclass(frozen=True)
class Detection:
    """A face box in pixels (x1, y1 inclusive top-left; x2, y2 exclusive bottom-right)."""

    x1: int
    y1: int
    x2: int
    y2: int
    score: float

    @property
    def area_px(self) -> int:
        return max(0, self.x2 - self.x1) * max(0, self.y2 - self.y1)


Landmarks = NDArray[np.float32]
"""Five (x, y) landmarks in pixels, shape (5, 2), dlib's 5-point order."""

Embeddings = NDArray[np.float32]
"""Face embeddings, shape (n, 128)."""


class FaceBackend(Protocol):
    """The model stages a recognizer backend provides."""

    name: str
    model_id: str
    detector: str

    def detect(self, image: RgbImage) -> list[Detection]:
        """Face boxes in ``image``, any order."""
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


class DlibBackend:
    """dlib-bin running the pretrained models of the ``face-recognition-models`` package.

    dlib's network objects keep per-call state, so calls are serialised with a lock.
    """

    name = "dlib"
    model_id = DLIB_RESNET_MODEL_ID

    def __init__(self, detector: DetectorName = "mmod", upsample: int = 0) -> None:
        self.detector: str = detector
        self._upsample = upsample
        self._lock = threading.Lock()
        if detector == "mmod":
            self._mmod = dlib.cnn_face_detection_model_v1(
                face_recognition_models.cnn_face_detector_model_location()
            )
        else:
            self._hog = dlib.get_frontal_face_detector()
        self._shape_predictor = dlib.shape_predictor(
            face_recognition_models.pose_predictor_five_point_model_location()
        )
        self._resnet = dlib.face_recognition_model_v1(
            face_recognition_models.face_recognition_model_location()
        )

    def detect(self, image: RgbImage) -> list[Detection]:
        with self._lock:
            if self.detector == "mmod":
                found = self._mmod(image, self._upsample)
                boxes = [(d.rect, float(d.confidence)) for d in found]
            else:
                rects, scores, _ = self._hog.run(image, self._upsample, 0.0)
                boxes = list(zip(rects, (float(s) for s in scores), strict=True))
        return [
            Detection(r.left(), r.top(), r.right() + 1, r.bottom() + 1, score) for r, score in boxes
        ]

    def landmarks(self, image: RgbImage, detection: Detection) -> Landmarks:
        with self._lock:
            shape = self._shape_predictor(image, _to_dlib_rect(detection))
        return np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float32)

    def embed(self, chips: list[RgbImage]) -> Embeddings:
        if not chips:
            return np.zeros((0, 128), dtype=np.float32)
        with self._lock:
            vectors = self._resnet.compute_face_descriptor(chips)
        return np.array([np.asarray(v) for v in vectors], dtype=np.float32)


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


def clip_detection(detection: Detection, width: int, height: int) -> Detection:
    """The detection with its box clipped to the image (detectors may reach past the border)."""
    return Detection(
        max(0, detection.x1),
        max(0, detection.y1),
        min(width, detection.x2),
        min(height, detection.y2),
        detection.score,
    )


class Recognizer:
    """Runs a backend's stages over an image and times them."""

    def __init__(self, backend: FaceBackend) -> None:
        self.backend = backend

    def run(self, image: RgbImage, *, embed: bool = True) -> PipelineResult:
        height, width = image.shape[:2]
        start = time.perf_counter()
        detections = sorted(self.backend.detect(image), key=lambda d: d.area_px, reverse=True)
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


def create_backend(name: str, detector: DetectorName, upsample: int) -> FaceBackend:
    """The backend called ``name`` with its models loaded."""
    if name == "dlib":
        return DlibBackend(detector=detector, upsample=upsample)
    raise ValueError(f"unknown recognizer backend {name!r}")
