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
from fastapi.security import APIKeyHeader

from activeface.server.admission import PixelAdmission
from activeface.server.dashboard import TelemetryHub
from activeface.server.errors import NotReady
from activeface.server.gallery import Gallery
from activeface.server.heap import LARGE_REQUEST_PIXELS, release_free_memory
from activeface.server.metrics import ServerMetrics
from activeface.server.security import check_api_key
from activeface.server.service import RecognitionService
from activeface.server.settings import ServerSettings

Result = TypeVar("Result")

# A security scheme, so that the OpenAPI document marks every operation that needs the key;
# auto_error=False leaves the 401/403 (and their JSON bodies) to check_api_key.
KEY_HEADER = APIKeyHeader(name="X-API-Key", auto_error=False, description="The gallery key.")


@dataclass
class ServiceRuntime:
    """Everything the routes of one app use; ``service`` appears once the models are loaded."""

    settings: ServerSettings
    metrics: ServerMetrics
    gallery: Gallery
    api_key: str
    admission: PixelAdmission
    telemetry: TelemetryHub = field(default_factory=TelemetryHub)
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


async def get_telemetry(runtime: Runtime) -> TelemetryHub:
    return runtime.telemetry


Telemetry = Annotated[TelemetryHub, Depends(get_telemetry)]


async def require_key(
    runtime: Runtime, presented: Annotated[str | None, Security(KEY_HEADER)] = None
) -> None:
    """401 without an ``X-API-Key``, 403 with a wrong one (for ``dependencies=[...]``)."""
    check_api_key(presented, runtime.api_key)


KEY_REQUIRED = [Depends(require_key)]
"""The ``dependencies`` of a route that writes: it needs the gallery key."""
