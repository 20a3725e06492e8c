"""Structured logs to stdout, configured once in the factory, a request id on every line
(STYLE 14)."""

from __future__ import annotations

import datetime as dt
import json
import logging
import sys
import time
import uuid

import structlog
from flask import Flask, Response, g, request

_configured = False
_json_lines = True
_access = logging.getLogger("avreg.access")


def log_access(method: str, path: str, status: int, ms: float, request_id: str) -> None:
    """One access-log line per request (also used by the latest-photo fast path)."""
    if not _access.isEnabledFor(logging.INFO):
        return
    fields = {
        "event": "request",
        "method": method,
        "path": path,
        "status": status,
        "ms": round(ms, 2),
        "request_id": request_id,
        "level": "info",
        "timestamp": dt.datetime.now(dt.UTC).isoformat(),
    }
    if _json_lines:
        _access.info(json.dumps(fields))
    else:
        _access.info(" ".join(f"{k}={v}" for k, v in fields.items()))


def configure_logging(app: Flask) -> None:
    global _configured
    level = getattr(logging, str(app.config["LOG_LEVEL"]).upper(), logging.INFO)
    if not _configured:
        renderer = (
            structlog.processors.JSONRenderer()
            if app.config["JSON_LOGS"]
            else structlog.dev.ConsoleRenderer(colors=False)
        )
        shared = [
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
        ]
        structlog.configure(
            processors=[*shared, structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
            logger_factory=structlog.stdlib.LoggerFactory(),
            cache_logger_on_first_use=True,
        )
        handler = logging.StreamHandler(sys.stdout)
        handler.setFormatter(
            structlog.stdlib.ProcessorFormatter(
                foreign_pre_chain=shared,
                processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, renderer],
            )
        )
        root = logging.getLogger()
        root.handlers[:] = [handler]
        # The access log is on every request's path: one json.dumps per line, same shape
        # as the structlog lines, without the processor chain.
        access_handler = logging.StreamHandler(sys.stdout)
        access_handler.setFormatter(logging.Formatter("%(message)s"))
        access_logger = logging.getLogger("avreg.access")
        access_logger.handlers[:] = [access_handler]
        access_logger.propagate = False
        logging.getLogger("alembic").setLevel(logging.WARNING)
        _configured = True
    logging.getLogger().setLevel(level)
    global _json_lines
    _json_lines = bool(app.config["JSON_LOGS"])

    @app.before_request
    def _bind_request_id() -> None:
        rid = request.headers.get("X-Request-ID") or uuid.uuid4().hex[:16]
        g.request_id = rid[:64]
        g.started = time.perf_counter()
        structlog.contextvars.clear_contextvars()
        structlog.contextvars.bind_contextvars(request_id=g.request_id)

    @app.after_request
    def _log_request(response: Response) -> Response:
        response.headers["X-Request-ID"] = g.get("request_id", "")
        if request.path != "/health":
            started = g.get("started", time.perf_counter())
            log_access(
                request.method,
                request.path,
                response.status_code,
                (time.perf_counter() - started) * 1000,
                g.get("request_id", ""),
            )
        return response
