"""Operations (tag ``ops``): liveness, readiness and Prometheus metrics.

These are for probes and scrapers, not API clients: they are left out of the OpenAPI document
(docs/api.md, Operations, describes them) and answer like any route. The probes need no key
(they tell only that the service is up and ready); ``/metrics`` needs a ``metrics`` key: it
counts the watch list and who is refused.
"""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from activeface.server import schemas
from activeface.server.routes.deps import Runtime, Service, requires

router = APIRouter(tags=["ops"], include_in_schema=False)


@router.get("/healthz", operation_id="getHealth", response_model=schemas.HealthResponse)
async def healthz() -> schemas.HealthResponse:
    return schemas.HealthResponse(status="ok")


@router.get("/readyz", operation_id="getReadiness", response_model=schemas.ReadyResponse)
async def readyz(runtime: Runtime, service: Service) -> schemas.ReadyResponse:
    settings = runtime.settings
    return schemas.ReadyResponse(
        status="ready",
        model=service.model_id,
        detector=service.recognizer.backend.detector,
        backend=service.recognizer.backend.name,
        identities=service.gallery.count(),
        limits=schemas.UploadLimits(
            max_body_bytes=settings.max_body_bytes,
            max_pixels=settings.max_pixels,
            detect_max_pixels=settings.detect_max_pixels,
        ),
    )


@router.get(
    "/metrics",
    operation_id="getMetrics",
    response_class=Response,
    dependencies=requires("metrics"),
)
async def prometheus_metrics(runtime: Runtime) -> Response:
    return Response(generate_latest(runtime.metrics.registry), media_type=CONTENT_TYPE_LATEST)
