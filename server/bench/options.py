"""Options of the service's benchmarks (``activeface bench server|load|memory|recognizer|gallery``)
and of ``activeface models convert``. Nothing heavy is imported here: the command line is built
from these models. The recognizer settings a benchmark hands on to the server it starts are
:class:`~activeface.server.settings.ServerSettings` fields (``RECOGNIZER_FIELDS``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, Field, SecretStr, model_validator

from activeface.config import SERVER_URL_PATTERN, JsonOutput, cli, parse_size


class _StartsServer(JsonOutput):
    """A benchmark that starts an ``activeface server`` (unless told a URL)."""

    server_args: tuple[str, ...] = Field(
        default=(),
        description="Flags of the server started (the recognizer flags given).",
        json_schema_extra=cli(internal=True),
    )


#: A benchmark image's side (px): room for the face, within what the server accepts.
ImageSidePx = Annotated[int, Field(ge=64, le=8192)]


class ServerBenchOptions(_StartsServer):
    """``activeface bench server``: /v1/identify on an image (640x480) with one face."""

    size: tuple[ImageSidePx, ImageSidePx] = Field(
        default=(640, 480),
        description="The image's width and height in pixels (1024x768: the edge's recognition "
        "frame); the face fills its height.",
        json_schema_extra=cli(parse=parse_size, metavar="WxH"),
    )

    requests: int = Field(default=20, ge=1, description="Sequential requests (p50/p99).")
    concurrency: int = Field(default=4, ge=1, description="Concurrent clients for rps.")
    concurrent_requests: int = Field(
        default=60, ge=1, description="Requests sent by the concurrent clients in all."
    )


class LoadBenchOptions(_StartsServer):
    """``activeface bench load``: many clients identify and read the gallery during enrolments."""

    clients: int = Field(default=16, ge=1, description="Concurrent clients in all.")
    seconds: float = Field(default=60.0, gt=0, description="How long the clients run.")
    writers: int | None = Field(
        default=None, ge=1, description="Clients that enrol (default: a quarter, at least one)."
    )
    url: str | None = Field(
        default=None,
        pattern=SERVER_URL_PATTERN,
        description="A running server (its key from ACTIVEFACE_API_KEY or --api-key-file); "
        "default: start one on loopback with a temporary gallery.",
    )
    api_key_file: Path | None = Field(
        default=None, description="Gallery key file for --url (missing or unreadable: exit 2)."
    )
    progress: bool = Field(default=True, description="Show a progress bar.")
    api_key: SecretStr | None = Field(default=None, description="The gallery key of --url.")
    replicas: int = Field(
        default=1,
        ge=1,
        le=8,
        description="Servers started (not with --url), each client talking to one of them in "
        "turn; more than one needs a --shared-gallery.",
    )
    shared_gallery: str | None = Field(
        default=None,
        pattern=r"^postgres(ql)?://",
        description="The started servers' gallery (postgresql://...: a database the run may "
        "write to; it deletes what it enrolled); default: a temporary SQLite one.",
    )

    @model_validator(mode="after")
    def _replicas_share_a_gallery(self) -> LoadBenchOptions:
        if self.replicas > 1 and self.shared_gallery is None:
            raise ValueError("--replicas above 1 needs --shared-gallery postgresql://...")
        if self.url is not None and (self.replicas > 1 or self.shared_gallery is not None):
            raise ValueError(
                "--url names a running server: --replicas and --shared-gallery start them"
            )
        return self

    @property
    def writer_count(self) -> int:
        if self.writers is not None:
            return self.writers
        return max(1, self.clients // 4)


class MemoryBenchOptions(_StartsServer):
    """``activeface bench memory``: server RSS under 12 MP JPEG uploads."""

    sequential: int = Field(default=5, ge=1, description="Requests one at a time.")
    concurrent: int = Field(default=8, ge=1, description="Requests sent at once.")
    settle_s: float = Field(
        default=10.0, ge=0, description="Wait after the burst before RSS is read again."
    )


class RecognizerBenchOptions(JsonOutput):
    """``activeface bench recognizer``: ONNX vs dlib-bin speed and parity."""

    runs: int = Field(default=20, ge=1, description="Runs per median.")
    min_face_px: int = Field(
        default=0, ge=0, description="Also time ONNX MMOD with this minimum face size (0: no)."
    )
    onnx_threads: int = Field(default=0, ge=0, description="ONNX Runtime threads (0: all).")
    parity_frames: int = Field(
        default=0,
        ge=0,
        le=210,
        description="Also check ONNX MMOD's detections against dlib's on this many frames of "
        "7 sizes (21: the full sample; 0: no).",
    )


class GalleryBenchOptions(JsonOutput):
    """``activeface bench gallery``: the SQLite store (and a PostgreSQL one, given its URL) with
    the exact and HNSW indexes at ``identities`` synthetic identities (see docs/gallery.md)."""

    identities: int = Field(
        default=100_000, ge=10, le=1_000_000, description="Synthetic identities enrolled."
    )
    queries: int = Field(default=200, ge=1, le=10_000, description="Single-query matches timed.")
    writes: int = Field(
        default=50, ge=1, le=1000, description="Enrolments, deletes and pages timed."
    )
    seed: int = Field(default=0, ge=0, description="Seed of the synthetic identities.")
    cache_dir: Path | None = Field(
        default=None, description="Cache dir of the real embeddings (default: the user cache)."
    )
    postgres_url: str | None = Field(
        default=None,
        pattern=r"^postgres(ql)?://",
        description="Also measure the PostgreSQL store in this database (postgresql://...): a "
        "new, empty one; the benchmark leaves its identities there (drop the database after).",
    )
    progress: bool = Field(default=True, description="Show progress bars (on a terminal).")


class ModelsConvertOptions(BaseModel):
    """``activeface models convert``."""

    cache_dir: Path | None = Field(
        default=None, description="Model cache dir (default: the user cache dir)."
    )
    force: bool = Field(default=False, description="Convert even if up to date.")
