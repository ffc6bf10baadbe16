"""The app's parts as FastAPI dependencies: what a route handler declares, it is given.

:func:`activeface.server.app.create_app` puts one :class:`ServiceRuntime` on ``app.state``;
the dependencies here read it from the request, so that no handler closes over an app.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, TypeVar, cast

from fastapi import Depends, Request, Security
from fastapi.concurrency import run_in_threadpool
from fastapi.params import Depends as DependsParam
from fastapi.security import (
    APIKeyCookie,
    APIKeyHeader,
    HTTPAuthorizationCredentials,
    HTTPBearer,
    SecurityScopes,
)

from activeface.server.admission import PixelAdmission
from activeface.server.dashboard import TelemetryFeed, TelemetryHub
from activeface.server.errors import (
    ApiError,
    ExpiredToken,
    InsufficientScope,
    MissingApiKey,
    NotReady,
)
from activeface.server.gallery.gallery import Gallery
from activeface.server.heap import LARGE_REQUEST_PIXELS, release_free_memory
from activeface.server.keys import KeyRecord, KeyRing, Scope
from activeface.server.metrics import ServerMetrics
from activeface.server.security import RefusalReason, authenticate, verify_token
from activeface.server.service import RecognitionService
from activeface.server.settings import ServerSettings

Result = TypeVar("Result")

SESSION_COOKIE_NAME = "activeface_dashboard"
"""The dashboard's session cookie (its value a ``session`` token, security.verify_token)."""

# Security schemes, so that the OpenAPI document marks every operation that needs a key, with
# the scope it needs in the requirement's array; auto_error=False leaves the 401/403 (and their
# JSON bodies) to security.authenticate.
KEY_HEADER = APIKeyHeader(
    name="X-API-Key",
    auto_error=False,
    description="An API key; the requirement's array names the scope it needs (docs/api.md).",
)
BEARER = HTTPBearer(
    auto_error=False, description="The same key as `Authorization: Bearer <key>` (Prometheus)."
)
SESSION_COOKIE = APIKeyCookie(
    name=SESSION_COOKIE_NAME,
    auto_error=False,
    description="The dashboard's session (scope view), set by `GET /dashboard?token=`.",
)


@dataclass
class ServiceRuntime:
    """Everything the routes of one app use; ``service`` appears once the models are loaded."""

    settings: ServerSettings
    metrics: ServerMetrics
    gallery: Gallery
    keys: KeyRing
    admission: PixelAdmission
    telemetry: TelemetryFeed = field(default_factory=TelemetryHub)
    service: RecognitionService | None = None
    load_error: BaseException | None = None

    async def admitted(self, pixels: int, work: Callable[..., Result], *args: Any) -> Result:
        """``work(*args)`` in the thread pool once ``pixels`` fit the admission budget."""
        async with self.admission.admitted(pixels):
            try:
                return await run_in_threadpool(work, *args)
            finally:
                if pixels > LARGE_REQUEST_PIXELS:
                    await run_in_threadpool(release_free_memory)


# The dependencies are ``async def``: they only read attributes, so they run on the event loop
# rather than taking a thread of the pool that blocking handlers wait in.


async def get_runtime(request: Request) -> ServiceRuntime:
    return cast(ServiceRuntime, request.app.state.runtime)


Runtime = Annotated[ServiceRuntime, Depends(get_runtime)]


async def get_service(runtime: Runtime) -> RecognitionService:
    """The loaded recognition service; 503 ``not_ready`` while the models load or after a
    failed load."""
    if runtime.service is None:
        reason = "failed to load" if runtime.load_error is not None else "are still loading"
        raise NotReady(f"the recognition models {reason}")
    return runtime.service


Service = Annotated[RecognitionService, Depends(get_service)]


async def get_gallery(runtime: Runtime) -> Gallery:
    return runtime.gallery


GalleryDep = Annotated[Gallery, Depends(get_gallery)]


async def get_telemetry(runtime: Runtime) -> TelemetryFeed:
    return runtime.telemetry


Telemetry = Annotated[TelemetryFeed, Depends(get_telemetry)]


HeaderKey = Annotated[str | None, Security(KEY_HEADER)]
BearerKey = Annotated[HTTPAuthorizationCredentials | None, Security(BEARER)]
CookieSession = Annotated[str | None, Security(SESSION_COOKIE)]

_REASONS: dict[type[ApiError], RefusalReason] = {
    MissingApiKey: "missing",
    InsufficientScope: "scope",
    ExpiredToken: "expired",
}


def counted(request: Request, runtime: ServiceRuntime, check: Callable[[], Result]) -> Result:
    """``check()``, with any refusal counted in ``activeface_auth_refusals_total``."""
    try:
        return check()
    except ApiError as refusal:
        route = getattr(request.scope.get("route"), "path", "unmatched")
        reason = _REASONS.get(type(refusal), "wrong")
        runtime.metrics.auth_refusals.labels(reason=reason, route=route).inc()
        raise


def _required(security_scopes: SecurityScopes) -> Scope:
    (scope,) = security_scopes.scopes  # the one of requires(scope)
    return cast(Scope, scope)


def _presented(header: str | None, bearer: HTTPAuthorizationCredentials | None) -> str | None:
    return header or (bearer.credentials if bearer is not None else None)


async def key_of(
    security_scopes: SecurityScopes,
    request: Request,
    runtime: Runtime,
    header: HeaderKey = None,
    bearer: BearerKey = None,
) -> KeyRecord:
    """The request's key, if its scope covers the route's: 401/403 otherwise."""
    presented = _presented(header, bearer)
    required = _required(security_scopes)
    return counted(request, runtime, lambda: authenticate(runtime.keys, presented, required))


async def viewer_of(
    security_scopes: SecurityScopes,
    request: Request,
    runtime: Runtime,
    header: HeaderKey = None,
    bearer: BearerKey = None,
    session: CookieSession = None,
) -> KeyRecord:
    """Like :func:`key_of`, and a dashboard session cookie counts as a ``view`` key."""
    presented = _presented(header, bearer)
    required = _required(security_scopes)
    assert required == "view", "a session cookie grants view only"
    if presented is None and session:
        return counted(request, runtime, lambda: verify_token(runtime.keys, "session", session))
    return counted(request, runtime, lambda: authenticate(runtime.keys, presented, required))


def requires(scope: Scope, *, cookie: bool = False) -> list[DependsParam]:
    """The ``dependencies`` of a route that needs a key of ``scope`` (or an admin key); with
    ``cookie``, the dashboard's session cookie also does (``view`` routes the page reads)."""
    assert scope == "view" or not cookie
    return [Security(viewer_of if cookie else key_of, scopes=[scope])]
