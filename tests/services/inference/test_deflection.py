"""The deflection-angle method on generated photos with known opening angles."""

from __future__ import annotations

import numpy as np
import pytest

from services.inference import deflection
from services.inference.generator import render_for_scene_camera

ANGLE_TOL_DEG = 2.5  # the benchmark measures ≤ 1.3° worst case on sharp photos


@pytest.mark.parametrize("camera", ["T1", "C3", "C5"])
@pytest.mark.parametrize("angle", [0.0, 7.0, 20.0, 45.0, 70.0, 85.0, 90.0])
def test_angle_and_state_recovered(scene, true_geometry, camera, angle):
    photo = render_for_scene_camera(scene, camera, angle, seed=int(angle) + 7)
    result = deflection.infer(photo.image, photo.mode, true_geometry(camera))
    assert result.usable, result.reason
    assert abs(result.angle_deg - angle) <= ANGLE_TOL_DEG
    assert result.state == photo.state
    assert 0.5 <= result.confidence <= 1.0
    assert result.details["blades_found"] >= 4


def test_thermal_hottest_point_is_on_a_blade_or_contact(scene, true_geometry):
    photo = render_for_scene_camera(scene, "T2", 60.0, seed=3)
    result = deflection.infer(photo.image, "thermal", true_geometry("T2"))
    hot = result.details["hottest"]
    assert hot["value"] == int(photo.image[hot["y"], hot["x"]])
    # on a blade segment (within its thickness + blur) or at its contact
    dist = []
    for hinge, tip in photo.blades.values():
        d = tip - hinge
        s = np.clip(((np.array([hot["x"] + 0.5, hot["y"] + 0.5]) - hinge) @ d) / (d @ d), 0, 1)
        dist.append(np.linalg.norm(hinge + s * d - [hot["x"] + 0.5, hot["y"] + 0.5]))
    assert min(dist) < 6.0


def test_colour_photo_has_no_hottest_point(scene, true_geometry):
    photo = render_for_scene_camera(scene, "C3", 0.0, seed=1)
    assert "hottest" not in deflection.infer(photo.image, "color", true_geometry("C3")).details


def test_night_photo_is_too_dark(scene, true_geometry):
    photo = render_for_scene_camera(scene, "C1", 0.0, light=0.03, seed=2)
    result = deflection.infer(photo.image, "color", true_geometry("C1"))
    assert (result.usable, result.reason, result.state) == (False, "too_dark", None)


@pytest.mark.parametrize("camera", ["T1", "C5"])
def test_blurred_photo_is_flagged(scene, true_geometry, camera):
    photo = render_for_scene_camera(scene, camera, 45.0, blur_px=4.0, seed=4)
    result = deflection.infer(photo.image, photo.mode, true_geometry(camera))
    assert (result.usable, result.reason, result.state) == (False, "too_blurred", None)


@pytest.mark.parametrize("camera", ["T3", "C2"])
def test_photo_without_blades_is_blade_not_found(scene, true_geometry, camera):
    photo = render_for_scene_camera(scene, camera, 0.0, with_blades=False, seed=5)
    result = deflection.infer(photo.image, photo.mode, true_geometry(camera))
    assert (result.usable, result.reason) == (False, "blade_not_found")


def test_thresholds_are_configurable(scene, true_geometry):
    photo = render_for_scene_camera(scene, "T1", 20.0, seed=6)
    strict = deflection.Thresholds.from_dict({"closed_below_deg": 25.0})
    assert deflection.infer(photo.image, "thermal", true_geometry("T1"), strict).state == "closed"


def test_state_from_angle():
    th = deflection.Thresholds()
    assert [deflection.state_from_angle(a, th) for a in (-2, 9.9, 10, 80, 80.1)] == [
        "closed",
        "closed",
        "intermediate",
        "intermediate",
        "open",
    ]


def test_geometry_outside_the_image_is_not_judged(scene):
    from services.inference.geometry import ImageGeometry

    photo = render_for_scene_camera(scene, "T1", 0.0, seed=1)
    empty = ImageGeometry(720, 624, {"x": 0, "y": 0, "width": 0, "height": 0}, [])
    assert deflection.infer(photo.image, "thermal", empty).reason == "blade_not_in_view"


def test_decode_round_trip(scene):
    for name in ("T1", "C1"):
        photo = render_for_scene_camera(scene, name, 30.0, seed=1)
        img = deflection.decode(photo.encode())
        assert img.shape == photo.image.shape and img.dtype == photo.image.dtype
    with pytest.raises(ValueError):
        deflection.decode(b"not an image")
