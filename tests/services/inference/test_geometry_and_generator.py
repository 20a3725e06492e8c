"""ROI and expected blade geometry from a registration; the photo generator."""

from __future__ import annotations

import numpy as np
import pytest

from services.geometry.camera import project_points
from services.inference import generator
from services.inference.geometry import (
    apply_override,
    blades_from_keypoints,
    geometry_from_registration,
)


def _registration(cam):
    K = cam.K_true
    intr = {
        "fx": K[0, 0],
        "fy": K[1, 1],
        "cx": K[0, 2],
        "cy": K[1, 2],
        "width": cam.width,
        "height": cam.height,
    }
    return intr, cam.R_cam_from_world_true.tolist(), cam.t_cam_from_world_true.tolist()


def test_geometry_is_the_projection_of_the_model_keypoints(scene):
    cam = scene.camera("C1")
    pts = scene.asset(cam.asset_name).model_keypoints
    intr, R, t = _registration(cam)
    g = geometry_from_registration(pts, intr, R, t, cam.width, cam.height)
    assert {b.name for b in g.blades} == {f"{p}-{s}" for p in "ABC" for s in ("left", "right")}
    K, Rm, tm = cam.K_true, np.array(R), np.array(t)
    for b in g.blades:
        phase, side = b.name.split("-")
        hinge, tip = (3, 5) if side == "left" else (4, 6)
        want = project_points(np.array([pts[f"{phase}{hinge}"], pts[f"{phase}{tip}"]]), K, Rm, tm)
        np.testing.assert_allclose(b.hinge, want[0], atol=1e-9)
        np.testing.assert_allclose(b.tip_at(0.0), want[1], atol=1e-9)
        base = project_points(np.array([pts[f"{phase}3"], pts[f"{phase}4"]]), K, Rm, tm)
        np.testing.assert_allclose(b.base, base, atol=1e-9)
        # open: the blade stands up, perpendicular to the closed blade, as long
        blade3 = next(x for x in blades_from_keypoints(pts) if x.name == b.name)
        up = blade3.tip(90.0) - blade3.hinge
        closed = blade3.tip_closed - blade3.hinge
        assert abs(up @ closed) < 1e-9 and up[2] > 0.8
        np.testing.assert_allclose(np.linalg.norm(up), np.linalg.norm(closed))
        np.testing.assert_allclose(
            b.tip_at(90.0), project_points(blade3.tip(90.0)[None], K, Rm, tm)[0]
        )
    # the ROI holds every swept point, padded, inside the image
    roi = g.roi
    allp = np.vstack([np.vstack([b.hinge[None], b.tips]) for b in g.blades])
    assert roi["x"] <= allp[:, 0].min() and roi["x"] + roi["width"] >= allp[:, 0].max()
    assert roi["y"] <= allp[:, 1].min() and roi["y"] + roi["height"] >= allp[:, 1].max()
    assert roi["x"] >= 0 and roi["x"] + roi["width"] <= cam.width


def test_override_replaces_blades_and_roi(scene, true_geometry):
    g = true_geometry("T1")
    b = g.blades[0]
    over = apply_override(
        g,
        {
            "hinge": {"x": float(b.hinge[0]), "y": float(b.hinge[1])},
            "tip_closed": {"x": float(b.tip_at(0)[0]), "y": float(b.tip_at(0)[1])},
            "tip_open": {"x": float(b.tip_at(90)[0]), "y": float(b.tip_at(90)[1])},
        },
    )
    assert over.source == "override" and len(over.blades) == 1
    np.testing.assert_allclose(over.blades[0].tip_at(90.0), b.tip_at(90.0), atol=1e-9)
    roi = {"x": 0, "y": 0, "width": 10, "height": 10}
    assert apply_override(g, {"roi": roi}).roi == roi
    assert apply_override(g, {"roi": roi}).blades == []  # no hinge inside


@pytest.mark.parametrize("name", ["T1", "C4"])
def test_generator_size_and_truth(scene, name):
    cam = scene.camera(name)
    photo = generator.render_for_scene_camera(scene, name, 33.0, seed=1)
    if cam.mode == "thermal":
        assert photo.image.shape == (cam.height, cam.width) and photo.image.dtype == np.uint16
    else:
        assert photo.image.shape == (cam.height, cam.width, 3) and photo.image.dtype == np.uint8
    assert (photo.angle_deg, photo.state) == (33.0, "intermediate")
    # the truth's blades are where the photo differs from the same scene without blades
    bare = generator.render_for_scene_camera(scene, name, 33.0, seed=1, with_blades=False)
    full_scale = 65535.0 if cam.mode == "thermal" else 255.0
    for hinge, tip in photo.blades.values():
        mid = np.round(hinge + 0.6 * (tip - hinge) - 0.5).astype(int)
        a = photo.image[mid[1], mid[0]].astype(float)
        b = bare.image[mid[1], mid[0]].astype(float)
        assert np.abs(a - b).max() / full_scale > 0.1
    again = generator.render_for_scene_camera(scene, name, 33.0, seed=1)
    assert np.array_equal(photo.image, again.image)


def test_state_of():
    assert [generator.state_of(a) for a in (0, 50, 90)] == ["closed", "intermediate", "open"]


def test_demo_photos(scene):
    photos = generator.demo_photos(scene, seed=0)
    assert set(photos) == {c.name for c in scene.cameras}
    t1, c1 = photos["T1"], photos["C1"]
    assert [a for _, a, _ in t1] == list(generator.DEMO_ANGLES)
    assert len(c1) == len(generator.DEMO_ANGLES) + 1  # plus the night photo
    assert t1[0][0][:8] == b"\x89PNG\r\n\x1a\n" and c1[0][0][:2] == b"\xff\xd8"
    times = [w for _, _, w in c1]
    assert times == sorted(times)
