"""GET /sites/{id}/scene: a site's model keypoints and cameras, posed in one frame."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from tests.api.test_registration import build
from tests.support import unity
from tests.support.multipart import multipart
from tests.support.scenes import disconnector_scene

G = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])


def _png(width: int, height: int) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (width, height), (40, 40, 40)).save(buf, "PNG")
    return buf.getvalue()


def test_scene_poses_keypoints_and_cameras_like_the_registration_endpoint(api):
    scene = disconnector_scene(seed=5, width=640, height=480, focal_scale=1.4)
    site, asset, cam = build(api, scene)
    other = api.post(
        f"/assets/{asset['id']}/cameras",
        json={"name": "C2", "mode": "thermal", "width": 320, "height": 240},
    ).get_json()
    api.post(f"/cameras/{cam['id']}/calibrate", json={})
    body, ctype = multipart([("file", (_png(640, 480), "p.png"))])
    photo = api.post(
        f"/cameras/{cam['id']}/photos", data=body, headers={"Content-Type": ctype}, role="uploader"
    ).get_json()

    answer = api.get(f"/sites/{site['id']}/scene?frame=gltf", role="viewer")
    assert answer.status_code == 200
    s = answer.get_json()
    assert s["frame"] == "gltf" and s["axis_mapping"] == "gltf = (x, z, -y)"
    # Model keypoints in glTF: (x, z, −y) of the world points, in the stored order.
    (a,) = s["assets"]
    got = np.array([[p[k] for k in "xyz"] for p in a["model_keypoints"]])
    assert [p["name"] for p in a["model_keypoints"]] == scene.names
    assert np.allclose(got, scene.points_world @ G.T, atol=1e-9)

    by_id = {c["id"]: c for c in s["cameras"]}
    assert set(by_id) == {cam["id"], other["id"]}
    assert by_id[other["id"]]["registration"] is None
    assert by_id[other["id"]]["latest_photo"] is None
    c1 = by_id[cam["id"]]
    assert c1["dav_threshold_px"] == 50.0 and (c1["width"], c1["height"]) == (640, 480)
    assert c1["latest_photo"]["id"] == photo["id"]
    assert c1["latest_photo"]["url"] == f"/api/v1/photos/{photo['id']}"
    single = api.get(f"/cameras/{cam['id']}/registration?frame=gltf").get_json()
    assert c1["registration"] == single

    # The bundle's keypoints seen through the bundle's camera land on the photo's keypoints
    # (a three.js camera looks along −z; y up).
    reg = c1["registration"]
    R = unity.quat_to_matrix(reg["camera"]["rotation"])
    p = np.array([reg["camera"]["position"][k] for k in "xyz"])
    local = (got - p) @ R
    f = (scene.height / 2) / np.tan(np.radians(reg["camera"]["vertical_fov_deg"]) / 2)
    uv = np.stack(
        [
            scene.width / 2 + f * local[:, 0] / -local[:, 2],
            scene.height / 2 - f * local[:, 1] / -local[:, 2],
        ],
        axis=1,
    )
    res = np.array([[r["dx"], r["dy"]] for r in reg["residuals"]])
    assert np.allclose(uv, scene.points_image + res, atol=1e-6)


def test_scene_in_unity_uses_the_site_mapping(api):
    scene = disconnector_scene(seed=6, width=640, height=480)
    mapping = {"matrix": [[-1, 0, 0], [0, 0, 1], [0, -1, 0]], "offset": [10, 0, -5]}
    site, _, cam = build(api, scene, axis_mapping=mapping)
    api.post(f"/cameras/{cam['id']}/calibrate", json={})
    s = api.get(f"/sites/{site['id']}/scene").get_json()
    assert s["frame"] == "unity" and s["axis_mapping"] == "unity = (-x, z, -y) + (10, 0, -5)"
    got = np.array([[p[k] for k in "xyz"] for p in s["assets"][0]["model_keypoints"]])
    want = unity.unity_from_world(scene.points_world, mapping["matrix"], mapping["offset"])
    assert np.allclose(got, want, atol=1e-9)
    assert s["cameras"][0]["registration"]["frame"] == "unity"


def test_scene_errors(api):
    site = api.post("/sites", json={"name": "Empty", "kind": "tunnel"}).get_json()
    empty = api.get(f"/sites/{site['id']}/scene?frame=wcs", role="viewer").get_json()
    assert empty["assets"] == [] and empty["cameras"] == [] and empty["frame"] == "wcs"
    missing = api.get("/sites/999999/scene")
    assert missing.status_code == 404
    assert missing.headers["Content-Type"] == "application/problem+json"
    bad = api.get(f"/sites/{site['id']}/scene?frame=unreal")
    assert bad.status_code == 422 and bad.get_json()["errors"][0]["field"] == "query.frame"
    assert api.get(f"/sites/{site['id']}/scene", role=None).status_code == 401
