"""The API's front door: `GET /api/v1` (and `/api/v1/`) lists where things are; no token."""

from __future__ import annotations

from typing import Any

from flask import url_for

from app.api import bp
from app.api.health import VERSION
from app.api.schemas import ApiIndexOut

# Endpoint → the link's name in the answer; url_for keeps them right under any mount point.
_LINKS = {
    "openapi": "openapi.spec",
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
