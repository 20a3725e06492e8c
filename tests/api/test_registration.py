"""Calibration through the API, checked the way a Unity / three.js client would use it."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support import unity
from tests.support.api_setup import camera_with_keypoints
from tests.support.scenes import Scene, disconnector_scene

PROBLEM = "application/problem+json"


def build(api, scene: Scene, *, axis_mapping=None, keypoints=None):
    site = {"name": "Site", "kind": "substation"}
    if axis_mapping:
        site["axis_mapping"] = axis_mapping
    return camera_with_keypoints(
        api,
        scene.names,
        scene.points_world,
        scene.points_image,
        scene.width,
        scene.height,
        site=site,
        keypoints=keypoints,
    )


def test_calibrate_and_place_a_unity_camera(api):
    scene = disconnector_scene(seed=3, focal_scale=1.8)
    _, _, cam = build(api, scene)
    r = api.post(f"/cameras/{cam['id']}/calibrate", json={}, role="operator")
    assert r.status_code == 201, r.get_json()
    reg = r.get_json()
    assert reg["frame"] == "unity" and reg["method"] == "auto" and reg["current"] is True
    assert abs(reg["focal_length_scale"] - scene.focal_scale) / scene.focal_scale < 0.01
    assert reg["n_keypoints"] == 32 and reg["rejected_keypoints"] == []
    assert reg["d_pnp"] < 1.5 and reg["elapsed_ms"] > 0
    assert reg["axis_mapping"].startswith("unity = (x, z, y)")
    q = reg["camera"]["rotation"]
    assert abs(np.linalg.norm([q["x"], q["y"], q["z"], q["w"]]) - 1) < 1e-9

    # What Unity does with it: SetPositionAndRotation, fieldOfView, WorldToScreenPoint.
    again = api.get(f"/cameras/{cam['id']}/registration?frame=unity", role="viewer").get_json()
    assert again["id"] == reg["id"]
    S = np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0]])
    pts_u = unity.unity_from_world(scene.points_world, S, np.zeros(3))
    c = again["camera"]
    screen = unity.world_to_screen(
        pts_u, c["position"], c["rotation"], c["vertical_fov_deg"], scene.width, scene.height
    )
    px = unity.to_image_pixels(screen, scene.height)
    residuals = {r["name"]: np.array([r["dx"], r["dy"]]) for r in again["residuals"]}
    for name, p, q_obs in zip(scene.names, px, scene.points_image, strict=True):
        assert np.linalg.norm(p - q_obs) <= 1.0 + np.linalg.norm(residuals[name])
        assert np.allclose(p, q_obs + residuals[name], atol=1e-6)

    # The overlay Quad's corners lie on the photo's corner rays.
    corners = unity.quad_corners(again["overlay"])
    screen = unity.world_to_screen(
        corners, c["position"], c["rotation"], c["vertical_fov_deg"], scene.width, scene.height
    )
    expected = np.array([[0, 0], [scene.width, 0], [scene.width, scene.height], [0, scene.height]])
    assert np.allclose(unity.to_image_pixels(screen, scene.height), expected, atol=1e-6)
    assert again["overlay"]["rotation"] == c["rotation"]
    assert (
        abs(again["overlay"]["width"] / again["overlay"]["height"] - scene.width / scene.height)
        < 1e-9
    )


def test_site_axis_mapping_override_is_applied(api):
    scene = disconnector_scene(seed=5)
    mapping = {"matrix": [[-1, 0, 0], [0, 0, 1], [0, -1, 0]], "offset": [100.0, -2.0, 50.0]}
    _, _, cam = build(api, scene, axis_mapping=mapping)
    reg = api.post(f"/cameras/{cam['id']}/calibrate", json={}).get_json()
    assert reg["axis_mapping"] == "unity = (-x, z, -y) + (100, -2, 50)"
    pts_u = unity.unity_from_world(scene.points_world, mapping["matrix"], mapping["offset"])
    c = reg["camera"]
    screen = unity.world_to_screen(
        pts_u, c["position"], c["rotation"], c["vertical_fov_deg"], scene.width, scene.height
    )
    px = unity.to_image_pixels(screen, scene.height)
    res = np.array([[r["dx"], r["dy"]] for r in reg["residuals"]])
    assert np.allclose(px, scene.points_image + res, atol=1e-6)


def test_gltf_and_wcs_frames(api):
    scene = disconnector_scene(seed=7, width=720, height=624, focal_scale=1.3)
    _, _, cam = build(api, scene)
    api.post(f"/cameras/{cam['id']}/calibrate", json={})
    g = api.get(f"/cameras/{cam['id']}/registration?frame=gltf").get_json()
    assert g["frame"] == "gltf"
    # three.js: right-handed, y up, the camera looks along its −z.
    G = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])
    R = unity.quat_to_matrix(g["camera"]["rotation"])
    p = np.array([g["camera"]["position"][k] for k in "xyz"])
    local = (scene.points_world @ G.T - p) @ R
    f = (scene.height / 2) / np.tan(np.radians(g["camera"]["vertical_fov_deg"]) / 2)
    u = scene.width / 2 + f * local[:, 0] / -local[:, 2]
    v = scene.height / 2 - f * local[:, 1] / -local[:, 2]
    res = np.array([[r["dx"], r["dy"]] for r in g["residuals"]])
    assert np.allclose(np.stack([u, v], 1), scene.points_image + res, atol=1e-6)

    w = api.get(f"/cameras/{cam['id']}/registration?frame=wcs").get_json()
    Rwc = np.array(w["camera"]["rotation_matrix"])
    C = np.array([w["camera"]["position"][k] for k in "xyz"])
    assert np.allclose(Rwc, np.array(w["wcs"]["R_cam_from_world"]).T, atol=1e-9)
    assert np.allclose(C, w["wcs"]["camera_center"], atol=1e-9)
    assert np.linalg.norm(C - (-scene.R_cam_from_world.T @ scene.t_cam_from_world)) < 0.5

    r = api.get(f"/cameras/{cam['id']}/registration?frame=unreal")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "query.frame"


def test_ternary_history_and_current(api):
    scene = disconnector_scene(seed=11, n=16)
    _, _, cam = build(api, scene)
    first = api.post(f"/cameras/{cam['id']}/calibrate", json={"method": "ternary"}).get_json()
    assert first["method"] == "ternary" and first["params"]["iterations"] <= 50
    assert len(first["search_trace"]) >= 2
    second = api.post(f"/cameras/{cam['id']}/calibrate", json={"method": "auto"}).get_json()
    assert second["d_pnp"] <= first["d_pnp"] + 1e-6
    hist = api.get(f"/cameras/{cam['id']}/registrations?frame=wcs", role="viewer").get_json()
    assert [h["id"] for h in hist["items"]] == [second["id"], first["id"]]
    assert [h["current"] for h in hist["items"]] == [True, False]
    assert api.get(f"/cameras/{cam['id']}").get_json()["current_registration_id"] == second["id"]


def test_outliers_are_rejected_and_listed(api):
    scene = disconnector_scene(seed=13, n=16)
    rng = np.random.default_rng(1)
    obs = scene.points_image.copy()
    bad = [2, 5, 9, 14]
    obs[bad] = rng.uniform([0, 0], [scene.width, scene.height], size=(4, 2))
    kps = [
        {"name": n, "x": float(q[0]), "y": float(q[1])}
        for n, q in zip(scene.names, obs, strict=True)
    ]
    _, _, cam = build(api, scene, keypoints=kps)
    reg = api.post(f"/cameras/{cam['id']}/calibrate", json={}).get_json()
    assert sorted(reg["rejected_keypoints"]) == sorted(scene.names[i] for i in bad)
    assert abs(reg["focal_length_scale"] - scene.focal_scale) / scene.focal_scale < 0.02
    flagged = {r["name"] for r in reg["residuals"] if r["rejected"]}
    assert flagged == set(reg["rejected_keypoints"])
    assert reg["n_inliers"] == 12


def test_quality_at_the_teleport_pose_and_away(api):
    scene = disconnector_scene(seed=17)
    _, _, cam = build(api, scene)
    reg = api.post(f"/cameras/{cam['id']}/calibrate", json={}).get_json()
    c = reg["camera"]
    viewer = {
        "position": c["position"],
        "rotation": c["rotation"],
        "vertical_fov_deg": c["vertical_fov_deg"],
        "viewport": {"width": scene.width, "height": scene.height},
    }
    r = api.post(
        f"/cameras/{cam['id']}/registration/quality",
        json={"frame": "unity", "viewer": viewer},
        role="viewer",
    )
    assert r.status_code == 200, r.get_json()
    q = r.get_json()
    # At the teleport pose the overlay keypoints are the photo keypoints and the model
    # keypoints are their reprojections: d_av is the mean residual, i.e. d_pnp (eq. 15, 19).
    assert abs(q["d_av"] - reg["d_pnp"]) < 1e-6
    assert q["overlay_visible"] is True and len(q["points"]) == 32
    moved = dict(viewer, position={**c["position"], "x": c["position"]["x"] + 4.0})
    q2 = api.post(f"/cameras/{cam['id']}/registration/quality", json={"viewer": moved}).get_json()
    assert q2["d_av"] > q["d_av"] + 5
    bad = dict(viewer, rotation={"x": 0, "y": 0, "z": 0, "w": 3})
    r = api.post(f"/cameras/{cam['id']}/registration/quality", json={"viewer": bad})
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "viewer.rotation"
    r = api.post(
        f"/cameras/{cam['id']}/registration/quality",
        json={"viewer": {**viewer, "vertical_fov_deg": 0}},
    )
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "viewer.vertical_fov_deg"


@pytest.mark.parametrize(
    "case, body, field",
    [
        ("too_few", {}, "keypoints"),
        ("collinear", {}, "keypoints"),
        ("range", {"f_min": 2.0, "f_max": 1.0}, "f_min"),
        ("method", {"method": "magic"}, "method"),
        ("iterations", {"max_iterations": 0}, "max_iterations"),
    ],
)
def test_calibration_refuses_bad_input(api, case, body, field):
    scene = disconnector_scene(seed=19, n=12)
    kps = None
    if case == "too_few":
        kps = [{"name": n, "x": 10.0 + i, "y": 10.0 + 2 * i} for i, n in enumerate(scene.names[:3])]
        kps.append({"name": "not-on-the-model", "x": 5, "y": 5})
    _, asset, cam = build(api, scene, keypoints=kps)
    if case == "collinear":
        line = [
            {"name": n, "x": float(i), "y": float(2 * i), "z": 1.0}
            for i, n in enumerate(scene.names)
        ]
        api.put(f"/assets/{asset['id']}/model-keypoints", json=line)
    r = api.post(f"/cameras/{cam['id']}/calibrate", json=body)
    assert r.status_code == 422, r.get_json()
    assert r.mimetype == PROBLEM
    problem = r.get_json()
    assert problem["errors"][0]["field"] == field and problem["detail"]
    if case == "too_few":
        assert "not-on-the-model" in problem["detail"]
    assert api.get(f"/cameras/{cam['id']}/registrations").get_json()["items"] == []


def test_no_registration_yet_is_404(api):
    scene = disconnector_scene(seed=23, n=8)
    _, _, cam = build(api, scene)
    r = api.get(f"/cameras/{cam['id']}/registration")
    assert r.status_code == 404 and "calibrate" in r.get_json()["detail"]
    viewer = {
        "position": {"x": 0, "y": 0, "z": 0},
        "rotation": {"x": 0, "y": 0, "z": 0, "w": 1},
        "vertical_fov_deg": 60,
        "viewport": {"width": 100, "height": 100},
    }
    assert (
        api.post(f"/cameras/{cam['id']}/registration/quality", json={"viewer": viewer}).status_code
        == 404
    )
    assert api.post("/cameras/999/calibrate", json={}).status_code == 404


def test_known_intrinsics_are_used(api):
    scene = disconnector_scene(seed=29)
    _, _, cam = build(api, scene)
    K = scene.K
    api.patch(
        f"/cameras/{cam['id']}",
        json={"intrinsics": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}},
    )
    reg = api.post(f"/cameras/{cam['id']}/calibrate", json={}).get_json()
    assert reg["method"] == "fixed"
    assert reg["intrinsics"]["fx"] == pytest.approx(K[0, 0])


def test_calibration_with_thousands_of_keypoints(api):
    scene = disconnector_scene(seed=31, n=3000, width=3264, height=2448, focal_scale=1.1)
    _, _, cam = build(api, scene)
    reg = api.post(f"/cameras/{cam['id']}/calibrate", json={}).get_json()
    assert reg["n_keypoints"] == 3000
    assert abs(reg["focal_length_scale"] - 1.1) / 1.1 < 0.003
