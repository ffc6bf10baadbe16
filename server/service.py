"""What the routes do, without HTTP: decode, run the pipeline, match against the gallery."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from activeface.decision import confidence
from activeface.server import schemas
from activeface.server.errors import ApiError, EnrollmentRejected, InvalidParameter
from activeface.server.gallery.gallery import Gallery
from activeface.server.gallery.store import IdentityRecord
from activeface.server.imaging import decode_image, probe_image, size_within
from activeface.server.metrics import ServerMetrics
from activeface.server.names import validate_name
from activeface.server.recognizer import FaceObservation, PipelineResult, Recognizer
from activeface.server.settings import ServerSettings


@dataclass(frozen=True)
class UploadedImage:
    """One uploaded image: its bytes and a label for error messages (file name or index)."""

    data: bytes
    label: str


def _ms_since(start: float) -> float:
    return (time.perf_counter() - start) * 1000.0


@dataclass(frozen=True)
class FaceRequest:
    """What one identify or detect call asks of the detector (:meth:`Service.face_request`)."""

    min_face_px: int | None
    """The request's: faces whose box's shorter side is smaller are not returned (and the
    detector's levels that only find them are skipped). None: the server's detector as set
    (its ``--min-face-px`` is the smallest face searched for, with a level of slack, and filters
    nothing)."""
    max_faces: int
    """The largest this many faces are returned (and embedded)."""


def _detected(face: FaceObservation) -> schemas.DetectedFace:
    d = face.detection
    return schemas.DetectedFace(
        box=(d.x1, d.y1, d.x2, d.y2),
        landmarks=[(float(x), float(y)) for x, y in face.landmarks],
        detection_score=d.score,
        face_px=d.short_side_px,
        detected_by=d.detector,
    )


def to_identity(record: IdentityRecord) -> schemas.Identity:
    return schemas.Identity(
        id=record.id, name=record.name, num_images=record.num_images, created_at=record.created_at
    )


class RecognitionService:
    def __init__(
        self,
        settings: ServerSettings,
        recognizer: Recognizer,
        gallery: Gallery,
        metrics: ServerMetrics,
    ) -> None:
        self.settings = settings
        self.recognizer = recognizer
        self.gallery = gallery
        self.metrics = metrics
        self.refresh_gallery_metrics()

    @property
    def model_id(self) -> str:
        return self.recognizer.backend.model_id

    def refresh_gallery_metrics(self) -> None:
        self.metrics.gallery_identities.set(self.gallery.count())
        self.metrics.gallery_embeddings.set(self.gallery.embedding_count())

    def detection_pixels(self, data: bytes) -> int:
        """Pixels the detector will process for an image (its admission weight); refuses an
        undecodable or too large image from its header, before any waiting or decoding."""
        width, height = probe_image(data, self.settings.max_pixels)
        small_width, small_height = size_within(width, height, self.settings.detect_max_pixels)
        upsampled = 4 ** int(self.settings.upsample)  # each upsampling doubles both sides
        return int(small_width * small_height * upsampled)

    def enrollment_pixels(self, images: list[UploadedImage]) -> int:
        """:meth:`detection_pixels` of every image, errors naming the image."""
        total = 0
        for index, upload in enumerate(images):
            try:
                total += self.detection_pixels(upload.data)
            except ApiError as error:
                error.message = f"image {index} ({upload.label}): {error.message}"
                raise
        return total

    def face_request(self, min_face_px: int | None, max_faces: int | None) -> FaceRequest:
        """A request's ``min_face_px`` and ``max_faces``, the server's own where not given;
        422 ``invalid_parameter`` outside the server's bounds (checked before any work)."""
        floor_px, ceiling_px = self.settings.min_face_px, self.settings.max_face_px
        if min_face_px is not None and (
            min_face_px < floor_px or (ceiling_px and min_face_px > ceiling_px)
        ):
            bound = f"{floor_px}-{ceiling_px}" if ceiling_px else f"at least {floor_px}"
            raise InvalidParameter(f"min_face_px {min_face_px} is not within {bound} here")
        if max_faces is not None and max_faces > self.settings.max_faces:
            raise InvalidParameter(
                f"max_faces {max_faces} is more than this server's {self.settings.max_faces}"
            )
        return FaceRequest(
            min_face_px=min_face_px,
            max_faces=self.settings.max_faces if max_faces is None else max_faces,
        )

    def _faces(self, image: NDArray[np.uint8], request: FaceRequest, embed: bool) -> PipelineResult:
        """The pipeline on ``image`` within ``request``: faces of at least ``min_face_px`` (the
        shorter side of the box), the largest ``max_faces`` of them."""
        result = self.recognizer.run(
            image, embed=embed, min_face_px=request.min_face_px or 0, max_faces=request.max_faces
        )
        if request.min_face_px is None:
            return result
        # Largest first: a face below the size can only be among the last (the detector's one
        # level of slack), so dropping it after the cut keeps the largest ones.
        kept = [
            face for face in result.faces if face.detection.short_side_px >= request.min_face_px
        ]
        return replace(result, faces=kept)

    def identify(self, data: bytes, request: FaceRequest | None = None) -> schemas.IdentifyResponse:
        start = time.perf_counter()
        image = decode_image(data, self.settings.max_pixels)
        decode_ms = _ms_since(start)
        result = self._faces(image, request or self.face_request(None, None), embed=True)
        match_start = time.perf_counter()
        cutoff = self.settings.cutoff_distance
        faces: list[schemas.IdentifiedFace] = []
        for face in result.faces:
            assert face.embedding is not None
            match = self.gallery.match(face.embedding, self.model_id)
            accepted = match if match is not None and match.distance < cutoff else None
            # An unknown face names nobody: neither its nearest identity nor a runner-up, or
            # any face at all would tell who is enrolled.
            faces.append(
                schemas.IdentifiedFace(
                    **_detected(face).model_dump(),
                    identity=accepted.name if accepted else None,
                    identity_id=accepted.identity_id if accepted else None,
                    distance=match.distance if match else None,
                    confidence=confidence(match.distance, cutoff) if match else 0.0,
                    runner_up=(
                        schemas.RunnerUp(
                            identity=accepted.runner_up_name,
                            distance=accepted.runner_up_distance,
                        )
                        if accepted
                        and accepted.runner_up_name is not None
                        and accepted.runner_up_distance is not None
                        else None
                    ),
                )
            )
        match_ms = _ms_since(match_start)
        timing = schemas.IdentifyTiming(
            decode=decode_ms,
            detect=result.detect_ms,
            embed=result.embed_ms,
            match=match_ms,
            total=_ms_since(start),
        )
        self.metrics.observe_stages(timing.model_dump())
        height, width = image.shape[:2]
        return schemas.IdentifyResponse(
            faces=faces,
            image=schemas.ImageSize(width=width, height=height),
            model=self.model_id,
            detector=self.recognizer.backend.detector,
            cutoff_distance=cutoff,
            timing_ms=timing,
        )

    def detect(self, data: bytes, request: FaceRequest | None = None) -> schemas.DetectResponse:
        start = time.perf_counter()
        image = decode_image(data, self.settings.max_pixels)
        decode_ms = _ms_since(start)
        result = self._faces(image, request or self.face_request(None, None), embed=False)
        timing = schemas.DetectTiming(
            decode=decode_ms, detect=result.detect_ms, total=_ms_since(start)
        )
        self.metrics.observe_stages(timing.model_dump())
        height, width = image.shape[:2]
        return schemas.DetectResponse(
            faces=[_detected(face) for face in result.faces],
            image=schemas.ImageSize(width=width, height=height),
            detector=self.recognizer.backend.detector,
            timing_ms=timing,
        )

    def enrollment_embeddings(self, images: list[UploadedImage]) -> np.ndarray:
        """One embedding per image, shape (n, 128); 422 naming every image without exactly one face.

        Nothing is written here, so a rejected enrollment stores nothing.
        """
        if not images:
            raise EnrollmentRejected("an enrollment needs at least one image")
        rejected: list[dict[str, str | int | None]] = []
        embeddings: list[np.ndarray] = []
        for index, upload in enumerate(images):
            try:
                image = decode_image(upload.data, self.settings.max_pixels)
            except ApiError as error:
                error.message = f"image {index} ({upload.label}): {error.message}"
                raise
            faces = self.recognizer.run(image).faces
            if len(faces) != 1:
                reason = "no face found" if not faces else f"{len(faces)} faces found, expected 1"
                rejected.append({"index": index, "image": upload.label, "reason": reason})
                continue
            assert faces[0].embedding is not None
            embeddings.append(faces[0].embedding)
        if rejected:
            summary = "; ".join(
                f"image {r['index']} ({r['image']}): {r['reason']}" for r in rejected
            )
            raise EnrollmentRejected(
                f"every image must hold exactly one face: {summary}", details=rejected
            )
        return np.stack(embeddings).astype(np.float32)

    def enroll(self, name: str, images: list[UploadedImage]) -> schemas.Identity:
        validate_name(name)  # 422 before any model work
        embeddings = self.enrollment_embeddings(images)
        record = self.gallery.enroll(name, self.model_id, embeddings)
        self.refresh_gallery_metrics()
        return to_identity(record)

    def add_images(self, identity_id: str, images: list[UploadedImage]) -> schemas.Identity:
        self.gallery.get(identity_id)  # 404 before any model work
        embeddings = self.enrollment_embeddings(images)
        record = self.gallery.add_images(identity_id, self.model_id, embeddings)
        self.refresh_gallery_metrics()
        return to_identity(record)

    def delete(self, identity_id: str) -> None:
        self.gallery.delete(identity_id)
        self.refresh_gallery_metrics()
