"""One error shape for the whole API: RFC 9457 application/problem+json (STYLE 5)."""

from __future__ import annotations

import logging
from typing import Any

from apiflask import APIFlask
from apiflask.exceptions import HTTPError
from flask import Response, has_request_context, json, request
from sqlalchemy.exc import DataError, DBAPIError, IntegrityError, InterfaceError, OperationalError
from werkzeug.exceptions import HTTPException

from app.extensions import db
from models.base import UnstorableValue
from services.errors import DomainError
from services.geometry.errors import GeometryError

log = logging.getLogger(__name__)

PROBLEM_TYPE_BASE = "https://avreg.invalid/problems/"
PROBLEM_MIMETYPE = "application/problem+json"

_TITLES = {
    400: "Bad request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not found",
    405: "Method not allowed",
    409: "Conflict",
    413: "Content too large",
    415: "Unsupported media type",
    422: "Unprocessable content",
    429: "Too many requests",
    500: "Internal server error",
    503: "Service unavailable",
}
_SLUGS = {
    400: "bad-request",
    401: "unauthorized",
    403: "forbidden",
    404: "not-found",
    405: "method-not-allowed",
    409: "conflict",
    413: "content-too-large",
    415: "unsupported-media-type",
    422: "validation-error",
    429: "too-many-requests",
    500: "internal-error",
    503: "unavailable",
}


def problem(
    status: int,
    detail: str,
    *,
    errors: list[dict[str, str]] | None = None,
    title: str | None = None,
    headers: dict[str, str] | None = None,
    slug: str | None = None,
) -> Response:
    body: dict[str, Any] = {
        "type": PROBLEM_TYPE_BASE + (slug or _SLUGS.get(status, "error")),
        "title": title or _TITLES.get(status, "Error"),
        "status": status,
        "detail": detail,
        "instance": request.path,
    }
    if errors is not None:
        body["errors"] = errors
    response = Response(json.dumps(body), status=status, mimetype=PROBLEM_MIMETYPE)
    for key, value in (headers or {}).items():
        response.headers[key] = value
    return response


BODY_LOCATIONS = ("json", "files", "form", "form_and_files", "json_or_form")


def _flatten_validation(detail: Any) -> list[dict[str, str]]:
    """APIFlask gives {location: {field.path: [messages]}}; RFC 9457 extension `errors`."""
    out: list[dict[str, str]] = []
    if isinstance(detail, dict):
        for location, fields in detail.items():
            if isinstance(fields, dict):
                for field, messages in fields.items():
                    msgs = messages if isinstance(messages, list) else [messages]
                    name = field if location in BODY_LOCATIONS else f"{location}.{field}"
                    for message in msgs:
                        out.append({"field": str(name), "message": str(message)})
            else:
                out.append({"field": str(location), "message": str(fields)})
    return out


def _is_admin_page() -> bool:
    """A request for the operators' HTML pages (not the JSON API they call)."""
    return request.path.startswith("/admin") if has_request_context() else False


def _admin_error(status: int, detail: str, headers: dict[str, str] | None = None) -> Response:
    from flask import render_template

    title = _TITLES.get(status, "Error")
    if status == 400 and "CSRF" in detail:
        detail += " Reload the page and try again."
    html = render_template("admin/error.html", status=status, title=title, detail=detail)
    response = Response(html, status=status, mimetype="text/html")
    for key, value in (headers or {}).items():
        response.headers[key] = value
    return response


def _safe_rollback() -> None:
    try:
        db.rollback()
    except Exception:  # noqa: BLE001  (the connection is gone; the session is discarded)
        log.debug("rollback failed on a lost connection", exc_info=True)


def register_error_handlers(app: APIFlask) -> None:
    @app.error_processor
    def _apiflask_error(error: HTTPError) -> Response:
        # APIFlask routes its validation, auth (Flask-HTTPAuth) and HTTPError aborts here.
        db.rollback()
        headers = dict(error.headers or {})
        if error.status_code == 401:
            headers.setdefault("WWW-Authenticate", 'Bearer realm="api"')
        if error.detail and error.status_code in (400, 422):
            errors = _flatten_validation(error.detail)
            fields = ", ".join(sorted({e["field"] for e in errors})) or "request"
            return problem(
                error.status_code, f"invalid input: {fields}", errors=errors, headers=headers
            )
        message = str(error.message or _TITLES.get(error.status_code, "Error"))
        if error.status_code == 401 and message == "Unauthorized":
            message = "a valid bearer token is required (Authorization: Bearer <token>)"
        if error.status_code == 403 and message == "Forbidden":
            message = "this token's role may not do this"
        return problem(error.status_code, message, headers=headers)

    @app.errorhandler(DomainError)
    def _domain_error(error: DomainError) -> Response:
        db.rollback()
        if _is_admin_page():
            return _admin_error(error.status, error.detail)
        errors = [{"field": error.field, "message": error.detail}] if error.field else None
        return problem(error.status, error.detail, errors=errors, title=error.title)

    @app.errorhandler(GeometryError)
    def _geometry_error(error: GeometryError) -> Response:
        db.rollback()
        field = error.field or "keypoints"
        return problem(422, str(error), errors=[{"field": field, "message": str(error)}])

    @app.errorhandler(UnstorableValue)
    def _unstorable(error: UnstorableValue) -> Response:
        db.rollback()
        if _is_admin_page():
            return _admin_error(422, str(error))
        return problem(422, str(error), errors=[{"field": error.field, "message": error.message}])

    @app.errorhandler(DataError)
    def _data_error(error: DataError) -> Response:
        # The backend refused a value that got past validation and models/base.py's check.
        db.rollback()
        log.warning("data error: %s", error.orig)
        return problem(
            422,
            "a value does not fit its column",
            errors=[{"field": "body", "message": str(error.orig).splitlines()[0][:200]}],
        )

    @app.errorhandler(OperationalError)
    @app.errorhandler(InterfaceError)
    def _database_unavailable(error: DBAPIError) -> Response:
        # The database is down or unreachable (or SQLite stayed locked past its busy
        # timeout): nothing was written; the client may retry.
        _safe_rollback()
        log.error("database unavailable: %s", str(error.orig).splitlines()[0][:200])
        return problem(
            503,
            "the database is unavailable; nothing was changed, retry shortly",
            headers={"Retry-After": "5"},
        )

    @app.errorhandler(IntegrityError)
    def _integrity_error(error: IntegrityError) -> Response:
        db.rollback()
        log.info("integrity error: %s", error.orig)
        return problem(409, "the request conflicts with existing data (a unique name is taken?)")

    @app.errorhandler(HTTPException)
    def _werkzeug_error(error: HTTPException) -> Response:
        db.rollback()
        status = error.code or 500
        detail = error.description or _TITLES.get(status, "Error")
        # Keep what the exception says about itself (Allow, Content-Range, Retry-After…).
        headers = {k: v for k, v in error.get_headers() if k.lower() != "content-type"}
        if _is_admin_page():
            return _admin_error(status, detail, headers)
        return problem(status, detail, headers=headers)

    @app.errorhandler(Exception)
    def _unexpected(error: Exception) -> Response:
        db.rollback()
        log.exception("unhandled error")
        return problem(500, "an unexpected error occurred; it has been logged")
