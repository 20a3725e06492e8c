"""Rigs over the API: create, register a capture jointly, compare with single cameras."""

from __future__ import annotations

import numpy as np
import pytest

from services.geometry.camera import rotation_angle_deg
from services.inspection.synthetic import make_rig_capture


@pytest.fixture
def site(api):
    return api.post("/sites", json={"name": "T", "kind": "tunnel"}).get_json()


def rig_body(scene):
    return {
        "name": "TunnelCAM",
        "cameras": [
            {
                "name": f"cam{i}",
                "intrinsics": {
                    "fx": K[0, 0],
                    "fy": K[1, 1],
                    "cx": K[0, 2],
                    "cy": K[1, 2],
                    "width": 1280,
                    "height": 1024,
                },
                "cam_from_rig": {"rotation_matrix": R.tolist(), "translation": t.tolist()},
            }
            for i, (K, R, t) in enumerate(
                zip(scene.K, scene.R_cam_from_rig, scene.t_cam_from_rig, strict=True)
            )
        ],
    }


def capture_body(scene):
    return {
        "observations": [
            {"camera": f"cam{c}", "x": u[0], "y": u[1], "X": x[0], "Y": x[1], "Z": x[2]}
            for u, x, c in zip(scene.uv.tolist(), scene.X.tolist(), scene.cam.tolist(), strict=True)
        ]
    }


def test_create_and_register(api, site):
    scene = make_rig_capture(seed=3, points_per_camera=(10, 10, 10, 2, 10, 10, 10))
    r = api.post(f"/sites/{site['id']}/rigs", json=rig_body(scene), role="operator")
    assert r.status_code == 201, r.get_json()
    rig = r.get_json()
    assert len(rig["cameras"]) == 7 and "rotation" in rig["cameras"][0]["cam_from_rig"]
    assert api.get(f"/rigs/{rig['id']}", role="viewer").get_json()["name"] == "TunnelCAM"
    r = api.post(f"/rigs/{rig['id']}/captures", json=capture_body(scene), role="uploader")
    assert r.status_code == 201, r.get_json()
    out = r.get_json()
    R = np.array(out["rig"]["rig_from_world"]["rotation_matrix"])
    t = np.array(out["rig"]["rig_from_world"]["translation"])
    assert rotation_angle_deg(R, scene.R_rig_from_world) < 0.2
    truth_c = -scene.R_rig_from_world.T @ scene.t_rig_from_world
    assert np.linalg.norm(np.array(out["rig"]["position"]) - truth_c) < 0.02
    assert np.allclose(t, scene.t_rig_from_world, atol=0.05)
    assert len(out["cameras"]) == 7 and out["n_inliers"] == out["n_observations"]
    assert out["rms_px"] < 2.0
    singles = {s["name"] for s in out["single_camera"]}
    assert "cam3" not in singles and "cam0" in singles  # 2 keypoints: no PnP alone
    # a VIO start is accepted
    body = capture_body(scene)
    c = truth_c + [0.2, 0.0, 0.1]
    body["initial_world_from_rig"] = {
        "rotation_matrix": scene.R_rig_from_world.T.tolist(),
        "translation": c.tolist(),
    }
    r = api.post(f"/rigs/{rig['id']}/captures", json=body, role="operator")
    assert r.status_code == 201 and r.get_json()["n_inliers"] == len(scene.uv)


def test_bad_inputs(api, site):
    scene = make_rig_capture(seed=4)
    assert api.post("/sites/999/rigs", json=rig_body(scene), role="operator").status_code == 404
    body = rig_body(scene)
    body["cameras"][0]["cam_from_rig"]["rotation_matrix"] = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
    r = api.post(f"/sites/{site['id']}/rigs", json=body, role="operator")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "cameras.0.cam_from_rig"
    body = rig_body(scene)
    body["cameras"][1]["cam_from_rig"]["rotation"] = {"x": 0, "y": 0, "z": 0, "w": 1}
    r = api.post(f"/sites/{site['id']}/rigs", json=body, role="operator")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"].startswith("cameras.1")
    body = rig_body(scene)
    body["cameras"][1]["name"] = "cam0"
    r = api.post(f"/sites/{site['id']}/rigs", json=body, role="operator")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "cameras"
    rig = api.post(f"/sites/{site['id']}/rigs", json=rig_body(scene), role="operator").get_json()
    r = api.post(f"/sites/{site['id']}/rigs", json=rig_body(scene), role="operator")
    assert r.status_code == 409
    cap = capture_body(scene)
    cap["observations"][0]["camera"] = "nope"
    r = api.post(f"/rigs/{rig['id']}/captures", json=cap, role="operator")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "observations"
    r = api.post(f"/rigs/{rig['id']}/captures", json={"observations": []}, role="operator")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "observations"
    assert (
        api.post("/rigs/999/captures", json=capture_body(scene), role="operator").status_code == 404
    )
    assert (
        api.post(f"/rigs/{rig['id']}/captures", json=capture_body(scene), role="viewer").status_code
        == 403
    )
