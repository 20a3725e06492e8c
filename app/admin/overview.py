"""The overview wall's data (issue 15 §1): one JSON read of the camera wall, the asset
state board, the alarm summary and health, re-read by static/admin/overview.js whenever the
event stream says something changed (services/overview.py assembles it)."""

from __future__ import annotations

import datetime as dt
from typing import Any

from flask import current_app, jsonify
from flask.typing import ResponseReturnValue
from flask_login import login_required
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from app.admin import bp
from app.extensions import db
from models.base import utcnow
from services import overview
from services.alarms.settings import settings_for


def _database() -> str:
    try:
        db.session.execute(text("SELECT 1"))
        return "ok"
    except SQLAlchemyError:
        return "unavailable"


def _storage() -> str:
    from services.photos.storage import StorageError

    try:
        current_app.extensions["storage"].exists("health/probe")
        return "ok"
    except (StorageError, OSError) as exc:
        return f"unavailable: {exc}"


def _queue() -> tuple[int | None, bool]:
    queue = current_app.extensions.get("jobs")
    if queue is None or queue.immediate:
        return None, True
    try:
        return int(queue.huey.pending_count()), False
    except Exception:  # noqa: BLE001  (a queue that does not answer has no count)
        return None, False


def _iso(value: Any) -> Any:
    """Times as ISO 8601 UTC (Flask would write HTTP dates), everywhere in the answer."""
    if isinstance(value, dt.datetime):
        return value.astimezone(dt.UTC).isoformat().replace("+00:00", "Z")
    if isinstance(value, dict):
        return {k: _iso(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_iso(v) for v in value]
    return value


@bp.get("/overview.json")
@login_required
def overview_data() -> ResponseReturnValue:
    now = utcnow()
    session = db.session
    pending, immediate = _queue()
    body: dict[str, Any] = {
        "now": now,
        "stale_after_s": settings_for(session).image_stale_s,
        "cameras": overview.camera_wall(
            session, now=now, stale_s=settings_for(session).image_stale_s
        ),
        "sites": overview.asset_board(session, now=now),
        "alarms": overview.alarm_summary(session, now=now),
        "health": overview.health(
            session,
            now=now,
            database=_database(),
            storage=_storage(),
            queue_pending=pending,
            immediate_jobs=immediate,
        ),
    }
    response = jsonify(_iso(body))
    response.headers["Cache-Control"] = "no-store"
    return response
