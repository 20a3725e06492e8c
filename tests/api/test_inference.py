"""State inference through the API: a generated photo uploaded to a registered demo-like
camera runs the `infer_state` job; the camera's inference config round trip; bad input; roles."""

from __future__ import annotations

import io

import pytest
from sqlalchemy import select

from app.extensions import db
from models import Event
from services.demo.substation import build_substation
from services.inference.generator import render_for_scene_camera

SCENE = build_substation(seed=0)


def _photo(name: str, angle: float, **kw):
    # Thermal test photos carry little sensor noise so that their 16-bit PNG stays under
    # werkzeug's 500 kB in-memory form limit (a bigger upload is spooled to a temporary file
    # that the upload route leaves open: a ResourceWarning, an error under -W error).
    if SCENE.camera(name).mode == "thermal":
        kw.setdefault("noise", 0.0001)
    return render_for_scene_camera(SCENE, name, angle, **kw)


def _registered_camera(api, name: str) -> dict:
    spec = SCENE.camera(name)
    asset_spec = SCENE.asset(spec.asset_name)
    site = api.post("/sites", json={"name": "Demo", "kind": "substation"}).get_json()
    asset = api.post(
        f"/sites/{site['id']}/assets", json={"name": spec.asset_name, "kind": "disconnector"}
    ).get_json()
    r = api.put(
        f"/assets/{asset['id']}/model-keypoints",
        json=[
            {"name": n, "x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
            for n, p in asset_spec.model_keypoints.items()
        ],
    )
    assert r.status_code == 200, r.get_json()
    camera = api.post(
        f"/assets/{asset['id']}/cameras",
        json={"name": name, "mode": spec.mode, "width": spec.width, "height": spec.height},
    ).get_json()
    r = api.put(
        f"/cameras/{camera['id']}/keypoints",
        json=[{"name": n, "x": float(p[0]), "y": float(p[1])} for n, p in spec.keypoints.items()],
    )
    assert r.status_code == 200, r.get_json()
    r = api.post(f"/cameras/{camera['id']}/calibrate", json={})
    assert r.status_code == 201, r.get_json()
    return camera


def _upload(api, camera_id: int, data: bytes, name: str = "p.png", role: str = "uploader"):
    return api.post(
        f"/cameras/{camera_id}/photos",
        data={"file": (io.BytesIO(data), name)},
        content_type="multipart/form-data",
        role=role,
    )


@pytest.fixture
def t1(api):
    return _registered_camera(api, "T1")


@pytest.mark.parametrize(("name", "angle"), [("T1", 0.0), ("C3", 45.0), ("C3", 90.0)])
def test_upload_runs_the_job_and_the_photo_has_its_inference(api, app, name, angle):
    t1 = _registered_camera(api, name)
    photo = _photo(name, angle, seed=int(angle))
    r = _upload(api, t1["id"], photo.encode())
    assert r.status_code == 201, r.get_json()
    pid = r.get_json()["id"]
    inf = api.get(f"/photos/{pid}/inference", role="viewer")
    assert inf.status_code == 200, inf.get_json()
    body = inf.get_json()
    assert body["usable"] is True and body["reason"] is None
    assert body["state"] == photo.state
    assert abs(body["angle_deg"] - angle) < 3.0
    assert body["camera_id"] == t1["id"] and body["photo_id"] == pid
    assert body["method"] == "deflection-v1"
    assert ("hottest" in body["details"]) == (name == "T1")
    asset = api.get(f"/assets/{t1['asset_id']}/inferred-state", role="viewer").get_json()
    assert asset["photo_id"] == pid and asset["photo"]["id"] == pid
    with app.app_context():
        events = db.session.scalars(select(Event).where(Event.type == "state.inferred")).all()
        data = [e.data for e in events if e.data["photo_id"] == pid]
    assert len(data) == 1 and data[0]["state"] == photo.state
    assert set(data[0]) == {
        "asset_id",
        "camera_id",
        "photo_id",
        "state",
        "angle_deg",
        "confidence",
        "usable",
        "reason",
    }


def test_unusable_photo_never_becomes_the_assets_state(api, t1):
    good = _photo("T1", 0.0, seed=1)
    gid = _upload(api, t1["id"], good.encode()).get_json()["id"]
    blurred = _photo("T1", 90.0, blur_px=4.0, seed=2)
    bid = _upload(api, t1["id"], blurred.encode(), "b.png").get_json()["id"]
    bad = api.get(f"/photos/{bid}/inference", role="viewer").get_json()
    assert (bad["usable"], bad["reason"], bad["state"]) == (False, "too_blurred", None)
    latest = api.get(f"/assets/{t1['asset_id']}/inferred-state", role="viewer").get_json()
    assert latest["photo_id"] == gid and latest["state"] == "closed"


def test_camera_without_registration_records_why(api):
    site = api.post("/sites", json={"name": "S", "kind": "substation"}).get_json()
    asset = api.post(f"/sites/{site['id']}/assets", json={"name": "Q", "kind": "x"}).get_json()
    cam = api.post(
        f"/assets/{asset['id']}/cameras",
        json={"name": "T", "mode": "thermal", "width": 720, "height": 624},
    ).get_json()
    pid = _upload(api, cam["id"], _photo("T1", 0.0).encode()).get_json()["id"]
    body = api.get(f"/photos/{pid}/inference", role="viewer").get_json()
    assert (body["usable"], body["reason"]) == (False, "no_registration")
    assert api.get(f"/assets/{asset['id']}/inferred-state", role="viewer").status_code == 404


def test_config_round_trip_and_effective_geometry(api, t1):
    url = f"/cameras/{t1['id']}/inference-config"
    got = api.get(url, role="viewer").get_json()
    assert got["override"] == {} and got["effective"]["source"] == "registration"
    assert len(got["effective"]["blades"]) == 6
    blade = got["effective"]["blades"][0]
    body = {
        "roi": {"x": 100, "y": 50, "width": 500, "height": 300},
        "hinge": blade["hinge"],
        "tip_closed": blade["tip_closed"],
        "tip_open": blade["tip_open"],
        "thresholds": {"closed_below_deg": 15.0},
    }
    r = api.put(url, json=body, role="operator")
    assert r.status_code == 200, r.get_json()
    out = r.get_json()
    assert out["override"]["roi"] == body["roi"]
    assert out["effective"]["source"] == "override" and out["effective"]["roi"] == body["roi"]
    assert [b["name"] for b in out["effective"]["blades"]] == ["override"]
    assert out["thresholds"]["closed_below_deg"] == 15.0
    assert api.get(url, role="viewer").get_json() == out
    # the override drives the inference
    photo = _photo("T1", 12.0, seed=3)
    pid = _upload(api, t1["id"], photo.encode()).get_json()["id"]
    inf = api.get(f"/photos/{pid}/inference", role="viewer").get_json()
    assert inf["state"] == "closed" and abs(inf["angle_deg"] - 12.0) < 3.0
    assert inf["details"]["geometry_source"] == "override"


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"roi": {"x": 700, "y": 0, "width": 100, "height": 10}}, "roi"),
        ({"roi": {"x": 0, "y": 0, "width": -5, "height": 10}}, "roi"),
        ({"roi": {"x": -1, "y": 0, "width": 5, "height": 10}}, "roi"),
        (
            {
                "hinge": {"x": 5000, "y": 1},
                "tip_closed": {"x": 1, "y": 1},
                "tip_open": {"x": 2, "y": 2},
            },
            "hinge",
        ),
        ({"hinge": {"x": 5, "y": 1}}, "tip_closed"),
        ({"thresholds": {"closed_below_deg": -3}}, "thresholds"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_config_bad_input_names_the_field(api, t1, body, field):
    r = api.put(f"/cameras/{t1['id']}/inference-config", json=body, role="operator")
    assert r.status_code == 422, r.get_json()
    assert field in r.get_data(as_text=True)


def test_unknown_camera_photo_asset_are_404(api, t1):
    assert api.get("/cameras/999999/inference-config", role="viewer").status_code == 404
    assert api.put("/cameras/999999/inference-config", json={}, role="operator").status_code == 404
    assert api.get("/photos/999999/inference", role="viewer").status_code == 404
    assert api.get("/assets/999999/inferred-state", role="viewer").status_code == 404


def test_roles(api, t1):
    url = f"/cameras/{t1['id']}/inference-config"
    assert api.get(url, role=None).status_code == 401
    assert api.put(url, json={}, role="viewer").status_code == 403
    assert api.put(url, json={}, role="uploader").status_code == 403
    assert api.put(url, json={}, role="operator").status_code == 200
    assert api.get(url, role="viewer").status_code == 200
    assert api.get("/photos/1/inference", role=None).status_code == 401
