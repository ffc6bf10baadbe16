"""The recognition service's FastAPI application (HTTP API under ``/v1``).

Errors always leave as ``{"error": {"code", "message"}}`` with a 4xx status for client mistakes;
tracebacks stay in the server log.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Annotated, Any, TypeVar

from fastapi import Depends, FastAPI, File, Form, Request, Response, Security, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import APIKeyHeader
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.datastructures import UploadFile as StarletteUploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from activeface import __version__
from activeface.server import schemas
from activeface.server.admission import PixelAdmission
from activeface.server.dashboard import TelemetryHub, dashboard_router
from activeface.server.errors import ApiError, NotReady, UndecodableImage
from activeface.server.gallery import Gallery, validate_name
from activeface.server.heap import LARGE_REQUEST_PIXELS, release_free_memory
from activeface.server.imaging import SUPPORTED_TYPES, check_declared_type
from activeface.server.metrics import ServerMetrics
from activeface.server.middleware import BodyLimitMiddleware, JsonCorsMiddleware, MetricsMiddleware
from activeface.server.recognizer import FaceBackend, Recognizer, create_backend
from activeface.server.security import check_api_key, load_or_create_api_key
from activeface.server.service import RecognitionService, UploadedImage, to_identity
from activeface.server.settings import ServerSettings

logger = logging.getLogger(__name__)

Result = TypeVar("Result")

_ERRORS: dict[int | str, dict[str, Any]] = {
    status: {"model": schemas.ErrorResponse, "description": description}
    for status, description in {
        401: "Missing API key",
        403: "Wrong API key",
        404: "Not found",
        413: "Body or image too large",
        415: "Unsupported image type",
        422: "Undecodable image or invalid request",
        503: "Models still loading",
    }.items()
}

_IMAGE_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "The image as the raw body, or as multipart field `image`.",
        "content": {
            **{
                mime: {"schema": {"type": "string", "format": "binary"}} for mime in SUPPORTED_TYPES
            },
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {"image": {"type": "string", "format": "binary"}},
                    "required": ["image"],
                }
            },
        },
    }
}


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

# A security scheme, so that the OpenAPI document marks every operation that needs the key;
# auto_error=False leaves the 401/403 (and their JSON bodies) to check_api_key.
_KEY_HEADER = APIKeyHeader(name="X-API-Key", auto_error=False, description="The gallery key.")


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


async def _read_image_body(request: Request) -> bytes:
    """The image of an identify/detect request: raw body, or multipart field ``image``."""
    content_type = request.headers.get("content-type", "")
    if content_type.lower().startswith("multipart/form-data"):
        form = await request.form()
        upload = form.get("image")
        if not isinstance(upload, StarletteUploadFile):
            raise UndecodableImage("the multipart body has no file field 'image'")
        return await upload.read()
    check_declared_type(content_type)
    return await request.body()


async def _read_uploads(images: list[UploadFile]) -> list[UploadedImage]:
    return [
        UploadedImage(data=await upload.read(), label=upload.filename or f"#{index}")
        for index, upload in enumerate(images)
    ]


# C901: the routes are small closures over this app's service, and mccabe adds them all to
# the function that defines them (each handler alone is simple).
def create_app(  # noqa: C901
    settings: ServerSettings, backend_factory: Callable[[], FaceBackend] | None = None
) -> FastAPI:
    """The service app. Models load in the background at start; ``/readyz`` says when they are.

    ``backend_factory`` replaces the backend named by the settings (tests use it).
    """
    metrics = ServerMetrics()
    gallery = Gallery(settings.gallery_path)
    api_key = load_or_create_api_key(
        settings.api_key.get_secret_value() if settings.api_key else None, settings.api_key_path
    )
    holder: dict[str, RecognitionService] = {}
    load_error: list[BaseException] = []

    def load_models() -> None:
        try:
            factory = backend_factory or (lambda: create_backend(settings))
            loaded = factory()
            recognizer = Recognizer(loaded, settings.detect_max_pixels)
            holder["service"] = RecognitionService(settings, recognizer, gallery, metrics)
            logger.info("models loaded: backend=%s detector=%s", loaded.name, loaded.detector)
        except BaseException as error:  # reported by /readyz, never silently lost
            logger.exception("loading the recognizer failed")
            load_error.append(error)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        loader = threading.Thread(target=load_models, name="model-loader", daemon=True)
        loader.start()
        yield
        gallery.close()

    app = FastAPI(
        title="activeface recognition service",
        version=__version__,
        summary="Detect, align, embed and match faces against an enrolled gallery (dlib models).",
        lifespan=lifespan,
    )
    _install_error_handlers(app)
    app.add_middleware(
        BodyLimitMiddleware,
        max_body_bytes=settings.max_body_bytes,
        body_timeout_s=settings.body_timeout_s,
    )
    if settings.cors_origins:
        # Only the configured origins; a page there may write with the key like any client.
        app.add_middleware(
            JsonCorsMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["X-API-Key", "Content-Type"],
        )
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    app.state.metrics = metrics  # the HTTP protocol counts the connections it refuses there

    admission = PixelAdmission(
        settings.max_inflight_pixels, settings.max_queued_images, settings.queue_timeout_s
    )

    async def admitted(pixels: int, work: Callable[..., Result], *args: Any) -> Result:
        """``work(*args)`` in the thread pool once ``pixels`` fit the admission budget."""
        async with admission.admitted(pixels):
            try:
                return await run_in_threadpool(work, *args)
            finally:
                if pixels > LARGE_REQUEST_PIXELS:
                    await run_in_threadpool(release_free_memory)

    metrics.images_waiting.set_function(lambda: admission.waiting)

    def service() -> RecognitionService:
        if "service" not in holder:
            reason = "failed to load" if load_error else "are still loading"
            raise NotReady(f"the recognition models {reason}")
        return holder["service"]

    # ``request`` stays in the signature: the dashboard router takes a Callable[[Request], None].
    def require_key(
        request: Request, presented: Annotated[str | None, Security(_KEY_HEADER)] = None
    ) -> None:
        check_api_key(presented, api_key)

    telemetry = TelemetryHub()
    app.include_router(dashboard_router(telemetry, require_key))

    @app.get("/healthz", response_model=schemas.HealthResponse, tags=["ops"])
    async def healthz() -> schemas.HealthResponse:
        return schemas.HealthResponse(status="ok")

    @app.get("/readyz", response_model=schemas.ReadyResponse, responses=_ERRORS, tags=["ops"])
    async def readyz() -> schemas.ReadyResponse:
        svc = service()
        return schemas.ReadyResponse(
            status="ready",
            model=svc.model_id,
            detector=svc.recognizer.backend.detector,
            backend=svc.recognizer.backend.name,
            identities=svc.gallery.count(),
            limits=schemas.UploadLimits(
                max_body_bytes=settings.max_body_bytes,
                max_pixels=settings.max_pixels,
                detect_max_pixels=settings.detect_max_pixels,
            ),
        )

    @app.get("/metrics", response_class=Response, tags=["ops"])
    async def prometheus_metrics() -> Response:
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.post(
        "/v1/identify",
        response_model=schemas.IdentifyResponse,
        responses=_ERRORS,
        openapi_extra=_IMAGE_BODY,
        tags=["recognition"],
    )
    async def identify(request: Request) -> schemas.IdentifyResponse:
        svc = service()
        data = await _read_image_body(request)
        pixels = await run_in_threadpool(svc.detection_pixels, data)
        result = await admitted(pixels, svc.identify, data)
        telemetry.add_server_stages(result.timing_ms.model_dump())
        return result

    @app.post(
        "/v1/detect",
        response_model=schemas.DetectResponse,
        responses=_ERRORS,
        openapi_extra=_IMAGE_BODY,
        tags=["recognition"],
    )
    async def detect(request: Request) -> schemas.DetectResponse:
        svc = service()
        data = await _read_image_body(request)
        pixels = await run_in_threadpool(svc.detection_pixels, data)
        return await admitted(pixels, svc.detect, data)

    @app.post(
        "/v1/identities",
        response_model=schemas.Identity,
        status_code=201,
        responses={**_ERRORS, 409: {"model": schemas.ErrorResponse}},
        dependencies=[Depends(require_key)],
        tags=["gallery"],
    )
    async def enroll(
        name: Annotated[
            str,
            Form(
                description="Display name of the identity, stored in NFC; unique ignoring case "
                "(case-folded NFC); letters of Latin, Cyrillic or Greek not mixed with another "
                "script's (docs/api.md, Names)."
            ),
        ],
        images: Annotated[list[UploadFile], File(description="Images, exactly one face each.")],
    ) -> schemas.Identity:
        svc = service()
        uploads = await _read_uploads(images)
        validate_name(name)  # 422 before any waiting or model work
        pixels = await run_in_threadpool(svc.enrollment_pixels, uploads)
        return await admitted(pixels, svc.enroll, name, uploads)

    # Plain def: FastAPI runs these in its thread pool, so that waiting for the gallery lock
    # (held while an enrolment commits and fsyncs) never blocks the event loop.
    @app.get("/v1/identities", response_model=list[schemas.Identity], tags=["gallery"])
    def list_identities() -> list[schemas.Identity]:
        return [to_identity(record) for record in gallery.list()]

    @app.get(
        "/v1/identities/{identity_id}",
        response_model=schemas.Identity,
        responses=_ERRORS,
        tags=["gallery"],
    )
    def get_identity(identity_id: str) -> schemas.Identity:
        return to_identity(gallery.get(identity_id))

    @app.post(
        "/v1/identities/{identity_id}/images",
        response_model=schemas.Identity,
        responses=_ERRORS,
        dependencies=[Depends(require_key)],
        tags=["gallery"],
    )
    async def add_images(
        identity_id: str,
        images: Annotated[list[UploadFile], File(description="Images, exactly one face each.")],
    ) -> schemas.Identity:
        svc = service()
        uploads = await _read_uploads(images)
        await run_in_threadpool(gallery.get, identity_id)  # 404 before any waiting
        pixels = await run_in_threadpool(svc.enrollment_pixels, uploads)
        return await admitted(pixels, svc.add_images, identity_id, uploads)

    @app.delete(
        "/v1/identities/{identity_id}",
        status_code=204,
        responses=_ERRORS,
        dependencies=[Depends(require_key)],
        tags=["gallery"],
    )
    async def delete_identity(identity_id: str) -> Response:
        await run_in_threadpool(gallery.delete, identity_id)
        if "service" in holder:
            holder["service"].refresh_gallery_metrics()
        return Response(status_code=204)

    return app
