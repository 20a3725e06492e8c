"""Cameras and their keypoints through the API."""

from __future__ import annotations

PROBLEM = "application/problem+json"


def make_asset(api):
    site = api.post("/sites", json={"name": "S", "kind": "substation"}).get_json()
    return api.post(
        f"/sites/{site['id']}/assets", json={"name": "Q1", "kind": "disconnector"}
    ).get_json()


def make_camera(api, asset_id, **extra):
    body = {"name": "T1", "mode": "thermal", "width": 720, "height": 624, **extra}
    r = api.post(f"/assets/{asset_id}/cameras", json=body, role="operator")
    assert r.status_code == 201, r.get_json()
    return r.get_json()


def test_camera_crud(api):
    asset = make_asset(api)
    cam = make_camera(api, asset["id"], device="ptz-1", preset="3")
    assert cam["site_id"] == asset["site_id"] and cam["current_registration_id"] is None
    assert cam["dav_threshold_px"] > 0 and cam["intrinsics"] is None
    got = api.get(f"/cameras/{cam['id']}", role="viewer").get_json()
    assert got["preset"] == "3"
    listed = api.get(f"/cameras?asset_id={asset['id']}", role="viewer").get_json()["items"]
    assert [c["id"] for c in listed] == [cam["id"]]
    assert api.get("/cameras?site_id=999", role="viewer").get_json()["items"] == []
    r = api.patch(
        f"/cameras/{cam['id']}",
        json={"dav_threshold_px": 12.5, "intrinsics": {"fx": 900, "fy": 900, "cx": 360, "cy": 312}},
    )
    assert r.status_code == 200 and r.get_json()["dav_threshold_px"] == 12.5
    assert r.get_json()["intrinsics"]["fx"] == 900
    r = api.patch(f"/cameras/{cam['id']}", json={"intrinsics": None})
    assert r.get_json()["intrinsics"] is None


def test_camera_validation(api):
    asset = make_asset(api)
    r = api.post(
        f"/assets/{asset['id']}/cameras",
        json={"name": "X", "mode": "infrared", "width": 0, "height": -5},
    )
    assert r.status_code == 422 and r.mimetype == PROBLEM
    assert {"mode", "width", "height"} <= {e["field"] for e in r.get_json()["errors"]}
    r = api.post(
        f"/assets/{asset['id']}/cameras",
        json={
            "name": "X",
            "mode": "color",
            "width": 10,
            "height": 10,
            "intrinsics": {"fx": -1, "fy": 1, "cx": 0, "cy": 0},
        },
    )
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"].startswith("intrinsics.fx")
    make_camera(api, asset["id"])
    r = api.post(
        f"/assets/{asset['id']}/cameras",
        json={"name": "T1", "mode": "thermal", "width": 720, "height": 624},
    )
    assert r.status_code == 409
    assert (
        api.post(
            "/assets/999/cameras", json={"name": "T1", "mode": "thermal", "width": 7, "height": 6}
        ).status_code
        == 404
    )
    assert api.get("/cameras/999").status_code == 404


def test_keypoints_replace_and_normalise(api):
    asset = make_asset(api)
    cam = make_camera(api, asset["id"])
    kps = [{"name": "A1", "x": 360, "y": 312}, {"name": "A2", "x": 0, "y": 624}]
    r = api.put(f"/cameras/{cam['id']}/keypoints", json=kps)
    assert r.status_code == 200
    items = r.get_json()["items"]
    assert items[0] == {"name": "A1", "x": 360, "y": 312, "xn": 0.5, "yn": 0.5}
    assert items[1]["xn"] == 0 and items[1]["yn"] == 1
    assert api.get(f"/cameras/{cam['id']}").get_json()["n_keypoints"] == 2


def test_keypoints_bad_input_keeps_the_old_set(api):
    asset = make_asset(api)
    cam = make_camera(api, asset["id"])
    api.put(f"/cameras/{cam['id']}/keypoints", json=[{"name": "A1", "x": 1, "y": 1}])
    outside = [{"name": "A1", "x": 1, "y": 1}, {"name": "A2", "x": 721, "y": 1}]
    r = api.put(f"/cameras/{cam['id']}/keypoints", json=outside)
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "1.x"
    r = api.put(f"/cameras/{cam['id']}/keypoints", json=[{"name": "A1", "x": 1, "y": -2}])
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "0.y"
    dup = [{"name": "A1", "x": 1, "y": 1}, {"name": "A1", "x": 2, "y": 2}]
    assert api.put(f"/cameras/{cam['id']}/keypoints", json=dup).status_code == 422
    r = api.put(f"/cameras/{cam['id']}/keypoints", json=[{"name": "A9", "x": "left", "y": 1}])
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "0.x"
    items = api.get(f"/cameras/{cam['id']}/keypoints").get_json()["items"]
    assert [(k["name"], k["x"]) for k in items] == [("A1", 1)]


def test_resizing_a_camera_checks_its_keypoints(api):
    asset = make_asset(api)
    cam = make_camera(api, asset["id"])
    api.put(f"/cameras/{cam['id']}/keypoints", json=[{"name": "A1", "x": 700, "y": 600}])
    r = api.patch(f"/cameras/{cam['id']}", json={"width": 640, "height": 480})
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "width"
    r = api.patch(f"/cameras/{cam['id']}", json={"width": 1440, "height": 1248})
    assert r.status_code == 200
    kp = api.get(f"/cameras/{cam['id']}/keypoints").get_json()["items"][0]
    assert abs(kp["xn"] - 700 / 1440) < 1e-12


def test_thousands_of_keypoints(api):
    asset = make_asset(api)
    cam = make_camera(api, asset["id"], width=4000, height=3000)
    kps = [{"name": f"K{i}", "x": i % 4000, "y": (i * 7) % 3000} for i in range(5000)]
    r = api.put(f"/cameras/{cam['id']}/keypoints", json=kps)
    assert r.status_code == 200 and len(r.get_json()["items"]) == 5000
