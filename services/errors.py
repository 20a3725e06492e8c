"""Domain exceptions. The web layer maps them to RFC 9457 problem+json (app/errors.py)."""

from __future__ import annotations


class DomainError(Exception):
    """Base class: `status` is the HTTP status the web layer should answer with."""

    status = 400
    title = "Bad request"

    def __init__(self, detail: str, *, field: str | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.field = field


class NotFound(DomainError):
    status = 404
    title = "Not found"


class Conflict(DomainError):
    status = 409
    title = "Conflict"


class InvalidInput(DomainError):
    """Well-formed input that the domain cannot accept (degenerate geometry, bad mapping…)."""

    status = 422
    title = "Unprocessable content"


class Forbidden(DomainError):
    status = 403
    title = "Forbidden"


class PayloadTooLarge(DomainError):
    status = 413
    title = "Content too large"
