"""Liveness and readiness; no token needed (DESIGN §4)."""

from __future__ import annotations

from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from app.api import bp
from app.api.schemas import HealthOut
from app.extensions import db

VERSION = "0.1.0"


def health_status() -> tuple[dict[str, str], int]:
    try:
        db.session.execute(text("SELECT 1"))
        database = "ok"
    except SQLAlchemyError:
        database = "unavailable"
    status = "ok" if database == "ok" else "degraded"
    return {"status": status, "database": database, "version": VERSION}, (
        200 if status == "ok" else 503
    )


@bp.get("/health")
@bp.output(HealthOut)
@bp.doc(responses={200: "ready", 503: "the database does not answer"})
def health() -> tuple[dict[str, str], int]:
    """Liveness and readiness."""
    return health_status()
