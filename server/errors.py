"""Typed errors of the recognition service; each maps to one HTTP status and a JSON error body."""

from __future__ import annotations


class ApiError(Exception):
    """An error a client can act on. Rendered as ``{"error": {"code", "message", "details"}}``."""

    status_code: int = 400
    code: str = "bad_request"

    def __init__(
        self, message: str, *, details: list[dict[str, str | int | None]] | None = None
    ) -> None:
        super().__init__(message)
        self.message = message
        self.details = details

    @property
    def headers(self) -> dict[str, str]:
        """Extra response headers (e.g. ``Retry-After``)."""
        return {}


class PayloadTooLarge(ApiError):
    status_code = 413
    code = "payload_too_large"


class ImageTooLarge(ApiError):
    status_code = 413
    code = "image_too_large"


class UnsupportedMediaType(ApiError):
    status_code = 415
    code = "unsupported_media_type"


class UndecodableImage(ApiError):
    status_code = 422
    code = "undecodable_image"


class EnrollmentRejected(ApiError):
    status_code = 422
    code = "enrollment_rejected"


class InvalidParameter(ApiError):
    """A request parameter outside the bounds this server sets (its settings)."""

    status_code = 422
    code = "invalid_parameter"


class InvalidName(ApiError):
    status_code = 422
    code = "invalid_name"


class MissingApiKey(ApiError):
    status_code = 401
    code = "missing_api_key"


class WrongApiKey(ApiError):
    status_code = 403
    code = "wrong_api_key"


class InsufficientScope(ApiError):
    """A valid key of a scope that does not cover the route."""

    status_code = 403
    code = "insufficient_scope"


class WrongToken(ApiError):
    """A dashboard token or cookie that is tampered, foreign, or of a revoked key."""

    status_code = 403
    code = "wrong_token"


class ExpiredToken(ApiError):
    status_code = 401
    code = "expired_token"


class IdentityNotFound(ApiError):
    status_code = 404
    code = "identity_not_found"


class DuplicateName(ApiError):
    status_code = 409
    code = "duplicate_name"


class NotReady(ApiError):
    status_code = 503
    code = "not_ready"


class RequestTimeout(ApiError):
    status_code = 408
    code = "request_timeout"

    @property
    def headers(self) -> dict[str, str]:
        return {"Connection": "close"}  # the rest of the body may still be on its way


class Overloaded(ApiError):
    """Too many images wait for processing: come back after ``retry_after_s``."""

    status_code = 503
    code = "overloaded"

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s

    @property
    def headers(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}
