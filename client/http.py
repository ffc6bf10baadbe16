"""Typed HTTP client of the recognition service, with timeouts and retries with backoff.

Retries cover what a retry can fix: connection failures, timeouts, 429 and 502/503/504.
Client mistakes (4xx) are raised at once as :class:`ServiceError` with the server's error code.
Gallery writes are not retried after the request reached the server, so an enrollment is never
applied twice.
"""

from __future__ import annotations

import io
import math
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

import httpx
import numpy as np
from numpy.typing import NDArray
from PIL import Image

from activeface.client.settings import UploadEncoding
from activeface.errors import ActivefaceError
from activeface.server.imaging import size_within
from activeface.server.schemas import (
    AccessResponse,
    DetectResponse,
    ErrorResponse,
    IdentifyResponse,
    Identity,
    IdentityPage,
    ReadyResponse,
    TelemetryBatch,
    TelemetrySnapshot,
    UploadLimits,
)

_RETRY_STATUSES = {429, 502, 503, 504}

ImageInput = bytes | Path | NDArray[np.uint8]
"""Encoded JPEG/PNG/WebP bytes, a path to such a file, or an RGB uint8 array (H, W, 3)."""


class ServiceError(ActivefaceError):
    """The service answered with an error: ``status`` (HTTP), ``code`` and ``message``."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message


class ServiceUnavailable(ActivefaceError):
    """No answer from the service after all retries (down, unreachable or overloaded)."""


class UploadDoesNotFit(ActivefaceError):
    """No encoding of an image, at least 64 px a side, fits the service's body limit."""


def encode_image(image: ImageInput) -> tuple[bytes, str]:
    """The upload bytes and MIME type of ``image`` (arrays are sent as lossless PNG)."""
    if isinstance(image, Path):
        data = image.read_bytes()
    elif isinstance(image, bytes):
        data = image
    else:
        buffer = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(image)).save(buffer, format="PNG", compress_level=1)
        return buffer.getvalue(), "image/png"
    if data.startswith(b"\x89PNG"):
        return data, "image/png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return data, "image/webp"
    return data, "image/jpeg"


def fitted_upload(
    image: NDArray[np.uint8], limits: UploadLimits, encoding: UploadEncoding, quality: int
) -> bytes:
    """``image`` (H, W, 3) encoded as the service accepts it: scaled down to its pixel limit,
    and further by 0.8 per try until it fits the body limit too (aspect kept, antialiased).

    ``encoding``: ``jpeg`` at ``quality`` (1-100, the edge's ``upload_jpeg_quality``) for the
    wire; ``png`` where the pixels must reach the service unchanged (evaluations comparing
    against the in-process pipeline; ``quality`` is then unused).
    Raises :class:`UploadDoesNotFit` when no size of at least 64 px a side fits (a body limit of
    a few KB)."""
    if not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality {quality} is not within 1-100")
    picture = Image.fromarray(np.ascontiguousarray(image))
    size = size_within(picture.width, picture.height, limits.max_pixels)
    while min(size) >= 64 or size == picture.size:
        scaled = (
            picture
            if size == picture.size
            else picture.resize(size, Image.Resampling.BILINEAR, reducing_gap=2.0)
        )
        buffer = io.BytesIO()
        if encoding == "png":
            scaled.save(buffer, format="PNG", compress_level=1)
        else:
            scaled.save(buffer, format="JPEG", quality=quality)
        if buffer.tell() <= limits.max_body_bytes:
            return buffer.getvalue()
        size = (math.floor(size[0] * 0.8), math.floor(size[1] * 0.8))
    raise UploadDoesNotFit(
        f"no {encoding} of this image fits the service's {limits.max_body_bytes} bytes"
    )


def _raise_for_error(response: httpx.Response) -> None:
    if response.is_success:
        return
    try:
        error = ErrorResponse.model_validate_json(response.content).error
        code, message = error.code, error.message
    except ValueError:
        code, message = f"http_{response.status_code}", response.text[:200]
    raise ServiceError(response.status_code, code, message)


