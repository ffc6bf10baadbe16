"""The HTTP schema of the recognition service (``/v1``), shared with the typed client.

Only pydantic is imported here so that the edge process can use these models without the
server's dependencies. Coordinates are pixels of the decoded (EXIF-rotated) image; distances are
Euclidean distances between 128-D embeddings.
"""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field


class ErrorDetail(BaseModel):
    code: str = Field(description="Stable machine-readable code, e.g. 'image_too_large'.")
    message: str = Field(description="Human-readable explanation.")
    details: list[dict[str, str | int | None]] | None = Field(
        default=None, description="Per-item reasons, e.g. which enrollment image was rejected."
    )


class ErrorResponse(BaseModel):
    """Body of every 4xx/5xx response."""

    error: ErrorDetail


class ImageSize(BaseModel):
    width: int
    height: int


class DetectedFace(BaseModel):
    box: tuple[int, int, int, int] = Field(
        description="[x1, y1, x2, y2] in pixels, clipped to the image."
    )
    landmarks: list[tuple[float, float]] = Field(
        description="The 5 landmarks [[x, y], ...]: eye corners (2 per eye) and the nose base."
    )
    detection_score: float = Field(description="Detector score (MMOD confidence or HOG score).")


class RunnerUp(BaseModel):
    identity: str
    distance: float


class IdentifiedFace(DetectedFace):
    identity: str | None = Field(description="Name of the matched identity, null when unknown.")
    identity_id: str | None = Field(default=None, description="Id of the matched identity.")
    distance: float | None = Field(
        description="Distance to the nearest enrolled identity; null when the gallery is empty."
    )
    confidence: float = Field(ge=0.0, le=1.0, description="1 - d/a when d < a, else 0 (eq. 4).")
    runner_up: RunnerUp | None = Field(
        description="The nearest other identity, null when fewer than two are enrolled."
    )


class IdentifyTiming(BaseModel):
    """Stage latencies in milliseconds: detect includes landmarks, embed includes alignment."""

    decode: float
    detect: float
    embed: float
    match: float
    total: float


class DetectTiming(BaseModel):
    decode: float
    detect: float
    total: float


class IdentifyResponse(BaseModel):
    faces: list[IdentifiedFace] = Field(description="Largest face first; empty when none.")
    image: ImageSize
    model: str = Field(description="Embedding model id; galleries only match within one model.")
    detector: str
    cutoff_distance: float
    timing_ms: IdentifyTiming


class DetectResponse(BaseModel):
    faces: list[DetectedFace]
    image: ImageSize
    detector: str
    timing_ms: DetectTiming


class Identity(BaseModel):
    id: str
    name: str
    num_images: int = Field(description="Enrolled images (embeddings) of this identity.")
    created_at: datetime


class HealthResponse(BaseModel):
    status: str


class ReadyResponse(BaseModel):
    status: str
    model: str
    detector: str
    backend: str
    identities: int
