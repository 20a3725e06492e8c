"""SCADA push, the report, and the rejection log: every bad message is answered clearly and
recorded, never with a 5xx."""

from __future__ import annotations

import datetime as dt

import pytest

PROBLEM = "application/problem+json"


@pytest.fixture
def tagged(api):
    site = api.post("/sites", json={"name": "Sub", "kind": "substation"}).get_json()
    asset = api.post(
        f"/sites/{site['id']}/assets",
        json={"name": "Q1", "kind": "disconnector", "scada_tag": "Q1"},
    ).get_json()
    return site, asset


def rejections(api):
    r = api.get("/scada/rejections", role="operator")
    assert r.status_code == 200
    return r.get_json()["items"]


def test_push_by_word_and_by_double_point(api, tagged):
    now = dt.datetime.now(dt.UTC).isoformat()
    r = api.post(
        "/scada/states",
        json=[
            {"tag": "Q1", "state": "open", "source_time": now},
            {"tag": "Q1", "dbpos": 2, "quality": 0, "quality_kind": "opcua"},
        ],
        role="scada",
    )
    assert r.status_code == 200, r.get_json()
    body = r.get_json()
    assert body["accepted"] == 2
    assert [s["state"] for s in body["samples"]] == ["open", "closed"]
    report = api.get("/scada/report", role="viewer").get_json()
    (item,) = report["items"]
    expected = {
        "asset_id",
        "scada_tag",
        "scada_state",
        "scada_quality",
        "inferred_state",
        "angle_deg",
        "confidence",
        "photo_id",
        "consistent",
    }
    assert expected <= set(item)
    assert item["scada_state"] == "closed" and item["scada_quality"] == "good"
    assert item["inferred_state"] is None and item["consistent"] is None
    events = api.get("/events?after=0&types=scada.state", role="viewer").get_json()["items"]
    assert [e["data"]["state"] for e in events] == ["open", "closed"]


def test_roles(api, tagged):
    body = [{"tag": "Q1", "state": "open"}]
    assert api.post("/scada/states", json=body, role="viewer").status_code == 403
    assert api.post("/scada/states", json=body, role="operator").status_code == 403
    assert api.post("/scada/states", json=body, role="admin").status_code == 200
    assert api.get("/scada/rejections", role="viewer").status_code == 403
    assert api.post("/scada/states", json=body, role=None).status_code == 401


def _future(s):
    return (dt.datetime.now(dt.UTC) + dt.timedelta(seconds=s)).isoformat()


@pytest.mark.parametrize(
    ("item", "field", "words"),
    [
        ({"tag": "NOPE", "state": "open"}, "[1].tag", "unknown tag"),
        ({"tag": "Q1", "state": "ajar"}, "[1].state", "state must be one of"),
        ({"tag": "Q1", "dbpos": 4}, "[1].dbpos", "0..3"),
        ({"tag": "Q1", "dbpos": "2"}, "[1].dbpos", "0..3"),
        ({"tag": "Q1", "state": 1}, "[1].state", "state must be one of"),
        ({"tag": ["Q1"], "state": "open"}, "[1].tag", "non-empty string"),
        ({"tag": "Q1", "state": "open", "source_time": "yesterday"}, "[1].source_time", "ISO"),
        ({"tag": "Q1", "state": "open", "source_time": 5}, "[1].source_time", "ISO"),
        ({"tag": "Q1", "state": "open", "source_time": _future(3600)}, "[1].source_time", "future"),
        (
            {"tag": "Q1", "state": "open", "source_time": _future(-7 * 3600)},
            "[1].source_time",
            "stale",
        ),
        ({"tag": "Q1", "state": "open", "quality": "meh"}, "[1].quality", "quality"),
        ({"tag": "Q1"}, "[1].state", "exactly one"),
        ({"tag": "Q1", "state": "open", "extra": 1}, "[1].extra", "unknown field"),
        (42, "[1].item", "JSON object"),
    ],
)
def test_every_bad_item_is_refused_named_and_recorded(api, tagged, item, field, words):
    good = {"tag": "Q1", "state": "open"}
    r = api.post("/scada/states", json=[good, item], role="scada")
    assert r.status_code == 422 and r.mimetype == PROBLEM, r.get_json()
    body = r.get_json()
    assert body["errors"][0]["field"] == field and words in body["errors"][0]["message"]
    assert "nothing of this batch was stored" in body["detail"]
    # all-or-nothing: the good item was not stored either
    assert api.get("/scada/report", role="viewer").get_json()["items"][0]["scada_state"] is None
    (rec,) = rejections(api)
    assert rec["field"] == field and rec["index"] == 1 and rec["principal"] == "test-scada"
    assert words in rec["message"]


@pytest.mark.parametrize(
    ("data", "content_type", "status"),
    [
        (b"[{not json", "application/json", 400),
        (b'[{"tag": "Q1", "state": "open"}', "application/json", 400),
        (b"\xff\xfe", "application/json", 400),
        (b"tag=Q1&state=open", "application/x-www-form-urlencoded", 415),
    ],
)
def test_unreadable_bodies_are_refused_and_recorded(api, tagged, data, content_type, status):
    r = api.post("/scada/states", data=data, headers={"Content-Type": content_type}, role="scada")
    assert r.status_code == status and r.mimetype == PROBLEM
    assert r.get_json()["errors"][0]["field"] == "body"
    (rec,) = rejections(api)
    assert rec["field"] == "body" and rec["message"] == r.get_json()["detail"]


@pytest.mark.parametrize("body", [{}, {"tag": "Q1", "state": "open"}, "open", None, 3])
def test_wrong_shapes_are_refused_and_recorded(api, tagged, body):
    r = api.post("/scada/states", json=body, role="scada")
    assert r.status_code == 422, r.get_json()
    assert r.get_json()["errors"][0]["field"] == "body"
    assert rejections(api)[0]["field"] == "body"


def test_empty_batch_is_fine(api, tagged):
    r = api.post("/scada/states", json=[], role="scada")
    assert r.status_code == 200 and r.get_json()["accepted"] == 0


def test_batch_limit(api, tagged, app):
    app.config["SCADA_BATCH_MAX"] = 3
    r = api.post("/scada/states", json=[{"tag": "Q1", "state": "open"}] * 4, role="scada")
    assert r.status_code == 413 and rejections(api)[0]["field"] == "body"
