"""The recognition service's FastAPI application (HTTP API under ``/v1``).

The routes are in :mod:`activeface.server.routes`, one router per OpenAPI tag; this module
builds the app: its parts (:class:`~activeface.server.routes.deps.ServiceRuntime` on
``app.state``), the middleware, the error handlers and the background model load. Errors always
leave as ``{"error": {"code", "message"}}`` with a 4xx status for client mistakes; tracebacks
stay in the server log.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager

from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from activeface import __version__
from activeface.server import schemas
from activeface.server.admission import PixelAdmission
from activeface.server.dashboard import TelemetryFeed, TelemetryHub
from activeface.server.errors import ApiError
from activeface.server.gallery.gallery import Gallery, open_gallery
from activeface.server.gallery.store import SharedGalleryStore
from activeface.server.heap import release_free_memory
from activeface.server.metrics import ServerMetrics
from activeface.server.middleware import BodyLimitMiddleware, JsonCorsMiddleware, MetricsMiddleware
from activeface.server.recognizer import FaceBackend, Recognizer, create_backend
from activeface.server.routes import ROUTERS
from activeface.server.routes.deps import ServiceRuntime
from activeface.server.security import RedactTokens, load_key_ring
from activeface.server.service import RecognitionService
from activeface.server.settings import ServerSettings

logger = logging.getLogger(__name__)


def _error_response(
    status: int,
    code: str,
    message: str,
    details: list[dict[str, str | int | None]] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body = schemas.ErrorResponse(
        error=schemas.ErrorDetail(code=code, message=message, details=details)
    )
    return JSONResponse(
        status_code=status,
        content=body.model_dump(mode="json", exclude_none=True),
        headers=headers,
    )


def _api_error_response(error: ApiError) -> JSONResponse:
    return _error_response(
        error.status_code, error.code, error.message, error.details, error.headers
    )


#: nginx's status for a request whose client closed the connection first; recorded in the
#: request metrics (never sent: nobody is there to read it), so an abort is no 5xx.
CLIENT_CLOSED_REQUEST = 499


def _client_left() -> Response:
    return Response(status_code=CLIENT_CLOSED_REQUEST)


_HTTP_CODES = {400: "bad_request", 404: "not_found", 405: "method_not_allowed"}


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(_: Request, error: ApiError) -> JSONResponse:
        return _api_error_response(error)

    @app.exception_handler(ClientDisconnect)
    async def client_disconnect(_: Request, error: ClientDisconnect) -> Response:
        return _client_left()

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, error: StarletteHTTPException) -> Response:
        # FastAPI wraps failures while reading a form (e.g. our body limit) in a 400.
        if isinstance(error.__cause__, ApiError):
            return _api_error_response(error.__cause__)
        if isinstance(error.__cause__, ClientDisconnect):
            return _client_left()
        code = _HTTP_CODES.get(error.status_code, f"http_{error.status_code}")
        return _error_response(error.status_code, code, str(error.detail))

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, error: RequestValidationError) -> JSONResponse:
        details: list[dict[str, str | int | None]] = [
            {"field": ".".join(str(part) for part in item.get("loc", ())), "reason": item["msg"]}
            for item in error.errors()
        ]
        summary = "; ".join(f"{d['field']}: {d['reason']}" for d in details)
        return _error_response(422, "invalid_request", summary or "invalid request", details)

    @app.exception_handler(Exception)
    async def internal_error(_: Request, error: Exception) -> JSONResponse:
        logger.exception("unhandled error", exc_info=error)
        return _error_response(500, "internal_error", "internal server error")


def _load_models(runtime: ServiceRuntime, factory: Callable[[], FaceBackend]) -> None:
    """Load the backend and make the service (in the loader thread); a failure is kept for
    ``/readyz``, never silently lost."""
    try:
        loaded = factory()
        recognizer = Recognizer(loaded, runtime.settings.detect_max_pixels)
        runtime.service = RecognitionService(
            runtime.settings, recognizer, runtime.gallery, runtime.metrics
        )
        logger.info("models loaded: backend=%s detector=%s", loaded.name, loaded.detector)
        # Loading's buffers (model bytes, protobufs, graph builds) are free now; glibc would
        # keep ~45 MB of them resident for good.
        release_free_memory()
    except BaseException as error:
        logger.exception("loading the recognizer failed")
        runtime.load_error = error


def _lifespan(
    runtime: ServiceRuntime, factory: Callable[[], FaceBackend]
) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """Models load in a background thread from the start; the gallery closes at the end."""

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        loader = threading.Thread(
            target=_load_models, args=(runtime, factory), name="model-loader", daemon=True
        )
        loader.start()
        yield
        runtime.telemetry.close()
        runtime.gallery.close()

    return lifespan


def _install_middleware(app: FastAPI, settings: ServerSettings, metrics: ServerMetrics) -> None:
    app.add_middleware(
        BodyLimitMiddleware,
        max_body_bytes=settings.max_body_bytes,
        body_timeout_s=settings.body_timeout_s,
    )
    if settings.cors_origins:
        # Only the configured origins; a page there may use a key like any client.
        app.add_middleware(
            JsonCorsMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["X-API-Key", "Authorization", "Content-Type"],
        )
    app.add_middleware(MetricsMiddleware, metrics=metrics)


def _redact_tokens_in_access_log() -> None:
    access_log = logging.getLogger("uvicorn.access")
    if not any(isinstance(f, RedactTokens) for f in access_log.filters):
        access_log.addFilter(RedactTokens())


def _telemetry_feed(settings: ServerSettings, gallery: Gallery) -> TelemetryFeed:
    """Shared through the database when the gallery is (replicas), else this process's own."""
    if not isinstance(gallery.store, SharedGalleryStore):
        return TelemetryHub()
    from activeface.server.shared_telemetry import SharedTelemetry

    return SharedTelemetry(
        settings.gallery_url,
        keep_s=settings.telemetry_keep_s,
        rows_per_drone=settings.telemetry_rows_per_drone,
    )


def create_app(
    settings: ServerSettings, backend_factory: Callable[[], FaceBackend] | None = None
) -> FastAPI:
    """The service app. Models load in the background at start; ``/readyz`` says when they are.

    ``backend_factory`` replaces the backend named by the settings (tests use it).
    """
    metrics = ServerMetrics()
    gallery = open_gallery(
        settings.gallery_url,
        index=settings.gallery_index,
        pool_size=settings.gallery_pool_size,
        data_dir=settings.data_dir,
    )
    keys = load_key_ring(
        settings.api_key.get_secret_value() if settings.api_key else None,
        settings.keys_path,
        settings.api_key_path,
    )
    admission = PixelAdmission(
        settings.max_inflight_pixels, settings.max_queued_images, settings.queue_timeout_s
    )
    metrics.images_waiting.set_function(lambda: admission.waiting)
    runtime = ServiceRuntime(
        settings=settings,
        metrics=metrics,
        gallery=gallery,
        keys=keys,
        admission=admission,
        telemetry=_telemetry_feed(settings, gallery),
    )
    app = FastAPI(
        title="activeface recognition service",
        version=__version__,
        summary="Detect, align, embed and match faces against an enrolled gallery (dlib models).",
        lifespan=_lifespan(runtime, backend_factory or (lambda: create_backend(settings))),
    )
    app.state.runtime = runtime  # what the route dependencies read (routes/deps.py)
    _redact_tokens_in_access_log()
    app.state.metrics = metrics  # the HTTP protocol counts the connections it refuses there
    _install_error_handlers(app)
    _install_middleware(app, settings, metrics)
    for router in ROUTERS:
        app.include_router(router)
    return app
