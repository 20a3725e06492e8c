"""The API's front door: `GET /api/v1` (and `/api/v1/`) lists where things are; no token."""

from __future__ import annotations

from typing import Any

from flask import current_app, jsonify, url_for
from flask.typing import ResponseReturnValue

from app.api import bp
from app.api.health import VERSION
from app.api.schemas import ApiIndexOut

# Endpoint → the link's name in the answer; url_for keeps them right under any mount point.
_LINKS = {
    "openapi": "openapi.spec",
    "openapi_30": "api.openapi_30",
    "docs": "openapi.docs",
    "health": "api.health",
    "sites": "api.list_sites",
    "cameras": "api.list_cameras",
    "alarms": "api.list_alarms",
    "scada_report": "api.scada_report",
    "events": "api.poll_events",
    "event_stream": "api.stream_events",
}


@bp.get("/", strict_slashes=False)
@bp.output(ApiIndexOut)
@bp.doc(
    summary="API index",
    description="Links to the spec, the docs, health and the main "
    "collections. No token needed; the collections need `Authorization: Bearer <token>`.",
)
def api_index() -> dict[str, Any]:
    """API index."""
    return {
        "name": "avreg",
        "version": VERSION,
        "auth": "Authorization: Bearer <token>",
        "links": {name: url_for(endpoint) for name, endpoint in _LINKS.items()},
    }


@bp.get("/openapi-3.0.json")
@bp.doc(hide=True)  # like the 3.1 document's own route: a spec does not list itself
def openapi_30() -> ResponseReturnValue:
    """The 3.1 document rendered as OpenAPI 3.0.3 (app/openapi30.py), for generators that do
    not read 3.1. No token, like /api/v1/openapi.json."""
    from app.openapi30 import to_openapi30

    spec = current_app._get_spec("json")  # type: ignore[attr-defined]  (APIFlask's cache)
    cached = current_app.extensions.get("openapi_30")
    if cached is None or cached[0] is not spec:
        cached = (spec, to_openapi30(spec))
        current_app.extensions["openapi_30"] = cached
    response = jsonify(cached[1])
    response.mimetype = current_app.config["JSON_SPEC_MIMETYPE"]
    return response
