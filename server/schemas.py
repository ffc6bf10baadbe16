"""The HTTP schema of the recognition service (``/v1``), shared with the typed client.

Only pydantic is imported here so that the edge process can use these models without the
server's dependencies. Coordinates are pixels of the decoded (EXIF-rotated) image; distances are
Euclidean distances between 128-D embeddings.
"""

from __future__ import annotations

from datetime import datetime
from typing import Literal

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
    detection_score: float = Field(
        description="Detector score, on the scale of detected_by's detector: MMOD's confidence "
        "or HOG's score (both > 0; higher is a clearer face)."
    )
    face_px: int = Field(
        default=0,
        description="The box's shorter side in pixels (what min_face_px bounds): a quality "
        "hint, faces below ~80 px carry fewer details for the embedding (0: a server that does "
        "not report it).",
    )
    detected_by: Literal["mmod", "hog"] = Field(
        default="mmod",
        description="The detector that found the face: mmod (dlib's CNN) or hog (dlib's HOG, "
        "e.g. the faces below MMOD's window).",
    )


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
        description="The nearest other identity of a recognised face; null when the face is "
        "unknown (an unknown face names nobody) or fewer than two identities are enrolled."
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


class IdentityPage(BaseModel):
    """One page of the gallery, in enrolment order ((created_at, id)); docs/api.md, Paging."""

    identities: list[Identity]
    next_cursor: str | None = Field(
        description="Pass as ``cursor`` for the next page; null after the last page."
    )
    total: int = Field(description="Identities in the gallery now (a kept total, not a scan).")


class HealthResponse(BaseModel):
    status: str


class AccessResponse(BaseModel):
    """``GET /v1/access/recognize``: the key presented may recognize (identify, detect)."""

    key: str = Field(description="The key's name (as `activeface keys list` shows it).")
    scope: str = Field(description="The key's scope: recognize or admin.")


class UploadLimits(BaseModel):
    """What one uploaded image may be; clients scale and encode their images to fit."""

    max_body_bytes: int = Field(description="Request body limit (413 above it).")
    max_pixels: int = Field(description="Pixels of one image (413 above it).")
    detect_max_pixels: int = Field(
        description="Detection sees at most this many pixels: sending more costs bandwidth "
        "and finds no smaller faces than a copy scaled to it."
    )


class ReadyResponse(BaseModel):
    status: str
    model: str
    detector: str
    backend: str
    identities: int
    limits: UploadLimits


_DRONE_ID = r"^[A-Za-z0-9_.-]{1,64}$"


class TelemetryCommand(BaseModel):
    """One command the edge sent: what the policy chose for a frame and how long it took."""

    stamp_s: float = Field(ge=0, description="When the command left, s since the Unix epoch.")
    frame_id: int = Field(ge=0)
    action: str = Field(max_length=32)
    policy_ms: float = Field(ge=0, le=1e6, description="Controller time for the frame.")
    frame_to_cmd_ms: float = Field(ge=0, le=1e6, description="Frame arrival to command sent.")


class TelemetryRecognition(BaseModel):
    """One recognition the edge asked for (on a *stay*)."""

    stamp_s: float = Field(ge=0)
    frame_id: int = Field(ge=0)
    identity: str | None = Field(default=None, max_length=200)
    confidence: float = Field(ge=0, le=1)
    round_trip_ms: float = Field(ge=0, le=1e7, description="Hires query + HTTP identify.")
    error: str | None = Field(default=None, max_length=500)


class TelemetryBatch(BaseModel):
    """What an edge process posts to ``/v1/telemetry`` every half second or so."""

    drone: str = Field(pattern=_DRONE_ID)
    commands: list[TelemetryCommand] = Field(default_factory=list, max_length=5000)
    recognitions: list[TelemetryRecognition] = Field(default_factory=list, max_length=500)
    frame_jpeg_b64: str | None = Field(
        default=None,
        max_length=2_000_000,
        description="The latest policy-camera frame, base64 JPEG (shown on the dashboard).",
    )
    frame_id: int | None = Field(default=None, ge=0, description="The id of that frame.")


class TelemetrySeries(BaseModel):
    """A series of the dashboard: parallel lists of times (s since the epoch) and values."""

    stamp_s: list[float]
    value: list[float]


class TelemetrySnapshot(BaseModel):
    """Everything the dashboard shows, newer than the ``after`` sequence number asked for."""

    seq: int = Field(description="Pass as `after` to get only what is newer.")
    series: dict[str, TelemetrySeries] = Field(
        description="policy_ms, frame_to_cmd_ms, recognition_ms and server_<stage>_ms series."
    )
    drones: dict[str, int] = Field(description="Commands received per drone.")
    last_action: str | None
    last_recognition: TelemetryRecognition | None
    frame_seq: int | None = Field(description="Changes when a new camera frame is available.")
