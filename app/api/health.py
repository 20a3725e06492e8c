"""Liveness and readiness; no token needed (DESIGN §4)."""

from __future__ import annotations

from flask import Response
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


METRICS_DOC = {
    200: {
        "description": "Prometheus text exposition format 0.0.4 (see the README's Metrics "
        "section for the metric names).",
        "content": {"text/plain; version=0.0.4": {"schema": {"type": "string"}}},
    },
    401: "no token, from an address outside METRICS_ALLOW",
    403: "the token's role does not include METRICS_ROLE",
}


@bp.get("/metrics")
@bp.doc(
    responses=METRICS_DOC,
    description="Request latencies per route, photo ingests and rejections, job durations "
    "and queue depth, event fan-out lag, alarms by state, SCADA last-update age per source "
    "and registration quality per camera, summed over every gunicorn worker and job worker. "
    "No token from an address in METRICS_ALLOW (default loopback) unless relayed by a proxy "
    "(X-Forwarded-For); otherwise a bearer token whose role includes METRICS_ROLE (viewer).",
)
def metrics() -> Response:
    """Prometheus metrics (also served at /metrics)."""
    from app.metrics import scrape

    return scrape()
