"""`GET /metrics` (Prometheus text format) and the request hooks that feed it.

Protection: a scrape is let in without a token when it comes straight from an address in
`METRICS_ALLOW` (CIDRs, comma-separated; default loopback only) and carries no
`X-Forwarded-For` (a request relayed by a proxy is judged by its token alone, since the
proxy's own loopback address says nothing about the client). Any other scrape needs
`Authorization: Bearer <token>` of a role that includes `METRICS_ROLE` (default viewer).
"""

from __future__ import annotations

import ipaddress
import time
from typing import Any

from flask import Flask, Response, current_app, g, request

from app.extensions import db
from services import metrics

UNMATCHED = "<unmatched>"
PHOTO_UPLOADS = frozenset({"api.upload_photo", "api.upload_hdr"})


def init_app(app: Flask) -> None:
    app.extensions["metrics_collector"] = metrics.DatabaseCollector(
        db.session_factory(app), queue_pending=_queue_pending(app)
    )
    app.extensions["metrics_allow"] = parse_allow(app.config["METRICS_ALLOW"])

    @app.before_request
    def _start_clock() -> None:
        g.metrics_started = time.perf_counter()

    @app.after_request
    def _observe(response: Response) -> Response:
        started = g.pop("metrics_started", None)
        if started is None:
            return response
        rule = request.url_rule.rule if request.url_rule is not None else UNMATCHED
        metrics.observe_request(
            rule, request.method, response.status_code, time.perf_counter() - started
        )
        if request.endpoint in PHOTO_UPLOADS:
            metrics.observe_photo_upload(response.status_code)
        return response


def _queue_pending(app: Flask) -> Any:
    queue = app.extensions.get("jobs")
    if queue is None or queue.immediate:
        return None

    def pending() -> int | None:
        try:
            return int(queue.huey.pending_count())
        except Exception:  # noqa: BLE001  (a queue that does not answer has no count)
            return None

    return pending


def parse_allow(value: str | list[str] | None) -> tuple[Any, ...]:
    from app.config import ConfigError

    items = value.split(",") if isinstance(value, str) else list(value or [])
    networks = []
    for item in (i.strip() for i in items):
        if not item:
            continue
        try:
            networks.append(ipaddress.ip_network(item, strict=False))
        except ValueError as exc:
            raise ConfigError(f"METRICS_ALLOW: {item!r} is not an address or CIDR") from exc
    return tuple(networks)


def _allowed_by_address() -> bool:
    if "X-Forwarded-For" in request.headers or "Forwarded" in request.headers:
        return False
    try:
        address = ipaddress.ip_address(request.remote_addr or "")
    except ValueError:
        return False
    return any(address in net for net in current_app.extensions["metrics_allow"])


def scrape() -> Response:
    """The view behind `/metrics` and `/api/v1/metrics`."""
    from app.auth import principal_cache
    from app.errors import problem
    from services.auth import authenticate_token

    if not _allowed_by_address():
        header = request.headers.get("Authorization", "")
        if not header.startswith("Bearer "):
            return problem(
                401,
                "metrics need a bearer token, or a scrape from an address in METRICS_ALLOW",
                headers={"WWW-Authenticate": "Bearer"},
            )
        principal = authenticate_token(db.session, header[7:].strip(), principal_cache())
        if principal is None:
            return problem(
                401, "the token is unknown or revoked", headers={"WWW-Authenticate": "Bearer"}
            )
        role = current_app.config["METRICS_ROLE"]
        if role not in principal.roles:
            return problem(403, f"metrics need the {role} role")
    body, content_type = metrics.exposition(current_app.extensions["metrics_collector"])
    return Response(body, content_type=content_type, headers={"Cache-Control": "no-store"})