class RecognitionClient:
    """Client of the ``/v1`` API. Use as a context manager or call :meth:`close`."""

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        *,
        api_key: str | None = None,
        timeout_s: float = 10.0,
        connect_timeout_s: float = 2.0,
        retries: int = 3,
        backoff_s: float = 0.2,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {"X-API-Key": api_key} if api_key else {}
        self._http = httpx.Client(
            base_url=base_url,
            headers=headers,
            timeout=httpx.Timeout(timeout_s, connect=connect_timeout_s),
            transport=transport,
        )
        self._retries = retries
        self._backoff_s = backoff_s

    def __enter__(self) -> RecognitionClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def set_api_key(self, api_key: str | None) -> None:
        """Send ``api_key`` from the next request on (a key file rewritten while running)."""
        if api_key:
            self._http.headers["X-API-Key"] = api_key
        else:
            self._http.headers.pop("X-API-Key", None)

    def _request(
        self, method: str, url: str, *, idempotent: bool, **kwargs: object
    ) -> httpx.Response:
        last_error: str = ""
        for attempt in range(self._retries + 1):
            if attempt:
                time.sleep(self._backoff_s * 2 ** (attempt - 1))
            try:
                response = self._http.request(method, url, **kwargs)  # type: ignore[arg-type]
            except httpx.ConnectError as error:
                last_error = f"cannot connect: {error}"  # nothing was sent: always safe to retry
                continue
            except httpx.TransportError as error:
                last_error = f"{type(error).__name__}: {error}"
                if idempotent:
                    continue
                raise ServiceUnavailable(last_error) from error
            if response.status_code in _RETRY_STATUSES and attempt < self._retries:
                last_error = f"HTTP {response.status_code}"
                continue
            _raise_for_error(response)
            return response
        raise ServiceUnavailable(
            f"{method} {url} failed after {self._retries + 1} tries: {last_error}"
        )

    # -- recognition --------------------------------------------------------------------------

    def identify(
        self, image: ImageInput, *, min_face_px: int | None = None, max_faces: int | None = None
    ) -> IdentifyResponse:
        """The faces of ``image``, largest first, each matched against the gallery; at most
        ``max_faces``, each at least ``min_face_px`` (docs/api.md; the server's when None)."""
        response = self._recognition("/v1/identify", image, min_face_px, max_faces)
        return IdentifyResponse.model_validate_json(response.content)

    def detect(
        self, image: ImageInput, *, min_face_px: int | None = None, max_faces: int | None = None
    ) -> DetectResponse:
        """The faces of ``image`` (boxes, landmarks, scores), as :meth:`identify` finds them."""
        response = self._recognition("/v1/detect", image, min_face_px, max_faces)
        return DetectResponse.model_validate_json(response.content)

    def _recognition(
        self, route: str, image: ImageInput, min_face_px: int | None, max_faces: int | None
    ) -> httpx.Response:
        data, mime = encode_image(image)
        bounds = {"min_face_px": min_face_px, "max_faces": max_faces}
        return self._request(
            "POST", route, idempotent=True, content=data, headers={"Content-Type": mime},
            params={name: value for name, value in bounds.items() if value is not None},
        )  # fmt: skip

    # -- gallery ------------------------------------------------------------------------------

    @staticmethod
    def _files(images: Sequence[ImageInput]) -> list[tuple[str, tuple[str, bytes, str]]]:
        files = []
        for index, image in enumerate(images):
            data, mime = encode_image(image)
            filename = image.name if isinstance(image, Path) else f"image-{index}"
            files.append(("images", (filename, data, mime)))
        return files

    def enroll(self, name: str, images: Sequence[ImageInput]) -> Identity:
        response = self._request(
            "POST",
            "/v1/identities",
            idempotent=False,
            data={"name": name},
            files=self._files(images),
        )
        return Identity.model_validate_json(response.content)

    def add_images(self, identity_id: str, images: Sequence[ImageInput]) -> Identity:
        response = self._request(
            "POST",
            f"/v1/identities/{identity_id}/images",
            idempotent=False,
            files=self._files(images),
        )
        return Identity.model_validate_json(response.content)

    def list_page(self, limit: int = 100, cursor: str | None = None) -> IdentityPage:
        """One page of identities (``limit`` 1-1000) after ``cursor`` (a page's
        ``next_cursor``; None for the first)."""
        params: dict[str, str | int] = {"limit": limit}
        if cursor is not None:
            params["cursor"] = cursor
        response = self._request("GET", "/v1/identities", idempotent=True, params=params)
        return IdentityPage.model_validate_json(response.content)

    def list_identities(self) -> list[Identity]:
        """Every identity, walked page by page (1000 a request)."""
        identities: list[Identity] = []
        cursor: str | None = None
        while True:
            page = self.list_page(1000, cursor)
            identities += page.identities
            if page.next_cursor is None:
                return identities
            cursor = page.next_cursor

    def get_identity(self, identity_id: str) -> Identity:
        response = self._request("GET", f"/v1/identities/{identity_id}", idempotent=True)
        return Identity.model_validate_json(response.content)

    def delete_identity(self, identity_id: str) -> None:
        self._request("DELETE", f"/v1/identities/{identity_id}", idempotent=False)

    # -- operations ---------------------------------------------------------------------------

    def check_access(self) -> AccessResponse:
        """Whether this client's key may identify and detect: ``GET /v1/access/recognize``
        (no image, no model work); ServiceError 401/403 when it may not."""
        response = self._request("GET", "/v1/access/recognize", idempotent=True)
        return AccessResponse.model_validate_json(response.content)

    def ready(self) -> ReadyResponse:
        response = self._request("GET", "/readyz", idempotent=True)
        return ReadyResponse.model_validate_json(response.content)

    def post_telemetry(self, batch: TelemetryBatch) -> None:
        """Report an edge's latest numbers to the dashboard (needs a ``recognize`` key)."""
        self._request(
            "POST",
            "/v1/telemetry",
            idempotent=True,  # a repeated batch only repeats points on a chart
            content=batch.model_dump_json(exclude_none=True),
            headers={"Content-Type": "application/json"},
        )

    def telemetry(self, after: int = 0) -> TelemetrySnapshot:
        """The dashboard's numbers newer than ``after`` (needs a ``view`` key)."""
        response = self._request("GET", "/v1/telemetry", idempotent=True, params={"after": after})
        return TelemetrySnapshot.model_validate_json(response.content)

    def dashboard_url(self) -> str:
        """A dashboard link for a browser, valid for minutes (needs a ``view`` key): the
        browser that opens it gets a session cookie, and the page never holds a key."""
        response = self._request("POST", "/v1/dashboard/tokens", idempotent=False)
        path = str(response.json()["path"])
        return f"{str(self._http.base_url).rstrip('/')}{path}"
