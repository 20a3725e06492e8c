"""Overlay rectangle (paper 001 eqs. 5–14): corners on the corner rays, the paper's numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.geometry.camera import camera_center, intrinsics_from_focal_scale, project_points
from services.geometry.errors import GeometryError
from services.geometry.overlay import (
    OverlayRect,
    overlay_points,
    overlay_rectangle,
    paper_overlay_parameters,
)

W, H = 720, 624  # the paper's thermal camera


def look_at(center: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    R = np.vstack([x, np.cross(z, x), z])
    return R, -R @ center


@pytest.fixture
def camera() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    K = intrinsics_from_focal_scale(1.34, W, H)
    R, t = look_at(np.array([-11.0, -13.0, 6.5]), np.array([0.4, 0.2, 3.0]))
    return K, R, t


@pytest.fixture
def off_centre_camera(camera):
    K, R, t = camera
    K = K.copy()
    K[0, 1] = 0.0
    K[0, 0], K[1, 1] = 840.0, 845.0  # slightly non-square pixels too
    K[0, 2], K[1, 2] = 331.0, 329.5
    return K, R, t


CORNERS_PX = np.array([[0.0, 0.0], [W, 0.0], [W, H], [0.0, H]])


@pytest.mark.parametrize("cam", ["camera", "off_centre_camera"])
@pytest.mark.parametrize("kwargs", [{"overlay_width": 5.0}, {"depth": 17.3}])
def test_corners_lie_on_the_image_corner_rays(cam, kwargs, request):
    K, R, t = request.getfixturevalue(cam)
    overlay = overlay_rectangle(K, R, t, W, H, **kwargs)
    assert isinstance(overlay, OverlayRect)
    np.testing.assert_allclose(project_points(overlay.corners, K, R, t), CORNERS_PX, atol=1e-6)
    # Centre: mean of the corners, on the ray of pixel (w/2, h/2).
    np.testing.assert_allclose(overlay.center, overlay.corners.mean(axis=0), atol=1e-9)
    np.testing.assert_allclose(
        project_points(overlay.center[None], K, R, t), [[W / 2, H / 2]], atol=1e-6
    )
    # Plane perpendicular to the optical axis at h3, in front of the camera.
    depths = (overlay.corners - camera_center(R, t)) @ R[2]
    np.testing.assert_allclose(depths, overlay.distance, atol=1e-9)
    assert overlay.distance > 0
    # Its axes are the camera's (eqs. 12–14).
    np.testing.assert_allclose(overlay.R_world_from_overlay, R.T, atol=1e-15)
    # Width and height are the edge lengths.
    c = overlay.corners
    assert np.linalg.norm(c[1] - c[0]) == pytest.approx(overlay.width, rel=1e-12)
    assert np.linalg.norm(c[3] - c[0]) == pytest.approx(overlay.height, rel=1e-12)
    np.testing.assert_allclose(c[2] - c[1], c[3] - c[0], atol=1e-12)  # a parallelogram…
    assert (c[1] - c[0]) @ (c[3] - c[0]) == pytest.approx(0.0, abs=1e-9)  # …with right angles
    if "overlay_width" in kwargs:
        assert overlay.width == pytest.approx(kwargs["overlay_width"])
    else:
        assert overlay.distance == pytest.approx(kwargs["depth"])


def test_aspect_ratio_is_the_images(camera):
    K, R, t = camera
    overlay = overlay_rectangle(K, R, t, W, H, overlay_width=3.0)
    assert overlay.width / overlay.height == pytest.approx(W / H, rel=1e-12)  # w1/h1 = w2/h2
    assert overlay.height == pytest.approx(3.0 * H / W)


def test_papers_equations_agree_with_the_direct_construction(camera):
    K, R, t = camera
    w2 = 4.2
    paper = paper_overlay_parameters(K, R, t, W, H, overlay_width=w2)
    overlay = overlay_rectangle(K, R, t, W, H, overlay_width=w2)
    assert paper["h3"] == pytest.approx(overlay.distance, rel=1e-12)  # eq. 10
    np.testing.assert_allclose(paper["u"], overlay.center, atol=1e-12)  # eq. 11
    np.testing.assert_allclose(paper["theta_x"], R[0], atol=1e-12)  # eq. 12: rows of R
    np.testing.assert_allclose(paper["theta_y"], R[1], atol=1e-12)  # eq. 13
    np.testing.assert_allclose(paper["theta_z"], R[2], atol=1e-12)  # eq. 14
    # eq. 9: k·â00 is the top-left corner, seen from the camera centre.
    C = camera_center(R, t)
    assert np.linalg.norm(overlay.corners[0] - C) == pytest.approx(paper["k"], rel=1e-12)
    # h3 by hand for a centred camera: the width spans w1/fx per metre of depth.
    assert overlay.distance == pytest.approx(w2 * K[0, 0] / W, rel=1e-12)


def test_paper_equations_refuse_an_off_centre_principal_point(off_centre_camera):
    K, R, t = off_centre_camera
    with pytest.raises(GeometryError) as err:
        paper_overlay_parameters(K, R, t, W, H, overlay_width=4.0)
    assert err.value.field == "K"


def test_depth_and_width_describe_the_same_rectangle(camera):
    K, R, t = camera
    by_depth = overlay_rectangle(K, R, t, W, H, depth=21.0)
    by_width = overlay_rectangle(K, R, t, W, H, overlay_width=by_depth.width)
    np.testing.assert_allclose(by_width.corners, by_depth.corners, atol=1e-9)
    assert by_width.distance == pytest.approx(21.0)


def test_overlay_points_map_pixels_onto_the_plane(off_centre_camera):
    K, R, t = off_centre_camera
    overlay = overlay_rectangle(K, R, t, W, H, depth=12.0)
    rng = np.random.default_rng(4)
    pixels = rng.uniform((0, 0), (W, H), size=(25, 2))
    on_plane = overlay_points(K, R, t, overlay, pixels)
    assert on_plane.shape == (25, 3)
    np.testing.assert_allclose(project_points(on_plane, K, R, t), pixels, atol=1e-6)
    normal = overlay.R_world_from_overlay[:, 2]
    np.testing.assert_allclose((on_plane - overlay.center) @ normal, 0.0, atol=1e-9)
    # The image corners map onto the rectangle's corners.
    np.testing.assert_allclose(overlay_points(K, R, t, overlay, CORNERS_PX), overlay.corners)


def test_overlay_points_refuse_a_camera_behind_the_plane(camera):
    K, R, t = camera
    overlay = overlay_rectangle(K, R, t, W, H, depth=10.0)
    # Another camera beyond the plane, looking the same way.
    C2 = camera_center(R, t) + 20.0 * R[2]
    with pytest.raises(GeometryError):
        overlay_points(K, R, -R @ C2, overlay, [[10.0, 10.0]])


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"overlay_width": 2.0, "depth": 3.0},
        {"overlay_width": 0.0},
        {"overlay_width": -1.0},
        {"overlay_width": math.inf},
        {"overlay_width": math.nan},
        {"depth": 0.0},
        {"overlay_width": "2"},
    ],
)
def test_bad_sizes_are_refused(camera, kwargs):
    K, R, t = camera
    with pytest.raises(GeometryError) as err:
        overlay_rectangle(K, R, t, W, H, **kwargs)
    assert err.value.field in {"overlay_width", "depth"}


def test_bad_cameras_are_refused(camera):
    K, R, t = camera
    with pytest.raises(GeometryError):
        overlay_rectangle(np.eye(2), R, t, W, H, depth=1.0)
    with pytest.raises(GeometryError):
        overlay_rectangle(K, R * 2.0, t, W, H, depth=1.0)
    with pytest.raises(GeometryError):
        overlay_rectangle(K, R, [0.0, 0.0], W, H, depth=1.0)
    with pytest.raises(GeometryError):
        overlay_rectangle(K, R, t, 0, H, depth=1.0)
    with pytest.raises(GeometryError):
        overlay_points(K, R, t, overlay_rectangle(K, R, t, W, H, depth=1.0), [1.0, 2.0])
