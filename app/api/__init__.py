"""The JSON API for machines, base /api/v1 (DESIGN §6)."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from apiflask import APIBlueprint
from flask import Response, current_app, request

bp = APIBlueprint("api", __name__, url_prefix="/api/v1", tag="api")


def accepts_multipart(
    view: Callable[..., Any] | None = None, *, limit_key: str = "MAX_CONTENT_LENGTH"
) -> Any:
    """Mark a view (put it right under the route decorator) as taking multipart uploads of
    at most `config[limit_key]` bytes in all."""

    def mark(fn: Callable[..., Any]) -> Callable[..., Any]:
        fn._accepts_multipart = True  # type: ignore[attr-defined]
        fn._body_limit_key = limit_key  # type: ignore[attr-defined]
        return fn

    return mark(view) if view is not None else mark


def body_limit(limit_key: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """A JSON route that documents a larger body than JSON_MAX_BYTES (put it under the route)."""

    def mark(fn: Callable[..., Any]) -> Callable[..., Any]:
        fn._body_limit_key = limit_key  # type: ignore[attr-defined]
        return fn

    return mark


BODY_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


@bp.before_request
def _guard_request() -> Response | None:
    """Every API request, before a byte of its body is read: authenticate and authorise
    from the headers (or the session cookie), then cap the body by the route's limit (by
    Content-Length at once, and while streaming for chunked bodies), then parse it.

    Hostile input is cheap to refuse this way: a 36 MiB body without a token is answered 401
    having read nothing, and one with a token 413 having read nothing (issue 12, item 1)."""
    from app.auth import preauthenticate
    from app.errors import problem

    view = current_app.view_functions.get(request.endpoint or "")
    if view is None or request.method == "OPTIONS":
        return None
    denied = preauthenticate(view)
    if denied is not None:
        return denied  # type: ignore[no-any-return]
    if request.method not in BODY_METHODS:
        return None
    multipart = getattr(view, "_accepts_multipart", False)
    key = getattr(view, "_body_limit_key", None) or (
        "MAX_CONTENT_LENGTH" if multipart else "JSON_MAX_BYTES"
    )
    limit = int(current_app.config[key])
    if request.content_length is not None and request.content_length > limit:
        return _too_large(f"{request.content_length} bytes", limit)
    # A chunked body has no length to check: werkzeug stops reading it one byte past the
    # cap (and multipart parsing raises a 413 there); JSON bodies are measured below.
    request.max_content_length = limit + 1 if request.content_length is None else limit
    if multipart:
        if request.mimetype != "multipart/form-data":
            return problem(415, f"send multipart/form-data, not {request.mimetype or 'nothing'}")
        return None
    if request.method == "DELETE" and not request.content_length:
        return None
    return _parse_json_body(limit)


def _too_large(size: str, limit: int) -> Response:
    from app.errors import problem

    return problem(
        413,
        f"the request body has {size}; this operation takes at most {limit} bytes",
        errors=[{"field": "body", "message": f"at most {limit} bytes"}],
    )


def _parse_json_body(limit: int) -> Response | None:
    # 415 for bodies that are not JSON; an empty body is an empty object, so the validator
    # names every missing field (instead of a bare 400).
    from app.errors import problem
    from services import safejson
    from services.errors import InvalidInput

    raw = request.get_data(cache=True)  # bounded by request.max_content_length
    if len(raw) > limit:
        return _too_large(f"more than {limit} bytes", limit)
    if not raw:
        request._cached_json = ({}, {})  # type: ignore[attr-defined]
        return None
    if not request.is_json:
        return problem(415, f"send application/json, not {request.mimetype or 'no content type'}")
    try:
        # 1e999 parses to inf here so that the schema names the field it was sent for.
        body = safejson.loads(raw, field="body", allow_non_finite=True)
    except InvalidInput as exc:
        return problem(
            400,
            f"the request body is not acceptable JSON: {exc.detail}",
            errors=[{"field": "body", "message": exc.detail}],
        )
    request._cached_json = (body, body)  # type: ignore[attr-defined]
    return None


from app.api import (  # noqa: E402,F401  (routes register on bp)
    alarms,
    cameras,
    control_points,
    dense,
    events,
    hdr,
    health,
    index,
    inference,
    jobs,
    localize,
    photos,
    point_clouds,
    rigs,
    scada,
    scene,
    sites,
    tokens,
    tours,
    users,
    views,
)

# Not in the list above: `annotations` is also the __future__ feature imported at the top, so
# `from app.api import annotations` would find that name and never load the module.
importlib.import_module("app.api.annotations")
