"""The JSON API for machines, base /api/v1 (DESIGN §6)."""

from __future__ import annotations

import importlib
import json
from collections.abc import Callable
from typing import Any

from apiflask import APIBlueprint
from flask import Response, current_app, request

bp = APIBlueprint("api", __name__, url_prefix="/api/v1", tag="api")


def accepts_multipart(view: Callable[..., Any]) -> Callable[..., Any]:
    """Mark a view (put it right under the route decorator) as taking multipart uploads."""
    view._accepts_multipart = True  # type: ignore[attr-defined]
    return view


@bp.before_request
def _json_bodies_only() -> Response | None:
    # 415 for bodies that are not JSON; an empty body is an empty object, so the validator
    # names every missing field (instead of a bare 400).
    from app.errors import problem

    if request.method not in ("POST", "PUT", "PATCH"):
        return None
    view = current_app.view_functions.get(request.endpoint or "")
    if getattr(view, "_accepts_multipart", False):
        if request.mimetype != "multipart/form-data":
            return problem(415, f"send multipart/form-data, not {request.mimetype or 'nothing'}")
        return None
    if not request.content_length and not request.get_data(cache=True):
        request._cached_json = ({}, {})  # type: ignore[attr-defined]
    elif not request.is_json:
        return problem(415, f"send application/json, not {request.mimetype or 'no content type'}")
    else:
        try:
            request._cached_json = (json.loads(request.get_data(cache=True)),) * 2  # type: ignore[attr-defined]
        except ValueError as exc:
            return problem(400, f"the request body is not valid JSON: {exc}")
    return None


from app.api import (  # noqa: E402,F401  (routes register on bp)
    alarms,
    cameras,
    control_points,
    events,
    hdr,
    health,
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
    users,
)

# Not in the list above: `annotations` is also the __future__ feature imported at the top, so
# `from app.api import annotations` would find that name and never load the module.
importlib.import_module("app.api.annotations")
