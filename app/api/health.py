"""Liveness and readiness; no token needed (DESIGN §4)."""

from __future__ import annotations

from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from app.api import bp
from app.api.schemas import HealthOut
from app.extensions import db, limiter

VERSION = "0.1.0"


def health_status() -> tuple[dict[str, str], int]:
    try:
        db.session.execute(text("SELECT 1"))
        database = "ok"
    except SQLAlchemyError:
        database = "unavailable"
    status = "ok" if database == "ok" else "degraded"
    body = {
        "status": status,
        "database": database,
        "rate_limit": rate_limit_status(),
        "version": VERSION,
    }
    return body, (200 if status == "ok" else 503)


def rate_limit_status() -> str:
    """The sign-in counters' storage: "ok", or "degraded: …" while Redis does not answer
    and the database counts instead (sign-in works; the server stays ready, so no 503)."""
    try:
        storage = limiter.storage
    except AttributeError:  # the limiter was never bound
        return "ok"
    status = getattr(storage, "status", None)
    return str(status()) if callable(status) else "ok"


@bp.get("/health")
@bp.output(HealthOut)
@bp.doc(
    responses={
        200: 'ready (`rate_limit` may say "degraded: …": Redis is down, the database counts)',
        503: "the database does not answer",
    }
)
def health() -> tuple[dict[str, str], int]:
    """Liveness and readiness."""
    return health_status()
