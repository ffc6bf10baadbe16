"""What the OpenAPI document says about responses and bodies shared by several routes."""

from __future__ import annotations

from typing import Any

from activeface.server import schemas
from activeface.server.imaging import SUPPORTED_TYPES


def _error(description: str) -> dict[str, Any]:
    return {"model": schemas.ErrorResponse, "description": description}


INTERNAL_ERROR: dict[int | str, dict[str, Any]] = {
    500: _error("A server bug (logged server-side; no traceback in the body)")
}
"""Declared on every route (each router's ``responses``): any route may meet a bug."""

AUTH_ERRORS: dict[int | str, dict[str, Any]] = {
    401: _error("No API key (`missing_api_key`), or an expired dashboard session"),
    403: _error("A key nobody holds (`wrong_api_key`), or one of another scope "
                "(`insufficient_scope`)"),
}  # fmt: skip
"""Declared by every router that needs a key (docs/api.md, Keys)."""

ERRORS: dict[int | str, dict[str, Any]] = {
    status: _error(description)
    for status, description in {
        404: "Not found",
        413: "Body or image too large",
        415: "Unsupported image type",
        422: "Undecodable image or invalid request",
        503: "Models still loading",
    }.items()
}
"""The other client errors of the recognition and gallery routes, each a JSON error body."""

DUPLICATE_NAME: dict[int | str, dict[str, Any]] = {409: _error("Duplicate identity name")}

IMAGE_BODY: dict[str, Any] = {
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
"""The request body of identify and detect, which read it themselves (raw or multipart)."""
