"""The recognition server's one settings object (``ACTIVEFACE_*`` environment, then CLI flags)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from activeface.config import cli
from activeface.decision import (
    DEFAULT_CUTOFF_DISTANCE,
    SIMULATED_CUTOFF_DISTANCE,
    SIMULATED_DETECTOR,
    SIMULATED_UPSAMPLE,
)
from activeface.paths import default_cache_dir, default_data_dir

#: What a gallery URL starts with (open_store in server/gallery/gallery.py reads the rest).
GALLERY_URL_PATTERN = r"^sqlite:///.|^postgres(ql)?://"

BackendName = Literal["onnx", "dlib"]
DetectorName = Literal["mmod", "hog", "hog+mmod"]
PeopleKind = Literal["real", "simulated"]


class ServerSettings(BaseSettings):
    """Settings of ``activeface server``; every field is also ``ACTIVEFACE_<FIELD>`` in the env."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    host: str = Field(default="127.0.0.1", description="Bind address.")
    port: int = Field(default=8000, ge=0, le=65535, description="Port.")
    data_dir: Path = Field(
        default_factory=default_data_dir, description="Gallery (SQLite) and key file directory."
    )
    api_key: SecretStr | None = Field(
        default=None,
        description="One admin key; when unset, data_dir/api_key is (generated there when the "
        "keys file has no admin key).",
    )
    keys_file: Path | None = Field(
        default=None,
        description="The scoped keys (hashed; docs/api.md, Keys), re-read when it changes; "
        "default data_dir/keys.json.",
    )
    dashboard_link_ttl_s: int = Field(
        default=300, gt=0, le=86_400, description="A dashboard link token expires after this."
    )
    dashboard_session_ttl_s: int = Field(
        default=12 * 3600,
        gt=0,
        le=30 * 86_400,
        description="The dashboard's session cookie expires after this.",
    )
    cookie_secure: bool = Field(
        default=False,
        description="Mark the dashboard cookie Secure (set it behind a TLS load balancer; "
        "requests that arrive over https get it anyway).",
    )
    gallery: str = Field(
        default="",
        pattern=f"^$|{GALLERY_URL_PATTERN}",
        description="Where the gallery is kept: sqlite:///PATH (one server process; "
        "sqlite:////var/lib/g.sqlite3 is absolute) or "
        "postgresql://user:password@host:port/dbname (shared by replicas, docs/gallery.md); "
        "empty: sqlite:///<data_dir>/gallery.sqlite3.",
    )
    gallery_index: Literal["auto", "exact", "hnsw"] = Field(
        default="auto",
        description="The gallery's index per model: auto (exact up to 50,000 embeddings, HNSW "
        "above), exact or hnsw; HNSW indexes are saved beside a SQLite gallery or in data_dir "
        "and loaded at start (docs/gallery.md).",
    )
    gallery_pool_size: int = Field(
        default=8,
        ge=1,
        le=100,
        description="PostgreSQL gallery: connections this process keeps for reads and writes.",
    )
    telemetry_keep_s: float = Field(
        default=600.0,
        gt=0,
        le=86_400,
        description="PostgreSQL gallery: the replicas' shared telemetry keeps this many seconds.",
    )
    telemetry_rows_per_drone: int = Field(
        default=1_200,
        ge=1,
        le=100_000,
        description="PostgreSQL gallery: shared telemetry batches kept per drone (an edge posts "
        "about two a second).",
    )
    cache_dir: Path = Field(
        default_factory=default_cache_dir,
        description="Converted ONNX models live in cache_dir/models.",
    )
    people: PeopleKind = Field(
        default="real",
        description="simulated: defaults for rendered MakeHuman people (cut-off "
        f"{SIMULATED_CUTOFF_DISTANCE}, detector {SIMULATED_DETECTOR}, upsample "
        f"{SIMULATED_UPSAMPLE}); fields set explicitly still win.",
    )
    backend: BackendName = Field(
        default="onnx",
        description="onnx: dlib's networks converted to ONNX (same numbers, faster); dlib-bin.",
    )
    onnx_threads: int = Field(
        default=0, ge=0, description="ONNX Runtime intra-op threads; 0 lets ORT use every core."
    )
    onnx_providers: list[str] = Field(
        default_factory=list,
        description="ONNX Runtime execution providers in order of preference (repeat the flag); "
        "empty picks TensorRT, CUDA, CPU from those installed.",
        json_schema_extra=cli(aliases=["--onnx-provider"], repeat=True, metavar="PROVIDER"),
    )
    min_face_px: int = Field(
        default=0,
        ge=0,
        description="The smallest face searched for (pixels of the detection copy): the "
        "detectors skip the pyramid levels that only find smaller faces; below MMOD's 80 px "
        "window (mmod, 80 / 2**upsample) dlib's HOG upsampled once finds the faces from 40 px "
        "(40: docs/models.md, Detector settings); 0: every detector's own range, every level "
        "(the default until the 40 px band costs what #33 allows).",
    )
    max_face_px: int = Field(
        default=0,
        ge=0,
        description="onnx MMOD: skip pyramid levels that only find faces larger than this "
        "(pixels); 0 keeps every level.",
    )
    max_faces: int = Field(
        default=16,
        ge=1,
        le=256,
        description="Faces identified or detected per request at most, the largest first (a "
        "crowd costs at most this many embeddings); a request's max_faces may ask for fewer.",
    )
    detector: DetectorName = Field(
        default="mmod",
        description="mmod: dlib's CNN face detector; hog: dlib's HOG detector; hog+mmod: HOG, "
        "and MMOD only on images where HOG finds no face (HOG's speed, MMOD's recall).",
    )
    upsample: int = Field(
        default=0, ge=0, le=2, description="Times the image is upsampled before detection."
    )
    cutoff_distance: float = Field(
        default=DEFAULT_CUTOFF_DISTANCE,
        gt=0.0,
        description="Cut-off a of eq. 3-4: a face is that identity when d < a.",
    )
    max_body_bytes: int = Field(
        default=10 * 1024 * 1024, gt=0, description="Request bodies larger than this get 413."
    )
    max_pixels: int = Field(default=40_000_000, gt=0, description="Decompression-bomb guard.")
    detect_max_pixels: int = Field(
        default=1920 * 1080,
        ge=64 * 64,
        description="Detection runs on a copy scaled down to at most this many pixels (memory "
        "and time grow with them); in a larger image the smallest face found is min_face_px "
        "times sqrt(pixels / this). Landmarks and embeddings use the original pixels.",
    )
    max_inflight_pixels: int = Field(
        default=2 * 1920 * 1080,
        gt=0,
        description="Detection pixels of the images processed at once; more images wait in a "
        "queue (an image larger than this runs alone).",
    )
    max_queued_images: int = Field(
        default=16, ge=0, description="Requests waiting to be processed; more get 503."
    )
    queue_timeout_s: float = Field(
        default=30.0, gt=0, le=600, description="A request waiting longer gets 503."
    )
    max_header_bytes: int = Field(
        default=64 * 1024,
        ge=1024,
        le=16 * 1024 * 1024,
        description="Request line and headers larger than this get 431.",
    )
    header_timeout_s: float = Field(
        default=10.0,
        gt=0,
        le=600,
        description="A connection that has not sent a request's headers within this (from its "
        "first byte, or from opening) gets 408 and is closed.",
    )
    body_timeout_s: float = Field(
        default=60.0,
        gt=0,
        le=3600,
        description="A request body not received in full within this gets 408 and is closed.",
    )
    shutdown_timeout_s: int = Field(
        default=10,
        gt=0,
        le=300,
        description="On SIGTERM, requests still open after this (e.g. telemetry streams) are "
        "cancelled and the process exits.",
    )
    keep_alive_timeout_s: int = Field(
        default=5, gt=0, le=300, description="Idle keep-alive connections are closed after this."
    )
    cors_origins: list[str] = Field(
        default_factory=list, description="Origins allowed by CORS; empty means CORS is closed."
    )
    log_level: Literal["debug", "info", "warning", "error"] = Field(
        default="info", description="uvicorn's log level."
    )

    @property
    def gallery_url(self) -> str:
        """The gallery's URL: ``gallery``, else the SQLite file in the data dir."""
        return self.gallery or f"sqlite:///{(self.data_dir / 'gallery.sqlite3').absolute()}"

    @property
    def api_key_path(self) -> Path:
        return self.data_dir / "api_key"

    @property
    def keys_path(self) -> Path:
        return self.keys_file or self.data_dir / "keys.json"

    @model_validator(mode="after")
    def _simulated_defaults(self) -> ServerSettings:
        if self.people == "simulated":
            simulated: dict[str, object] = {
                "cutoff_distance": SIMULATED_CUTOFF_DISTANCE,
                "detector": SIMULATED_DETECTOR,
                "upsample": SIMULATED_UPSAMPLE,
            }
            for name, value in simulated.items():
                if name not in self.model_fields_set:
                    setattr(self, name, value)
        return self


class GalleryCopyOptions(BaseModel):
    """``activeface gallery copy``: one gallery store into another, empty one (docs/gallery.md)."""

    source: str = Field(
        pattern=GALLERY_URL_PATTERN,
        description="The gallery copied from: sqlite:///PATH or postgresql://USER@HOST/DB.",
    )
    target: str = Field(
        pattern=GALLERY_URL_PATTERN,
        description="The gallery copied into (it must hold no identities): sqlite:///PATH or "
        "postgresql://USER@HOST/DB.",
    )
    progress: bool = Field(default=True, description="Show a progress bar.")
