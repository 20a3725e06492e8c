"""GET /cameras/{id}/registration as VR clients poll it: a strong ETag from (registration,
frame, axis mapping), 304 on revalidation, and the same bytes whether Flask or the fast path
(a cached presentation) answers."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.api_setup import camera_with_keypoints
from tests.support.scenes import disconnector_scene

MAPPING = {"matrix": [[-1, 0, 0], [0, 0, 1], [0, -1, 0]], "offset": [100.0, -2.0, 50.0]}


@pytest.fixture
def calibrated(api):
    scene = disconnector_scene(seed=3, focal_scale=1.8)
    site, _, cam = camera_with_keypoints(
        api, scene.names, scene.points_world, scene.points_image, scene.width, scene.height
    )
    r = api.post(f"/cameras/{cam['id']}/calibrate", json={}, role="operator")
    assert r.status_code == 201, r.get_json()
    return site, cam, r.get_json()


def get(api, cam, query="", etag=None, method="GET"):
    headers = {"If-None-Match": f'"{etag}"'} if etag else {}
    return api.request(
        method, f"/cameras/{cam['id']}/registration{query}", role="viewer", headers=headers
    )


def test_strong_etag_and_304_without_a_body(api, calibrated):
    _, cam, reg = calibrated
    first = get(api, cam)
    assert first.status_code == 200 and first.mimetype == "application/json"
    etag, weak = first.get_etag()
    assert etag and not weak and first.headers["ETag"] == f'"{etag}"'
    assert first.headers["Cache-Control"] == "private, no-cache"
    body = first.get_json()
    assert body["id"] == reg["id"] and body["frame"] == "unity"
    assert body["camera"] == reg["camera"] and body["overlay"] == reg["overlay"]
    again = get(api, cam, etag=etag)
    assert again.status_code == 304
    assert again.get_data() == b"" and again.headers["ETag"] == f'"{etag}"'
    head = get(api, cam, etag=etag, method="HEAD")
    assert head.status_code == 304 and head.get_data() == b""
    star = api.get(
        f"/cameras/{cam['id']}/registration", role="viewer", headers={"If-None-Match": "*"}
    )
    assert star.status_code == 304
    stale = get(api, cam, etag="0" * 40)
    assert stale.status_code == 200 and stale.get_json()["id"] == reg["id"]


def test_fast_path_and_flask_answer_the_same_bytes(api, app, calibrated):
    _, cam, _ = calibrated
    cold = get(api, cam, "?frame=gltf")  # Flask builds and caches it
    warm = get(api, cam, "?frame=gltf")  # the fast path serves the cache
    assert cold.get_data() == warm.get_data()
    assert cold.headers["ETag"] == warm.headers["ETag"]
    app.wsgi_app.registrations = False
    app.extensions["registration_cache"]._items.clear()
    flask_only = get(api, cam, "?frame=gltf")
    assert flask_only.get_data() == warm.get_data()
    assert flask_only.headers["ETag"] == warm.headers["ETag"]
    assert get(api, cam, "?frame=gltf", etag=warm.get_etag()[0]).status_code == 304
    assert len(app.extensions["registration_cache"]) == 1


def test_each_frame_has_its_own_etag(api, calibrated):
    _, cam, _ = calibrated
    etags = {f: get(api, cam, f"?frame={f}").get_etag()[0] for f in ("unity", "gltf", "wcs")}
    assert len(set(etags.values())) == 3
    assert get(api, cam, etag=etags["unity"]).status_code == 304  # no query = unity
    assert get(api, cam, "?frame=wcs", etag=etags["unity"]).status_code == 200
    assert get(api, cam, "?frame=wcs", etag=etags["wcs"]).status_code == 304


def test_a_new_calibration_changes_the_etag(api, calibrated):
    _, cam, reg = calibrated
    old = get(api, cam).get_etag()[0]
    again = api.post(f"/cameras/{cam['id']}/calibrate", json={"method": "ternary"})
    assert again.status_code == 201
    answer = get(api, cam, etag=old)
    assert answer.status_code == 200
    assert answer.get_etag()[0] != old
    assert answer.get_json()["id"] == again.get_json()["id"] != reg["id"]
    assert answer.get_json()["method"] == "ternary"


def test_an_axis_mapping_change_changes_the_etag_and_the_pose(api, calibrated):
    site, cam, _ = calibrated
    before = get(api, cam)
    r = api.patch(f"/sites/{site['id']}", json={"axis_mapping": MAPPING}, role="operator")
    assert r.status_code == 200, r.get_json()
    after = get(api, cam, etag=before.get_etag()[0])
    assert after.status_code == 200 and after.get_etag()[0] != before.get_etag()[0]
    assert after.get_json()["axis_mapping"] == "unity = (-x, z, -y) + (100, -2, 50)"
    p0, p1 = before.get_json()["camera"]["position"], after.get_json()["camera"]["position"]
    # same registration, other engine frame: unity' = S'·S⁻¹·(unity − o) + o'
    w = np.array([p0["x"], p0["z"], p0["y"]])  # default mapping swaps y and z
    expected = np.array(MAPPING["matrix"]) @ w + np.array(MAPPING["offset"])
    assert np.allclose([p1["x"], p1["y"], p1["z"]], expected, atol=1e-9)
    # back to the default: the first ETag is valid again
    api.patch(f"/sites/{site['id']}", json={"axis_mapping": None}, role="operator")
    assert get(api, cam, etag=before.get_etag()[0]).status_code == 304


def test_errors_are_not_taken_by_the_fast_path(api, calibrated):
    _, cam, _ = calibrated
    get(api, cam)  # cached
    no_token = api.get(f"/cameras/{cam['id']}/registration", role=None)
    assert no_token.status_code == 401
    bad_frame = get(api, cam, "?frame=unreal")
    assert bad_frame.status_code == 422
    assert bad_frame.get_json()["errors"][0]["field"] == "query.frame"
    missing = api.get("/cameras/999999/registration", role="viewer")
    assert missing.status_code == 404 and missing.mimetype == "application/problem+json"
    site = api.post("/sites", json={"name": "T", "kind": "tunnel"}).get_json()
    asset = api.post(f"/sites/{site['id']}/assets", json={"name": "A", "kind": "gate"})
    bare = api.post(
        f"/assets/{asset.get_json()['id']}/cameras",
        json={"name": "C", "mode": "color", "width": 64, "height": 48},
    ).get_json()
    none_yet = api.get(f"/cameras/{bare['id']}/registration", role="viewer")
    assert none_yet.status_code == 404 and "calibrate" in none_yet.get_json()["detail"]
