"""Pins drawn on photos: `GET /cameras/{id}/annotations` reprojects every pin of the camera's
site through THAT camera's current registration. Two cameras registered from exact keypoints
of a scene with known truth (tests/support/annotation_scene.py): a pin marked on camera A
lands back on A's clicked pixel and on B where B's true camera sees it."""

from __future__ import annotations

import numpy as np
import pytest

from services.geometry.reprojection import project_points
from tests.api.test_annotations import make_site, mark, upload_model
from tests.support.annotation_scene import BOX_CENTER, MarkScene, _project, build_scene
from tests.support.scenes import look_at


@pytest.fixture(scope="module")
def scene() -> MarkScene:
    return build_scene(seed=3, noise_px=0.0)


def _camera_b(scene: MarkScene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A second true camera, 70° round the box from A, a little higher, another focal."""
    az = np.radians(15.0)
    eye = BOX_CENTER + 11.0 * np.array([np.cos(az) * np.cos(0.4), np.sin(az) * np.cos(0.4), 0.4])
    R, t = look_at(eye, np.array([0.0, 0.0, 1.2]))
    f = 1.3 * scene.height
    K = np.array([[f, 0, scene.width / 2], [0, f, scene.height / 2], [0, 0, 1.0]])
    return K, R, t


def _add_camera_b(api, scene: MarkScene, cam_a: dict) -> tuple[dict, tuple]:
    K, R, t = _camera_b(scene)
    pixels = _project(K, R, t, scene.keypoints_world)
    assert np.all((pixels > 5) & (pixels < [scene.width - 5, scene.height - 5]))
    cam = api.post(
        f"/assets/{cam_a['asset_id']}/cameras",
        json={"name": "C2", "mode": "color", "width": scene.width, "height": scene.height},
    ).get_json()
    kps = [
        {"name": n, "x": float(q[0]), "y": float(q[1])}
        for n, q in zip(scene.keypoint_names, pixels, strict=True)
    ]
    assert api.put(f"/cameras/{cam['id']}/keypoints", json=kps).status_code == 200
    r = api.post(f"/cameras/{cam['id']}/calibrate", json={}, role="operator")
    assert r.status_code == 201, r.get_json()
    return cam, (K, R, t)


def _on(api, cam_id: int, **query) -> dict:
    q = "&".join(f"{k}={v}" for k, v in {"frame": "wcs", **query}.items())
    r = api.get(f"/cameras/{cam_id}/annotations?{q}", role="viewer")
    assert r.status_code == 200, r.get_json()
    return r.get_json()


def test_a_pin_reprojects_onto_its_pixel_and_where_another_camera_sees_it(api, scene):
    site, cam_a = make_site(api, scene)
    assert upload_model(api, site["id"], scene.glb).status_code == 200
    cam_b, (Kb, Rb, tb) = _add_camera_b(api, scene, cam_a)
    marked = []
    for q in scene.truth_image[:6]:
        r = mark(api, cam_a["id"], float(q[0]), float(q[1]), severity="high")
        assert r.status_code == 201, r.get_json()
        marked.append((r.get_json(), q))

    on_a = _on(api, cam_a["id"])
    assert on_a["camera_id"] == cam_a["id"] and on_a["site_id"] == site["id"]
    assert (on_a["width"], on_a["height"]) == (scene.width, scene.height)
    by_id = {a["id"]: a for a in on_a["items"]}
    assert set(by_id) == {a["id"] for a, _ in marked}
    for a, q in marked:
        seen = by_id[a["id"]]
        assert seen["in_front"] and seen["in_image"]
        assert abs(seen["pixel"]["x"] - q[0]) < 0.01 and abs(seen["pixel"]["y"] - q[1]) < 0.01
        assert seen["marked_pixel"] == pytest.approx({"x": q[0], "y": q[1]})
        assert seen["world"] == a["world"] and seen["label"] == "crack"
        assert seen["depth"] > 8

    on_b = _on(api, cam_b["id"])
    assert on_b["registration_id"] != on_a["registration_id"]
    for a, _ in marked:
        seen = next(s for s in on_b["items"] if s["id"] == a["id"])
        world = np.array([a["world"][k] for k in "xyz"])
        truth = _project(Kb, Rb, tb, world[None, :])[0]
        assert seen["in_front"] and seen["in_image"]
        assert abs(seen["pixel"]["x"] - truth[0]) < 0.01, (seen["pixel"], truth)
        assert abs(seen["pixel"]["y"] - truth[1]) < 0.01, (seen["pixel"], truth)
        # The marked pixel is camera A's, not B's.
        assert seen["marked_pixel"] == by_id[a["id"]]["marked_pixel"]
    # Filters pass through.
    assert _on(api, cam_b["id"], status="resolved")["items"] == []
    assert len(_on(api, cam_b["id"], severity="high")["items"]) == len(marked)


def test_behind_the_camera_no_pixel_outside_the_image_flagged(api, scene):
    site, cam_a = make_site(api, scene)
    eye = scene.eye
    back = eye + 2.0 * scene.R_cam_from_world[2] * -1.0  # 2 m behind A's centre
    aside = eye + 5.0 * scene.R_cam_from_world[2] + 20.0 * scene.R_cam_from_world[0]
    ids = []
    for p in (back, aside):
        r = api.post(
            f"/sites/{site['id']}/annotations",
            json={"frame": "wcs", "position": dict(zip("xyz", p, strict=True)), "label": "x"},
            role="operator",
        )
        assert r.status_code == 201, r.get_json()
        ids.append(r.get_json()["id"])
    items = {a["id"]: a for a in _on(api, cam_a["id"])["items"]}
    behind, outside = items[ids[0]], items[ids[1]]
    assert behind["pixel"] is None and not behind["in_front"] and not behind["in_image"]
    assert behind["depth"] == pytest.approx(-2.0, abs=0.01)
    assert behind["marked_pixel"] is None
    assert outside["in_front"] and not outside["in_image"]
    assert outside["pixel"]["x"] > scene.width


def test_an_unregistered_camera_is_a_conflict_naming_camera_id(api, scene):
    _, cam = make_site(api, scene, calibrate=False)
    r = api.get(f"/cameras/{cam['id']}/annotations", role="viewer")
    assert r.status_code == 409 and r.content_type == "application/problem+json"
    assert r.get_json()["errors"][0]["field"] == "camera_id"
    assert api.get("/cameras/999999/annotations", role="viewer").status_code == 404
    assert api.get(f"/cameras/{cam['id']}/annotations", role=None).status_code == 401


def test_project_points_is_the_inverse_of_the_pixel_ray():
    from services.geometry.rays import pixel_ray

    K = np.array([[900.0, 0.3, 640.2], [0, 910.0, 511.7], [0, 0, 1]])
    R, t = look_at(np.array([3.0, -9.0, 2.0]), np.array([0.0, 0.0, 1.0]))
    for px in ((0.0, 0.0), (640.0, 512.0), (1279.5, 1023.25)):
        o, d = pixel_ray(K, R, t, px)
        (p,) = project_points(K, R, t, o + 7.3 * d, 1280, 1024)
        assert p.in_front and p.in_image and p.depth > 0
        assert p.x == pytest.approx(px[0], abs=1e-9) and p.y == pytest.approx(px[1], abs=1e-9)
    (p,) = project_points(K, R, t, -R.T @ t, 1280, 1024)  # the centre itself
    assert p.x is None and not p.in_front
