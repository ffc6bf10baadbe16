"""The dashboard (tag ``dashboard``): the live page, its script and the telemetry endpoints.

The page and its script are left out of the OpenAPI document (they are no API); the telemetry
store is :class:`activeface.server.dashboard.TelemetryHub`, one per app.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import HTMLResponse, StreamingResponse

from activeface.server import schemas
from activeface.server.dashboard import (
    KEEPALIVE_S,
    STREAM_PERIOD_S,
    NoFrame,
    asset,
    decode_frame,
)
from activeface.server.routes.deps import KEY_REQUIRED, Telemetry
from activeface.server.routes.openapi import INTERNAL_ERROR

router = APIRouter(tags=["dashboard"], responses=INTERNAL_ERROR)

_NO_CACHE = {"Cache-Control": "no-store"}


@router.get(
    "/dashboard",
    operation_id="getDashboardPage",
    response_class=HTMLResponse,
    include_in_schema=False,
)
async def page() -> HTMLResponse:
    return HTMLResponse(asset("dashboard.html"), headers=_NO_CACHE)


@router.get("/dashboard/dashboard.js", operation_id="getDashboardScript", include_in_schema=False)
async def script() -> Response:
    return Response(asset("dashboard.js"), media_type="text/javascript", headers=_NO_CACHE)


@router.post(
    "/v1/telemetry",
    operation_id="reportTelemetry",
    status_code=204,
    dependencies=KEY_REQUIRED,
    summary="An edge process reports its latest commands, recognitions and camera frame.",
)
async def post_telemetry(batch: schemas.TelemetryBatch, telemetry: Telemetry) -> Response:
    frame = decode_frame(batch.frame_jpeg_b64) if batch.frame_jpeg_b64 else None
    telemetry.add_batch(batch, frame)
    return Response(status_code=204)


@router.get("/v1/telemetry", operation_id="getTelemetry", response_model=schemas.TelemetrySnapshot)
async def get_telemetry(
    telemetry: Telemetry,
    after: Annotated[int, Query(ge=0, description="Only points newer than this seq.")] = 0,
) -> schemas.TelemetrySnapshot:
    return telemetry.snapshot(after)


@router.get(
    "/v1/telemetry/frame.jpg",
    operation_id="getTelemetryFrame",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}, 404: {"model": schemas.ErrorResponse}},
)
async def latest_frame(telemetry: Telemetry) -> Response:
    frame = telemetry.frame()
    if frame is None:
        raise NoFrame("no edge has posted a camera frame yet")
    return Response(frame, media_type="image/jpeg", headers=_NO_CACHE)


@router.get(
    "/v1/telemetry/stream",
    operation_id="streamTelemetry",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}},
    summary="Server-Sent Events: a TelemetrySnapshot of what is new, every half second.",
)
async def stream(
    request: Request,
    telemetry: Telemetry,
    after: Annotated[int, Query(ge=0, description="Start after this seq.")] = 0,
) -> StreamingResponse:
    async def events() -> AsyncIterator[str]:
        seen, first = after, True
        quiet_since = time.monotonic()
        while not await request.is_disconnected():
            if first or telemetry.seq > seen:
                snapshot = telemetry.snapshot(seen)
                seen, first = snapshot.seq, False
                yield f"data: {snapshot.model_dump_json()}\n\n"
                quiet_since = time.monotonic()
            elif time.monotonic() - quiet_since > KEEPALIVE_S:
                yield ": keep-alive\n\n"  # proxies drop silent connections
                quiet_since = time.monotonic()
            await asyncio.sleep(STREAM_PERIOD_S)

    return StreamingResponse(events(), media_type="text/event-stream", headers=_NO_CACHE)
