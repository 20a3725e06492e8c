"""Alarms through the API: the acceptance walk of issue 4 (contradicting SCADA push → one
position_mismatch on the stream → acknowledge with a comment → journal → teleport that passes
the Unity projection check → clear → back to normal), filters, roles, errors, metrics."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from app.extensions import db
from models import Camera
from services import alarms
from tests.support import unity
from tests.support.api_setup import camera_with_keypoints
from tests.support.inference_rows import store_inference
from tests.support.scenes import disconnector_scene

PROBLEM = "application/problem+json"


@pytest.fixture
def no_delay(app):
    alarms.attach_settings(
        db.engine(app), alarms.AlarmSettings(on_delay_s=0.0, shelve_max_min=60.0)
    )


def build(api, scene, tag="Q1"):
    site, asset, cam = camera_with_keypoints(
        api,
        scene.names,
        scene.points_world,
        scene.points_image,
        scene.width,
        scene.height,
        site={"name": "Sub", "kind": "substation"},
        asset={"name": tag, "kind": "disconnector", "scada_tag": tag},
    )
    assert api.post(f"/cameras/{cam['id']}/calibrate", json={}, role="operator").status_code == 201
    return site, asset, cam


def infer(app, camera_id, state, *, seconds_ago=1.0):
    """What the inference job stores for a new photo, plus its alarm hook."""
    captured = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=seconds_ago)
    with app.app_context(), db.unit_of_work() as session:
        inferred = store_inference(
            session, session.get(Camera, camera_id), state, captured, confidence=0.9
        )
        alarms.on_inferred_state(session, inferred)
        return inferred.photo_id


def events(api, after=0):
    return api.get(f"/events?after={after}&types=alarm.*", role="viewer").get_json()["items"]


def test_the_acceptance_walk(api, app, no_delay):
    scene = disconnector_scene(seed=3, focal_scale=1.8)
    site, asset, cam = build(api, scene)
    photo_id = infer(app, cam["id"], "closed")
    assert (
        api.post("/scada/states", json=[{"tag": "Q1", "state": "closed"}], role="scada").status_code
        == 200
    )
    assert api.get("/alarms", role="viewer").get_json()["items"] == []
    # A contradicting SCADA state: exactly one position_mismatch on the stream.
    for _ in range(3):
        r = api.post("/scada/states", json=[{"tag": "Q1", "state": "open"}], role="scada")
        assert r.status_code == 200
    raised = [e for e in events(api) if e["type"] == "alarm.raised"]
    assert len(raised) == 1 and raised[0]["data"]["condition"] == "position_mismatch"
    alarm_id = raised[0]["data"]["id"]
    report = api.get("/scada/report", role="viewer").get_json()["items"][0]
    assert report["consistent"] is False and report["photo_id"] == photo_id
    alarm = api.get(f"/alarms/{alarm_id}", role="viewer").get_json()
    for key in (
        "id",
        "asset_id",
        "condition",
        "active",
        "acknowledged",
        "confirmed",
        "shelved_until",
        "priority",
        "raised_at",
        "cleared_at",
        "journal",
    ):
        assert key in alarm
    assert alarm["active"] is True and alarm["acknowledged"] is False
    assert alarm["asset_id"] == asset["id"] and alarm["priority"] == "high"
    # Acknowledge with a comment; the journal has it with the user.
    last = events(api)[-1]["id"]
    r = api.post(f"/alarms/{alarm_id}/acknowledge", json={"comment": "on my way"}, role="operator")
    assert r.status_code == 200 and r.get_json()["acknowledged"] is True
    entry = r.get_json()["journal"][-1]
    assert (entry["action"], entry["user"], entry["comment"]) == (
        "acknowledged",
        "test-operator",
        "on my way",
    )
    (changed,) = events(api, last)
    assert changed["type"] == "alarm.changed" and changed["data"]["action"] == "acknowledged"
    # Teleport: the registration's pose exactly, and Unity's projection lands on the photo.
    tp = api.get(f"/alarms/{alarm_id}/teleport?frame=unity", role="viewer").get_json()
    reg = api.get(f"/cameras/{cam['id']}/registration?frame=unity", role="viewer").get_json()
    assert tp["camera_id"] == cam["id"] and tp["camera"] == reg["camera"]
    assert tp["overlay"] == reg["overlay"]
    assert tp["photo_url"] == f"/api/v1/photos/{photo_id}"
    S = np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0]])
    pts = unity.unity_from_world(scene.points_world, S, np.zeros(3))
    c = tp["camera"]
    px = unity.to_image_pixels(
        unity.world_to_screen(
            pts, c["position"], c["rotation"], c["vertical_fov_deg"], scene.width, scene.height
        ),
        scene.height,
    )
    residuals = {r["name"]: np.array([r["dx"], r["dy"]]) for r in reg["residuals"]}
    for name, p, q in zip(scene.names, px, scene.points_image, strict=True):
        assert np.linalg.norm(p - q) <= 1.0 + np.linalg.norm(residuals[name])
    corners = unity.quad_corners(tp["overlay"])
    screen = unity.world_to_screen(
        corners, c["position"], c["rotation"], c["vertical_fov_deg"], scene.width, scene.height
    )
    expected = [[0, 0], [scene.width, 0], [scene.width, scene.height], [0, scene.height]]
    assert np.allclose(unity.to_image_pixels(screen, scene.height), expected, atol=1e-6)
    gltf = api.get(f"/alarms/{alarm_id}/teleport?frame=gltf", role="viewer").get_json()
    assert gltf["frame"] == "gltf" and gltf["camera"] != tp["camera"]
    # Clear the condition: SCADA agrees again; the alarm returns to normal.
    assert (
        api.post("/scada/states", json=[{"tag": "Q1", "state": "closed"}], role="scada").status_code
        == 200
    )
    alarm = api.get(f"/alarms/{alarm_id}", role="viewer").get_json()
    assert alarm["active"] is False and alarm["state"] == "normal" and alarm["cleared_at"]
    assert [e["action"] for e in alarm["journal"]] == ["raised", "acknowledged", "cleared"]
    assert [e["type"] for e in events(api)][-1] == "alarm.cleared"
    assert api.get("/alarms?state=active", role="viewer").get_json()["items"] == []
    assert len(api.get("/alarms?state=normal", role="viewer").get_json()["items"]) == 1


def test_actions_roles_and_errors(api, app, no_delay):
    scene = disconnector_scene(seed=4, focal_scale=1.5)
    site, asset, cam = build(api, scene)
    infer(app, cam["id"], "open")
    api.post("/scada/states", json=[{"tag": "Q1", "state": "closed"}], role="scada")
    (alarm,) = api.get("/alarms?state=active,unacknowledged", role="viewer").get_json()["items"]
    aid = alarm["id"]
    assert api.post(f"/alarms/{aid}/acknowledge", json={}, role="viewer").status_code == 403
    r = api.post(f"/alarms/{aid}/confirm", json={}, role="operator")
    assert r.status_code == 409 and r.mimetype == PROBLEM
    r = api.post(f"/alarms/{aid}/shelve", json={"minutes": 61}, role="operator")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "minutes"
    r = api.post(f"/alarms/{aid}/shelve", json={"minutes": 0}, role="operator")
    assert r.status_code == 422
    r = api.post(f"/alarms/{aid}/shelve", json={"minutes": 30, "comment": "work"}, role="operator")
    assert r.status_code == 200 and r.get_json()["shelved"] is True
    assert r.get_json()["shelved_until"] is not None
    assert len(api.get("/alarms?state=shelved", role="viewer").get_json()["items"]) == 1
    assert api.post(f"/alarms/{aid}/unshelve", json={}, role="operator").status_code == 200
    assert api.post(f"/alarms/{aid}/unshelve", json={}, role="operator").status_code == 409
    assert api.post(f"/alarms/{aid}/acknowledge", json={}, role="operator").status_code == 200
    assert api.post(f"/alarms/{aid}/acknowledge", json={}, role="operator").status_code == 409
    r = api.post(f"/alarms/{aid}/confirm", json={"comment": "fixed"}, role="operator")
    assert r.status_code == 200 and r.get_json()["confirmed"] is True
    actions = [(e["action"], e["user"]) for e in r.get_json()["journal"]]
    assert actions == [
        ("raised", "system"),
        ("shelved", "test-operator"),
        ("unshelved", "test-operator"),
        ("acknowledged", "test-operator"),
        ("confirmed", "test-operator"),
    ]
    assert api.get("/alarms/999", role="viewer").status_code == 404
    assert api.get("/alarms?state=bogus", role="viewer").status_code == 422
    assert api.get("/alarms?priority=urgent", role="viewer").status_code == 422
    assert len(api.get("/alarms?priority=high,low", role="viewer").get_json()["items"]) == 1
    assert api.get(f"/alarms?site_id={site['id'] + 1}", role="viewer").get_json()["items"] == []
    since = (dt.datetime.now(dt.UTC) + dt.timedelta(hours=1)).isoformat()
    r = api.get("/alarms", query_string={"since": since}, role="viewer")
    assert r.status_code == 200 and r.get_json()["items"] == []
    assert api.get(f"/alarms/{aid}/teleport?frame=nope", role="viewer").status_code == 422


def test_teleport_picks_the_best_registered_camera(api, app, no_delay):
    scene = disconnector_scene(seed=5, focal_scale=1.6)
    site, asset, cam = build(api, scene)
    # A second camera with noisier keypoints (higher d_pnp) and a newer photo.
    cam2 = api.post(
        f"/assets/{asset['id']}/cameras",
        json={"name": "C2", "mode": "thermal", "width": scene.width, "height": scene.height},
    ).get_json()
    rng = np.random.default_rng(0)
    noisy = [
        {"name": n, "x": float(q[0] + rng.normal(0, 3)), "y": float(q[1] + rng.normal(0, 3))}
        for n, q in zip(scene.names, scene.points_image, strict=True)
    ]
    api.put(f"/cameras/{cam2['id']}/keypoints", json=noisy)
    assert api.post(f"/cameras/{cam2['id']}/calibrate", json={}, role="operator").status_code == 201
    infer(app, cam["id"], "closed", seconds_ago=5)
    infer(app, cam2["id"], "closed", seconds_ago=1)
    api.post("/scada/states", json=[{"tag": "Q1", "state": "open"}], role="scada")
    (alarm,) = api.get("/alarms", role="viewer").get_json()["items"]
    tp = api.get(f"/alarms/{alarm['id']}/teleport", role="viewer").get_json()
    d1 = api.get(f"/cameras/{cam['id']}/registration", role="viewer").get_json()["d_pnp"]
    d2 = api.get(f"/cameras/{cam2['id']}/registration", role="viewer").get_json()["d_pnp"]
    best = cam["id"] if d1 <= d2 else cam2["id"]
    assert tp["camera_id"] == best and tp["frame"] == "unity"


def test_teleport_without_a_registered_camera_is_404(api, app, no_delay):
    site = api.post("/sites", json={"name": "S", "kind": "substation"}).get_json()
    api.post(
        f"/sites/{site['id']}/assets",
        json={"name": "Q7", "kind": "disconnector", "scada_tag": "Q7"},
    )
    api.post("/scada/states", json=[{"tag": "Q7", "dbpos": 3}], role="scada")
    (alarm,) = api.get("/alarms", role="viewer").get_json()["items"]
    assert alarm["condition"] == "scada_quality_bad"
    r = api.get(f"/alarms/{alarm['id']}/teleport", role="viewer")
    assert r.status_code == 404 and "no camera with a registration" in r.get_json()["detail"]


def test_metrics(api, app, no_delay):
    scene = disconnector_scene(seed=6, focal_scale=1.6)
    build(api, scene)
    r = api.get("/alarms/metrics?hours=1", role="viewer")
    assert r.status_code == 200
    m = r.get_json()
    assert m["alarms"] == 0 and m["rating"] == "very likely acceptable"
    assert m["targets"]["flood_threshold_per_10min"] == 10
    assert api.get("/alarms/metrics?hours=0", role="viewer").status_code == 422


def test_the_time_window_filter_since_and_until(api, app, no_delay):
    scene = disconnector_scene(seed=7, focal_scale=1.6)
    _, _, cam = build(api, scene)
    infer(app, cam["id"], "open")
    before = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1)
    api.post("/scada/states", json=[{"tag": "Q1", "state": "closed"}], role="scada")
    after = dt.datetime.now(dt.UTC) + dt.timedelta(seconds=1)
    (alarm,) = api.get("/alarms", role="viewer").get_json()["items"]

    def ids(**window):
        q = {k: v.isoformat() for k, v in window.items()}
        r = api.get("/alarms", query_string=q, role="viewer")
        assert r.status_code == 200, r.get_json()
        return [a["id"] for a in r.get_json()["items"]]

    assert ids(since=before, until=after) == [alarm["id"]]
    assert ids(until=after) == [alarm["id"]]
    assert ids(until=before) == []  # raised after the window's end
    assert ids(since=after) == []
    r = api.get(
        "/alarms",
        query_string={"since": after.isoformat(), "until": before.isoformat()},
        role="viewer",
    )
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "query.until"
    r = api.get("/alarms", query_string={"until": "2024-01-01T00:00:00"}, role="viewer")
    assert r.status_code == 422  # a time zone is required, as for since
