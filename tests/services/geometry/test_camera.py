"""Pinhole camera helpers: smoke, bad input, shape, accuracy (STYLE 11)."""

import cv2
import numpy as np
import pytest

from services.geometry.camera import (
    camera_center,
    depths_in_camera,
    intrinsics_from_focal_scale,
    project_points,
    rotation_angle_deg,
    rotation_from_rvec,
    rvec_from_rotation,
)
from services.geometry.errors import GeometryError
from tests.services.geometry.scenes import look_at


def test_intrinsics_follow_paper_convention():
    K = intrinsics_from_focal_scale(1.3, 720, 624)
    assert K.shape == (3, 3)
    np.testing.assert_allclose(K, [[1.3 * 624, 0, 360], [0, 1.3 * 624, 312], [0, 0, 1]])


@pytest.mark.parametrize("f", [0.0, -1.0, float("nan"), float("inf")])
def test_intrinsics_refuse_bad_focal(f):
    with pytest.raises(GeometryError) as exc:
        intrinsics_from_focal_scale(f, 720, 624)
    assert exc.value.field == "focal_length_scale"


def test_intrinsics_refuse_bad_size():
    with pytest.raises(GeometryError):
        intrinsics_from_focal_scale(1.0, 0, 624)


def test_project_points_shape_and_principal_point():
    K = intrinsics_from_focal_scale(1.8, 1280, 1024)
    R, t = np.eye(3), np.array([0.0, 0.0, 10.0])
    uv = project_points(np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 0.0]]), K, R, t)
    assert uv.shape == (2, 2)
    # On the optical axis: the image centre, the corner-origin convention's (w/2, h/2).
    np.testing.assert_allclose(uv[0], [640.0, 512.0])
    f = 1.8 * 1024
    np.testing.assert_allclose(uv[1], [640.0 + f * 0.1, 512.0 - f * 0.2])


def test_project_points_refuses_bad_shape():
    K = intrinsics_from_focal_scale(1.0, 100, 100)
    with pytest.raises(GeometryError):
        project_points(np.zeros((4, 2)), K, np.eye(3), np.zeros(3))


def test_project_matches_opencv_and_backprojection_round_trips():
    rng = np.random.default_rng(3)
    K = intrinsics_from_focal_scale(1.3, 720, 624)
    R, t = look_at(np.array([12.0, -9.0, 4.0]), np.array([0.0, 0.0, 2.0]))
    X = rng.uniform(-3, 3, size=(20, 3))
    uv = project_points(X, K, R, t)
    ref, _ = cv2.projectPoints(X, rvec_from_rotation(R), t, K, None)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    # Back-project each pixel to its depth along the ray and find the world point again.
    z = depths_in_camera(X, R, t)
    rays = np.linalg.inv(K) @ np.vstack([uv.T, np.ones(len(uv))])
    X_back = (R.T @ (rays * z - t[:, None])).T
    np.testing.assert_allclose(X_back, X, atol=1e-9)


def test_camera_center_is_where_the_camera_frame_origin_lies():
    C = np.array([12.0, -9.0, 4.0])
    R, t = look_at(C, np.array([0.0, 0.0, 2.0]))
    c = camera_center(R, t)
    assert c.shape == (3,)
    np.testing.assert_allclose(c, C, atol=1e-12)
    np.testing.assert_allclose(R @ c + t, 0.0, atol=1e-12)


def test_look_at_gives_opencv_axes():
    R, _ = look_at(np.array([0.0, -10.0, 0.0]), np.zeros(3))  # looking along +y (world)
    np.testing.assert_allclose(R, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)  # x right, y down


@pytest.mark.parametrize("rvec", [[0.3, -1.2, 2.0], [1e-14, 0, 0], [0, 0, 0], [np.pi, 0, 0]])
def test_rotation_from_rvec_matches_opencv(rvec):
    R = rotation_from_rvec(np.array(rvec))
    np.testing.assert_allclose(R, cv2.Rodrigues(np.array(rvec, dtype=float))[0], atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_rotation_angle_deg():
    R = rotation_from_rvec(np.array([0.0, 0.0, np.radians(30.0)]))
    assert rotation_angle_deg(np.eye(3), R) == pytest.approx(30.0)
    assert rotation_angle_deg(R, R) == pytest.approx(0.0, abs=1e-6)
