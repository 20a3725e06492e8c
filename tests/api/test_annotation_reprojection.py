"""Pins drawn on photos: `GET /cameras/{id}/annotations` reprojects every pin of the camera's
site through THAT camera's current registration. Two cameras registered from exact keypoints
of a scene with known truth (tests/support/annotation_scene.py): a pin marked on camera A
lands back on A's clicked pixel and on B where B's true camera sees it."""

from __future__ import annotations

import numpy as np
import pytest

from services.geometry.reprojection import BORDER_TOLERANCE_PX, in_image, project_points
from tests.api.test_annotations import make_site, mark, upload_model
from tests.support.annotation_scene import (
    BOX_CENTER,
    BOX_EXTENTS,
    MarkScene,
    _project,
    build_scene,
)
from tests.support.scenes import look_at

CORNERS = ((0.0, 0.0), (1280.0, 0.0), (0.0, 1024.0), (1280.0, 1024.0))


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


def _camera_c(scene: MarkScene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A third true camera on the box's −y side, 45° round from A, lower: it sees the −y face."""
    az = np.radians(-100.0)
    eye = BOX_CENTER + 10.0 * np.array([np.cos(az) * np.cos(0.2), np.sin(az) * np.cos(0.2), 0.2])
    R, t = look_at(eye, np.array([0.0, 0.0, 1.0]))
    f = 1.1 * scene.height
    K = np.array([[f, 0, scene.width / 2], [0, f, scene.height / 2], [0, 0, 1.0]])
    return K, R, t


def _add_camera(api, scene: MarkScene, cam_a: dict, name: str, true_camera) -> tuple[dict, tuple]:
    K, R, t = true_camera
    pixels = _project(K, R, t, scene.keypoints_world)
    assert np.all((pixels > 5) & (pixels < [scene.width - 5, scene.height - 5]))
    cam = api.post(
        f"/assets/{cam_a['asset_id']}/cameras",
        json={"name": name, "mode": "color", "width": scene.width, "height": scene.height},
    ).get_json()
    kps = [
        {"name": n, "x": float(q[0]), "y": float(q[1])}
        for n, q in zip(scene.keypoint_names, pixels, strict=True)
    ]
    assert api.put(f"/cameras/{cam['id']}/keypoints", json=kps).status_code == 200
    r = api.post(f"/cameras/{cam['id']}/calibrate", json={}, role="operator")
    assert r.status_code == 201, r.get_json()
    return cam, (K, R, t)


def _add_camera_b(api, scene: MarkScene, cam_a: dict) -> tuple[dict, tuple]:
    return _add_camera(api, scene, cam_a, "C2", _camera_b(scene))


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
    # No model mesh: occlusion cannot be known, `visible` is "in front and in the image".
    on_overlay = mark(api, cam_a["id"], 640.0, 512.0)
    assert on_overlay.status_code == 201 and on_overlay.get_json()["surface"] == "overlay"
    items = {a["id"]: a for a in _on(api, cam_a["id"])["items"]}
    assert [items[i]["occluded"] for i in (*ids, on_overlay.get_json()["id"])] == [None] * 3
    assert not items[ids[0]]["visible"] and not items[ids[1]]["visible"]
    assert items[on_overlay.get_json()["id"]]["visible"]


def test_a_pin_hidden_by_the_model_is_occluded_not_by_its_own_surface(api, scene):
    """Pins marked on A: on the box's −y face, on the ground 10 cm off the box's +x face, and on
    the ground 10 cm off its −y face. Each lies in all three images; it is occluded exactly for
    the camera whose line of sight to it crosses the box (B, on the far side, for the −y face
    and the ground before it; C, on the −y side, for the ground behind the +x face), and never
    by the surface it lies on."""
    site, cam_a = make_site(api, scene)
    assert upload_model(api, site["id"], scene.glb).status_code == 200
    cam_b, b = _add_camera_b(api, scene, cam_a)
    cam_c, c = _add_camera(api, scene, cam_a, "C3", _camera_c(scene))
    half = BOX_EXTENTS / 2
    truth = {
        "face": np.array([0.3, BOX_CENTER[1] - half[1], 1.9]),  # on the −y face
        "ground +x": np.array([BOX_CENTER[0] + half[0] + 0.1, 0.2, 0.0]),
        "ground -y": np.array([0.3, BOX_CENTER[1] - half[1] - 0.1, 0.0]),
    }
    hidden_from = {"face": {"B"}, "ground +x": {"C"}, "ground -y": {"B"}}
    A = (scene.K, scene.R_cam_from_world, scene.t_cam_from_world)
    ids = {}
    for name, X in truth.items():
        q = _project(*A, X[None, :])[0]
        r = mark(api, cam_a["id"], float(q[0]), float(q[1]))
        assert r.status_code == 201 and r.get_json()["surface"] == "mesh", r.get_json()
        world = np.array([r.get_json()["world"][k] for k in "xyz"])
        assert np.linalg.norm(world - X) < 1e-3, (name, world, X)
        ids[name] = r.get_json()["id"]

    for cam_name, cam_id, (_, R, t) in (
        ("A", cam_a["id"], A),
        ("B", cam_b["id"], b),
        ("C", cam_c["id"], c),
    ):
        by_id = {a["id"]: a for a in _on(api, cam_id)["items"]}
        eye = -R.T @ t
        for name, X in truth.items():
            a = by_id[ids[name]]
            assert a["in_front"] and a["in_image"], (cam_name, name, a["pixel"])
            hidden = cam_name in hidden_from[name]
            assert a["occluded"] is hidden and a["visible"] is not hidden, (cam_name, name)
            # trimesh's own ray caster agrees, and not by a hair: the box is ≥ 0.5 m nearer
            # than a hidden pin; a visible pin's first hit is the pin itself.
            first = trimesh_first_hit(scene, eye, X)
            distance = np.linalg.norm(X - eye)
            if hidden:
                assert first < distance - 0.5, (cam_name, name, first, distance)
            else:
                assert abs(first - distance) < 1e-6, (cam_name, name, first, distance)


def trimesh_first_hit(scene: MarkScene, eye: np.ndarray, X: np.ndarray) -> float:
    """An independent first hit (trimesh's own ray caster) from `eye` towards `X`, metres."""
    d = (X - eye) / np.linalg.norm(X - eye)
    locations, _, _ = scene.mesh_world.ray.intersects_location([eye], [d])
    return float(np.min(np.linalg.norm(locations - eye, axis=1)))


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
    # The four exact corners and the middle of each border: the round trip lands a rounding
    # error (~1e-13 px, its sign CPU-dependent) either side of the border, still in the image.
    for px in (*CORNERS, (640.0, 0.0), (0.0, 512.0), (1280.0, 512.0), (640.0, 1024.0)):
        o, d = pixel_ray(K, R, t, px)
        (p,) = project_points(K, R, t, o + 7.3 * d, 1280, 1024)
        assert p.in_front and p.in_image and p.depth > 0, (px, p)
        assert p.x == pytest.approx(px[0], abs=1e-9) and p.y == pytest.approx(px[1], abs=1e-9)
    for px in ((640.0, 512.0), (1279.5, 1023.25)):
        o, d = pixel_ray(K, R, t, px)
        (p,) = project_points(K, R, t, o + 7.3 * d, 1280, 1024)
        assert p.in_image and p.x == pytest.approx(px[0], abs=1e-9)
    (p,) = project_points(K, R, t, -R.T @ t, 1280, 1024)  # the centre itself
    assert p.x is None and not p.in_front


def test_in_image_counts_the_border_give_or_take_a_rounding_error():
    w, h = 1280, 1024
    for x, y in CORNERS:
        assert in_image(x, y, w, h)
        for dx, dy in ((-1.1e-13, 0.0), (0.0, -1.1e-13), (1.1e-13, 1.1e-13)):
            assert in_image(x + dx, y + dy, w, h), (x + dx, y + dy)
    out = 10 * BORDER_TOLERANCE_PX  # a visible step past the border is still outside
    for x, y in ((-out, 0.0), (0.0, -out), (w + out, h), (w, h + out)):
        assert not in_image(x, y, w, h), (x, y)
    assert not in_image(float("nan"), 0.0, w, h)


def test_pins_at_the_exact_corners_are_in_the_image_and_can_be_marked_again(api, scene):
    _, cam = make_site(api, scene)
    w, h = float(scene.width), float(scene.height)
    ids = []
    for x, y in ((0.0, 0.0), (w, 0.0), (0.0, h), (w, h)):
        r = mark(api, cam["id"], x, y)
        assert r.status_code == 201, r.get_json()
        ids.append(r.get_json()["id"])
    items = {a["id"]: a for a in _on(api, cam["id"])["items"]}
    for i, (x, y) in zip(ids, ((0.0, 0.0), (w, 0.0), (0.0, h), (w, h)), strict=True):
        seen = items[i]
        assert seen["in_image"] and seen["visible"], seen
        assert seen["pixel"] == pytest.approx({"x": x, "y": y}, abs=1e-6)
    # A pixel read back a rounding error outside the border is marked (at the border); a
    # visible step outside is refused, naming the coordinate.
    r = mark(api, cam["id"], -1.1e-13, h + 1.1e-13)
    assert r.status_code == 201, r.get_json()
    for x, y, field in ((-0.01, 10.0, "x"), (10.0, h + 0.01, "y")):
        r = mark(api, cam["id"], x, y)
        assert r.status_code == 422
        assert [e["field"] for e in r.get_json()["errors"]] == [field]
