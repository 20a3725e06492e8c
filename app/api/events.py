"""The event log for clients (DESIGN §6): Server-Sent Events and long-poll, replay by id."""

from __future__ import annotations

import datetime as dt
import json
import re
import time
from collections.abc import Iterator
from typing import Any

from flask import Response, current_app, request
from pydantic import Field, field_validator

from app.api import bp
from app.api.schemas import In, Out
from app.auth import token_auth
from app.errors import problem
from app.extensions import db
from services import events, metrics

VIEW = {"roles": ["viewer"]}
_TYPE = re.compile(r"^[a-z][a-z0-9_]*(\.[a-z0-9_]+)*(\.\*)?$")


def _check_types(value: str | None) -> str | None:
    if value is None:
        return None
    for name in value.split(","):
        if not _TYPE.match(name.strip()):
            raise ValueError("comma-separated event types such as photo.created or alarm.*")
    return value


MAX_EVENT_ID = 2**63 - 1  # a 64-bit id column: beyond it no event can exist


class StreamQuery(In):
    after: int | None = Field(
        None,
        ge=0,
        le=MAX_EVENT_ID,
        description="start after this id (the Last-Event-ID header wins); default: now",
    )
    types: str | None = Field(
        None, max_length=1000, description="only these types, comma-separated; `alarm.*` works"
    )
    max_s: float | None = Field(None, gt=0, le=86400, description="end the stream after N s")

    _types = field_validator("types")(classmethod(lambda cls, v: _check_types(v)))


class EventsQuery(In):
    after: int | None = Field(
        None, ge=0, le=MAX_EVENT_ID, description="events after this id; default: now"
    )
    wait: float = Field(0, ge=0, le=30, description="seconds to wait when there is none yet")
    limit: int = Field(100, ge=1, le=1000)
    types: str | None = Field(
        None, max_length=1000, description="only these types, comma-separated; `alarm.*` works"
    )

    _types = field_validator("types")(classmethod(lambda cls, v: _check_types(v)))


class EventOut(Out):
    id: int
    type: str
    data: dict[str, Any]
    created_at: dt.datetime


class EventPage(Out):
    items: list[EventOut]
    last_id: int = Field(description="pass it as `after` next time (≥ the last item's id)")


SSE_DOC = {
    200: {
        "description": "`text/event-stream`: `id: <event id>`, `event: <type>`, "
        "`data: <the event's data as JSON>` per message, `: keep-alive` comments when idle. "
        "Reconnect with `Last-Event-ID` to get exactly the events after it.",
        # The schema of one message (as OpenAPI 3.2's itemSchema and SSE-aware tools read it).
        "content": {
            "text/event-stream": {
                "schema": {
                    "type": "object",
                    "required": ["data"],
                    "properties": {
                        "id": {"type": "string", "pattern": "^[0-9]+$"},
                        "event": {"type": "string"},
                        "data": {
                            "type": "string",
                            "description": "the event's data, a JSON object",
                            "contentMediaType": "application/json",
                        },
                        "retry": {"type": "integer"},
                    },
                }
            }
        },
    }
}


@bp.get("/events/stream")
@bp.auth_required(token_auth, **VIEW)
@bp.input(StreamQuery, location="query", arg_name="query")
@bp.doc(responses=SSE_DOC)
def stream_events(query: StreamQuery) -> Response:
    """Follow the event log live (Server-Sent Events), replaying from Last-Event-ID."""
    header = request.headers.get("Last-Event-ID", "").strip()
    if header and (not header.isdigit() or len(header) > 19 or int(header) > MAX_EVENT_ID):
        message = "Last-Event-ID must be an event id (a non-negative integer)"
        return problem(422, message, errors=[{"field": "Last-Event-ID", "message": message}])
    engine = db.engine()
    after = int(header) if header else query.after
    if after is None:
        after = events.read_latest_id(engine)
    cfg = current_app.config
    max_s = _capped(query.max_s, cfg["EVENTS_STREAM_MAX_S"])
    stream = _sse(
        events.follow(
            engine,
            current_app.extensions["events"],
            after,
            types=events.parse_types(query.types),
            batch=int(cfg["EVENTS_BATCH"]),
            tick_s=float(cfg["EVENTS_KEEPALIVE_S"]),
            deadline=None if max_s is None else time.monotonic() + max_s,
        ),
        retry_ms=int(cfg["EVENTS_RETRY_MS"]),
    )
    # No stream_with_context: the generator reads with its own short sessions, and the
    # request's session (used by the token check) is committed and closed at once.
    return Response(
        stream,
        mimetype="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


def _capped(value: float | None, cap: float | None) -> float | None:
    if cap is None:
        return value
    return float(cap) if value is None else min(value, float(cap))


def _sse(batches: Iterator[list[dict[str, Any]]], *, retry_ms: int) -> Iterator[str]:
    yield f"retry: {retry_ms}\n\n"
    live = False  # the first batch replays the backlog: its age is not fan-out lag
    for batch in batches:
        if not batch:
            live = True
            yield ": keep-alive\n\n"
        for event in batch:
            data = json.dumps(event["data"], separators=(",", ":"), ensure_ascii=False)
            yield f"id: {event['id']}\nevent: {event['type']}\ndata: {data}\n\n"
            if live:
                metrics.observe_event_lag(event.get("created_at"))
        live = True


@bp.get("/events")
@bp.auth_required(token_auth, **VIEW)
@bp.input(EventsQuery, location="query", arg_name="query")
@bp.output(EventPage)
def poll_events(query: EventsQuery) -> dict[str, Any]:
    """Long-poll the event log: at once if there are events after `after`, else wait."""
    # End the token check's transaction so no connection is held while waiting.
    db.commit()
    engine = db.engine()
    after = events.read_latest_id(engine) if query.after is None else query.after
    items, last_id = events.wait_for_events(
        engine,
        current_app.extensions["events"],
        after,
        limit=query.limit,
        types=events.parse_types(query.types),
        wait_s=_capped(query.wait, current_app.config["EVENTS_WAIT_MAX_S"]) or 0.0,
    )
    return {"items": items, "last_id": last_id}
