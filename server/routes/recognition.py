"""Recognition (tag ``recognition``): identify and detect the faces of one image.

Both need a ``recognize`` key (an edge's) or an admin one. Both read the image themselves (raw
body or multipart field ``image``), so that the declared type is checked before the body is
read; :data:`.openapi.IMAGE_BODY` documents it. ``GET /v1/access/recognize`` only checks the
key: an edge asks it at start, so that a key that will not work is said in one line before any
image is sent.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request, Security
from fastapi.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile as StarletteUploadFile

from activeface.server import schemas
from activeface.server.errors import UndecodableImage
from activeface.server.imaging import check_declared_type
from activeface.server.keys import KeyRecord
from activeface.server.routes.deps import Runtime, Service, Telemetry, key_of, requires
from activeface.server.routes.openapi import AUTH_ERRORS, ERRORS, IMAGE_BODY, INTERNAL_ERROR

# Per request, within the server's bounds (--min-face-px, --max-face-px, --max-faces; 422
# ``invalid_parameter`` outside them, before the body is read).
MinFacePx = Annotated[
    int | None,
    Query(
        ge=0,
        le=100_000,
        description="Only faces whose box's shorter side is at least this many pixels (the "
        "detector skips the levels that only find smaller ones); at least the server's "
        "--min-face-px.",
    ),
]
MaxFaces = Annotated[
    int | None,
    Query(
        ge=1,
        le=100_000,
        description="Only the largest this many faces; default and highest: the server's "
        "--max-faces.",
    ),
]

router = APIRouter(
    tags=["recognition"],
    responses={**AUTH_ERRORS, **ERRORS, **INTERNAL_ERROR},
    dependencies=requires("recognize"),
)


async def read_image_body(request: Request) -> bytes:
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


@router.post(
    "/v1/identify",
    operation_id="identifyFaces",
    response_model=schemas.IdentifyResponse,
    openapi_extra=IMAGE_BODY,
)
async def identify(
    request: Request,
    service: Service,
    runtime: Runtime,
    telemetry: Telemetry,
    min_face_px: MinFacePx = None,
    max_faces: MaxFaces = None,
) -> schemas.IdentifyResponse:
    faces = service.face_request(min_face_px, max_faces)
    data = await read_image_body(request)
    pixels = await run_in_threadpool(service.detection_pixels, data)
    result = await runtime.admitted(pixels, service.identify, data, faces)
    telemetry.add_server_stages(result.timing_ms.model_dump())
    return result


@router.post(
    "/v1/detect",
    operation_id="detectFaces",
    response_model=schemas.DetectResponse,
    openapi_extra=IMAGE_BODY,
)
async def detect(
    request: Request,
    service: Service,
    runtime: Runtime,
    min_face_px: MinFacePx = None,
    max_faces: MaxFaces = None,
) -> schemas.DetectResponse:
    faces = service.face_request(min_face_px, max_faces)
    data = await read_image_body(request)
    pixels = await run_in_threadpool(service.detection_pixels, data)
    return await runtime.admitted(pixels, service.detect, data, faces)


# Its own router: it declares the refusals only (no body, no models: no 413/415/422/503).
access_router = APIRouter(
    tags=["recognition"],
    responses={**AUTH_ERRORS, **INTERNAL_ERROR},
    dependencies=requires("recognize"),
)


@access_router.get(
    "/v1/access/recognize",
    operation_id="checkRecognizeAccess",
    response_model=schemas.AccessResponse,
)
async def check_access(
    record: Annotated[KeyRecord, Security(key_of, scopes=["recognize"])],
) -> schemas.AccessResponse:
    """200 when the key may identify and detect, 401/403 as those routes would answer; no
    model, gallery or body is touched, so it answers while the models load."""
    return schemas.AccessResponse(key=record.name, scope=record.scope)
