"""The event log over HTTP: long-poll and Server-Sent Events, replay by Last-Event-ID."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from app.extensions import db
from services import events

PROBLEM = "application/problem+json"


_publishers: list[threading.Thread] = []


@pytest.fixture(autouse=True)
def _events_app(app: Any) -> Iterator[None]:
    """The documented limits whatever AVREG_EVENTS_* says; no thread outlives the test."""
    app.config.update(EVENTS_STREAM_MAX_S=None, EVENTS_WAIT_MAX_S=30.0, EVENTS_KEEPALIVE_S=15.0)
    yield
    while _publishers:
        _publishers.pop().join(5)
    app.extensions["events"].stop()
    assert not app.extensions["events"].threads()


def publish(app: Any, type: str = "photo.created", **data: Any) -> int:
    with app.app_context(), db.unit_of_work() as session:
        return events.publish(session, type, data).id


def publish_later(app: Any, delay_s: float, type: str = "photo.created", **data: Any) -> None:
    def run() -> None:
        time.sleep(delay_s)
        publish(app, type, **data)

    thread = threading.Thread(target=run, daemon=True)
    _publishers.append(thread)
    thread.start()


def parse_sse(text: str) -> list[dict[str, Any]]:
    """Messages as a client parses them: blocks separated by blank lines."""
    out = []
    for block in text.split("\n\n"):
        if not block:
            continue
        message: dict[str, Any] = {"comments": []}
        for line in block.split("\n"):
            if line.startswith(":"):
                message["comments"].append(line[1:].strip())
            else:
                key, _, value = line.partition(": ")
                message[key] = value
        out.append(message)
    return out


def event_messages(text: str) -> list[dict[str, Any]]:
    return [m for m in parse_sse(text) if "id" in m]


# ---- long-poll --------------------------------------------------------------------------------


def test_long_poll_returns_at_once_when_events_exist(app, api):
    first = publish(app, photo_id=1)
    second = publish(app, "registration.updated", camera_id=2)
    started = time.monotonic()
    r = api.get(f"/events?after={first - 1}&wait=10", role="viewer")
    assert r.status_code == 200, r.get_json()
    assert time.monotonic() - started < 1.0
    body = r.get_json()
    assert [e["id"] for e in body["items"]] == [first, second]
    assert body["items"][0]["type"] == "photo.created"
    assert body["items"][0]["data"] == {"photo_id": 1}
    assert (
        body["items"][1]["created_at"].endswith("Z") or "+00:00" in body["items"][1]["created_at"]
    )
    assert body["last_id"] == second
    page = api.get(f"/events?after={first - 1}&limit=1", role="viewer").get_json()
    assert [e["id"] for e in page["items"]] == [first] and page["last_id"] == first
    only = api.get("/events?after=0&types=registration.*", role="viewer").get_json()
    assert [e["id"] for e in only["items"]] == [second]


def test_long_poll_waits_for_an_event_from_another_thread(app, api):
    before = publish(app)
    publish_later(app, 0.4, alarm="x")
    started = time.monotonic()
    r = api.get(f"/events?after={before}&wait=10", role="viewer")
    elapsed = time.monotonic() - started
    body = r.get_json()
    assert r.status_code == 200 and len(body["items"]) == 1
    assert body["items"][0]["id"] == before + 1 == body["last_id"]
    assert 0.3 < elapsed < 2.0


def test_long_poll_times_out_with_no_items(app, api):
    last = publish(app)
    started = time.monotonic()
    body = api.get(f"/events?after={last}&wait=0.3", role="viewer").get_json()
    assert body == {"items": [], "last_id": last}
    assert 0.25 < time.monotonic() - started < 2.0
    # Without `after`: from now.
    assert api.get("/events", role="viewer").get_json() == {"items": [], "last_id": last}


@pytest.mark.parametrize(
    ("query", "field"),
    [("wait=-1", "wait"), ("wait=100", "wait"), ("after=abc", "after"), ("limit=0", "limit")],
)
def test_long_poll_validation_errors_name_the_field(api, query, field):
    r = api.get(f"/events?{query}", role="viewer")
    assert r.status_code == 422 and r.mimetype == PROBLEM
    body = r.get_json()
    assert body["status"] == 422
    assert [e["field"].split(".")[-1] for e in body["errors"]] == [field]


def test_bad_types_filter_is_422(api):
    r = api.get("/events?types=photo.created,DROP%20TABLE", role="viewer")
    assert r.status_code == 422 and r.mimetype == PROBLEM


def test_events_need_a_token(api):
    for path in ("/events", "/events/stream?max_s=0.1"):
        r = api.get(path, role=None)
        assert r.status_code == 401 and r.mimetype == PROBLEM, path


# ---- Server-Sent Events ----------------------------------------------------------------------


def test_sse_messages_are_well_formed_and_replay_from_last_event_id(app, api):
    ids = [publish(app, n=i) for i in range(3)]
    ids.append(publish(app, "registration.updated", camera_id=9))
    r = api.get(f"/events/stream?after={ids[0] - 1}&max_s=0.3", role="viewer")
    assert r.status_code == 200
    assert r.mimetype == "text/event-stream"
    assert r.headers["Cache-Control"] == "no-cache"
    assert r.headers["X-Accel-Buffering"] == "no"
    text = r.get_data(as_text=True)
    assert text.startswith("retry: ")
    messages = event_messages(text)
    assert [int(m["id"]) for m in messages] == ids
    assert [m["event"] for m in messages] == ["photo.created"] * 3 + ["registration.updated"]
    assert [json.loads(m["data"]) for m in messages][:3] == [{"n": 0}, {"n": 1}, {"n": 2}]

    # A reconnect: the Last-Event-ID header wins over the URL's ?after= (EventSource keeps it).
    again = api.get(
        f"/events/stream?after={ids[0] - 1}&max_s=0.3",
        role="viewer",
        headers={"Last-Event-ID": str(ids[1])},
    )
    assert [int(m["id"]) for m in event_messages(again.get_data(as_text=True))] == ids[2:]

    filtered = api.get("/events/stream?after=0&max_s=0.3&types=registration.updated", role="viewer")
    assert [int(m["id"]) for m in event_messages(filtered.get_data(as_text=True))] == [ids[3]]


def test_sse_without_a_start_begins_now(app, api):
    publish(app)
    text = api.get("/events/stream?max_s=0.3", role="viewer").get_data(as_text=True)
    assert event_messages(text) == []


def test_sse_sends_keep_alives_when_idle(app, api):
    app.config["EVENTS_KEEPALIVE_S"] = 0.1
    # 2 s of stream for >= 2 keep-alives due every 0.1 s: a loaded machine (one measured 1 in
    # 0.5 s at load 10) still passes, a stream that sends none still fails.
    text = api.get("/events/stream?max_s=2", role="viewer").get_data(as_text=True)
    comments = [c for m in parse_sse(text) for c in m["comments"]]
    assert comments.count("keep-alive") >= 2


def test_sse_follows_live_events_in_order_exactly_once(app, api):
    start = publish(app)
    r = api.get(
        "/events/stream?max_s=3",
        role="viewer",
        headers={"Last-Event-ID": str(start)},
        buffered=False,
    )
    for i in range(3):
        publish_later(app, 0.2 + 0.2 * i, n=i)
    chunks = []
    received: dict[int, float] = {}
    started = time.monotonic()
    for chunk in r.response:
        chunks.append(chunk.decode() if isinstance(chunk, bytes) else chunk)
        for m in event_messages("".join(chunks)):
            received.setdefault(int(m["id"]), time.monotonic() - started)
        if len(received) == 3:
            break
    r.close()
    assert sorted(received) == [start + 1, start + 2, start + 3]
    assert [int(m["id"]) for m in event_messages("".join(chunks))] == sorted(received)
    assert received[start + 3] < 2.0


def test_sse_bad_last_event_id_is_422(api):
    r = api.get("/events/stream?max_s=0.1", role="viewer", headers={"Last-Event-ID": "x1"})
    assert r.status_code == 422 and r.mimetype == PROBLEM
    assert r.get_json()["errors"][0]["field"] == "Last-Event-ID"


def test_calibration_emits_registration_updated(app, api):
    from tests.api.test_registration import build
    from tests.support.scenes import disconnector_scene

    _, _, cam = build(api, disconnector_scene(seed=3, focal_scale=1.8))
    after = api.get("/events", role="viewer").get_json()["last_id"]
    reg = api.post(f"/cameras/{cam['id']}/calibrate", json={}, role="operator").get_json()
    body = api.get(f"/events?after={after}&types=registration.updated", role="viewer").get_json()
    assert len(body["items"]) == 1
    data = body["items"][0]["data"]
    assert data["camera_id"] == cam["id"] and data["registration_id"] == reg["id"]
    assert data["method"] == reg["method"]
    assert data["d_pnp"] == pytest.approx(reg["d_pnp"])
    assert data["focal_length_scale"] == pytest.approx(reg["focal_length_scale"])


def test_openapi_documents_the_stream_as_text_event_stream(client):
    spec = client.get("/api/v1/openapi.json").get_json()
    stream = spec["paths"]["/api/v1/events/stream"]["get"]
    assert "text/event-stream" in stream["responses"]["200"]["content"]
    poll = spec["paths"]["/api/v1/events"]["get"]
    names = {p["name"] for p in poll["parameters"]}
    assert {"after", "wait", "limit", "types"} <= names


def test_ids_beyond_64_bits_are_refused_not_overflowed(api):
    big = str(2**64)
    r = api.get(f"/events?after={big}", role="viewer")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "query.after"
    r = api.get("/events/stream?max_s=0.1", role="viewer", headers={"Last-Event-ID": big})
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "Last-Event-ID"
