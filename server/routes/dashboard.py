"""The dashboard (tag ``dashboard``): the live page, its script and the telemetry endpoints.

The page and its script are left out of the OpenAPI document (they are no API); the telemetry
feed is a :class:`activeface.server.dashboard.TelemetryFeed`, one per app (shared by the
replicas of a PostgreSQL gallery). Edges post telemetry
with a ``recognize`` key; the page and what it reads need ``view``: a key, or the session cookie
that ``GET /dashboard?token=`` sets from a link made by ``POST /v1/dashboard/tokens``.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response, Security
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, RedirectResponse, StreamingResponse
from fastapi.security import SecurityScopes

from activeface.server import schemas
from activeface.server.dashboard import (
    KEEPALIVE_S,
    STREAM_PERIOD_S,
    DashboardToken,
    NoFrame,
    asset,
    decode_frame,
)
from activeface.server.keys import KeyRecord
from activeface.server.routes.deps import (
    SESSION_COOKIE_NAME,
    BearerKey,
    CookieSession,
    HeaderKey,
    Runtime,
    Telemetry,
    counted,
    key_of,
    requires,
    viewer_of,
)
from activeface.server.routes.openapi import AUTH_ERRORS, INTERNAL_ERROR
from activeface.server.security import mint_token, verify_token

router = APIRouter(tags=["dashboard"], responses={**AUTH_ERRORS, **INTERNAL_ERROR})

_NO_CACHE = {"Cache-Control": "no-store"}
# The page's URL may hold a link token: no Referer for anything it loads or links to.
_PAGE_HEADERS = {**_NO_CACHE, "Referrer-Policy": "no-referrer"}


@router.get(
    "/dashboard",
    operation_id="getDashboardPage",
    response_class=HTMLResponse,
    include_in_schema=False,
)
async def page(
    request: Request,
    runtime: Runtime,
    header: HeaderKey = None,
    bearer: BearerKey = None,
    session: CookieSession = None,
    token: Annotated[str | None, Query(description="A link token (createDashboardToken).")] = None,
) -> Response:
    """The page for a ``view`` key or session; with ``?token=``, the link's exchange: a session
    cookie (HttpOnly, SameSite=Strict) and a redirect to the URL without the token."""
    if token is None:
        await viewer_of(SecurityScopes(["view"]), request, runtime, header, bearer, session)
        return HTMLResponse(asset("dashboard.html"), headers=_PAGE_HEADERS)
    minted_by = counted(request, runtime, lambda: verify_token(runtime.keys, "link", token))
    settings = runtime.settings
    cookie = mint_token(runtime.keys, "session", minted_by, settings.dashboard_session_ttl_s)
    response = RedirectResponse("/dashboard", status_code=303, headers=_PAGE_HEADERS)
    response.set_cookie(
        SESSION_COOKIE_NAME,
        cookie.text,
        max_age=settings.dashboard_session_ttl_s,
        path="/",
        httponly=True,
        samesite="strict",
        secure=settings.cookie_secure or request.url.scheme == "https",
    )
    return response


@router.get(
    "/dashboard/dashboard.js",
    operation_id="getDashboardScript",
    include_in_schema=False,
    dependencies=requires("view", cookie=True),
)
async def script() -> Response:
    return Response(asset("dashboard.js"), media_type="text/javascript", headers=_NO_CACHE)


@router.post(
    "/v1/dashboard/tokens",
    operation_id="createDashboardToken",
    status_code=201,
    response_model=DashboardToken,
    summary="A dashboard link for a browser: open its path within minutes (docs/api.md).",
)
async def create_token(
    runtime: Runtime, caller: Annotated[KeyRecord, Security(key_of, scopes=["view"])]
) -> DashboardToken:
    link = mint_token(runtime.keys, "link", caller, runtime.settings.dashboard_link_ttl_s)
    return DashboardToken(
        token=link.text, path=f"/dashboard?token={link.text}", expires_at=link.expires_at
    )


@router.post(
    "/v1/telemetry",
    operation_id="reportTelemetry",
    status_code=204,
    dependencies=requires("recognize"),
    summary="An edge process reports its latest commands, recognitions and camera frame.",
)
async def post_telemetry(batch: schemas.TelemetryBatch, telemetry: Telemetry) -> Response:
    frame = decode_frame(batch.frame_jpeg_b64) if batch.frame_jpeg_b64 else None
    # Shared by replicas, the batch is a database write: off the event loop.
    await run_in_threadpool(telemetry.add_batch, batch, frame)
    return Response(status_code=204)


@router.get(
    "/v1/telemetry",
    operation_id="getTelemetry",
    response_model=schemas.TelemetrySnapshot,
    dependencies=requires("view", cookie=True),
)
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
    dependencies=requires("view", cookie=True),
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
    dependencies=requires("view", cookie=True),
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
