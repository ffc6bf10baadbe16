"""The gallery (tag ``gallery``): enrolled identities; reads and writes need an admin key."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Query, Response, UploadFile
from fastapi.concurrency import run_in_threadpool

from activeface.server import schemas
from activeface.server.cursors import cursor_key, sign_cursor, verify_cursor
from activeface.server.gallery.store import MAX_PAGE_LIMIT
from activeface.server.names import validate_name
from activeface.server.routes.deps import GalleryDep, Runtime, Service, requires
from activeface.server.routes.openapi import AUTH_ERRORS, DUPLICATE_NAME, ERRORS, INTERNAL_ERROR
from activeface.server.service import UploadedImage, to_identity

#: Identities on a page when the request names no ``limit``.
DEFAULT_PAGE_LIMIT = 100

# The names and faces of the watch list are biometric personal data: admin keys only.
router = APIRouter(
    tags=["gallery"],
    responses={**AUTH_ERRORS, **INTERNAL_ERROR},
    dependencies=requires("admin"),
)

Images = Annotated[list[UploadFile], File(description="Images, exactly one face each.")]


async def _read_uploads(images: list[UploadFile]) -> list[UploadedImage]:
    return [
        UploadedImage(data=await upload.read(), label=upload.filename or f"#{index}")
        for index, upload in enumerate(images)
    ]


@router.post(
    "/v1/identities",
    operation_id="enrollIdentity",
    response_model=schemas.Identity,
    status_code=201,
    responses={**ERRORS, **DUPLICATE_NAME},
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
    images: Images,
    service: Service,
    runtime: Runtime,
) -> schemas.Identity:
    uploads = await _read_uploads(images)
    validate_name(name)  # 422 before any waiting or model work
    pixels = await run_in_threadpool(service.enrollment_pixels, uploads)
    return await runtime.admitted(pixels, service.enroll, name, uploads)


# Plain def: FastAPI runs these in its thread pool, so that a store read (SQLite, or a
# round trip to PostgreSQL) never blocks the event loop.
@router.get(
    "/v1/identities",
    operation_id="listIdentities",
    response_model=schemas.IdentityPage,
    responses=ERRORS,
)
def list_identities(
    gallery: GalleryDep,
    runtime: Runtime,
    limit: Annotated[
        int, Query(ge=1, le=MAX_PAGE_LIMIT, description="Identities on this page, at most.")
    ] = DEFAULT_PAGE_LIMIT,
    cursor: Annotated[
        str | None,
        Query(
            max_length=512,
            description="``next_cursor`` of the previous page; absent for the first page.",
        ),
    ] = None,
) -> schemas.IdentityPage:
    """Cursor paging: an identity that exists for the whole walk is on exactly one page,
    whatever is enrolled or deleted meanwhile. Cursors are signed (server/cursors.py): one
    not handed out is 400 ``invalid_cursor``."""
    key = cursor_key(runtime.keys)
    after = verify_cursor(key, cursor) if cursor is not None else None
    records, next_cursor = gallery.list_page(limit, after)
    return schemas.IdentityPage(
        identities=[to_identity(record) for record in records],
        next_cursor=sign_cursor(key, next_cursor) if next_cursor is not None else None,
        total=gallery.count(),
    )


@router.get(
    "/v1/identities/{identity_id}",
    operation_id="getIdentity",
    response_model=schemas.Identity,
    responses=ERRORS,
)
def get_identity(identity_id: str, gallery: GalleryDep) -> schemas.Identity:
    return to_identity(gallery.get(identity_id))


@router.post(
    "/v1/identities/{identity_id}/images",
    operation_id="addIdentityImages",
    response_model=schemas.Identity,
    responses=ERRORS,
)
async def add_images(
    identity_id: str, images: Images, service: Service, runtime: Runtime
) -> schemas.Identity:
    uploads = await _read_uploads(images)
    await run_in_threadpool(runtime.gallery.get, identity_id)  # 404 before any waiting
    pixels = await run_in_threadpool(service.enrollment_pixels, uploads)
    return await runtime.admitted(pixels, service.add_images, identity_id, uploads)


@router.delete(
    "/v1/identities/{identity_id}",
    operation_id="deleteIdentity",
    status_code=204,
    responses=ERRORS,
)
async def delete_identity(identity_id: str, runtime: Runtime) -> Response:
    # Deleting needs no model: it works while they load (the gauges are set once they are).
    await run_in_threadpool(runtime.gallery.delete, identity_id)
    if runtime.service is not None:
        runtime.service.refresh_gallery_metrics()
    return Response(status_code=204)
