"""d_av, δx%, δy% seen from a viewer camera (paper 001 eqs. 19–21)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from services.geometry.camera import camera_center, intrinsics_from_focal_scale, project_points
from services.geometry.errors import GeometryError
from services.geometry.overlay import overlay_points, overlay_rectangle
from services.geometry.quality import viewer_intrinsics, viewer_quality

W, H = 1280, 1024


def look_at(center: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    R = np.vstack([x, np.cross(z, x), z])
    return R, -R @ center


@pytest.fixture
def registered() -> dict:
    """A noisy keypoint set registered by PnP, its overlay at the keypoints' median depth."""
    rng = np.random.default_rng(21)
    K = intrinsics_from_focal_scale(1.8, W, H)
    R_true, t_true = look_at(np.array([-13.0, -16.0, 7.0]), np.array([0.0, 0.0, 3.0]))
    X = rng.uniform((-4.0, -3.0, 0.0), (4.0, 3.0, 5.5), size=(32, 3))
    q = project_points(X, K, R_true, t_true) + rng.normal(0.0, 1.5, size=(32, 2))
    ok, rvec, tvec = cv2.solvePnP(X, q, K, None, flags=cv2.SOLVEPNP_ITERATIVE)
    assert ok
    R = cv2.Rodrigues(rvec)[0]
    t = tvec.reshape(3)
    reprojected = project_points(X, K, R, t)
    d_pnp = float(np.mean(np.linalg.norm(reprojected - q, axis=1)))  # eq. 15
    depth = float(np.median(X @ R[2] + t[2]))
    overlay = overlay_rectangle(K, R, t, W, H, depth=depth)
    return {
        "K": K,
        "R": R,
        "t": t,
        "X": X,
        "q": q,
        "d_pnp": d_pnp,
        "reprojected": reprojected,
        "on_overlay": overlay_points(K, R, t, overlay, q),
    }


def vfov_deg(K: np.ndarray) -> float:
    return math.degrees(2.0 * math.atan(H / (2.0 * K[1, 1])))


def test_at_the_registration_pose_d_av_is_d_pnp(registered):
    r = registered
    result = viewer_quality(
        r["X"],
        r["on_overlay"],
        r["R"].T,
        camera_center(r["R"], r["t"]),
        vfov_deg(r["K"]),
        W,
        H,
        names=[f"P{i}" for i in range(len(r["X"]))],
    )
    assert result["d_av"] == pytest.approx(r["d_pnp"], rel=1e-9)
    diff = r["q"] - r["reprojected"]
    assert result["dx_pct"] == pytest.approx(np.mean(np.abs(diff[:, 0])) / W * 100, rel=1e-9)
    assert result["dy_pct"] == pytest.approx(np.mean(np.abs(diff[:, 1])) / H * 100, rel=1e-9)
    assert result["n_visible"] == len(r["X"])
    first = result["points"][0]
    assert first["name"] == "P0" and first["visible"] is True
    # The overlay point is the photo keypoint, the model point its PnP reprojection.
    assert (first["overlay"]["x"], first["overlay"]["y"]) == pytest.approx(tuple(r["q"][0]))
    assert (first["model"]["x"], first["model"]["y"]) == pytest.approx(tuple(r["reprojected"][0]))


def test_moving_the_viewer_sideways_increases_d_av(registered):
    r = registered
    R_wc = r["R"].T
    C = camera_center(r["R"], r["t"])
    fov = vfov_deg(r["K"])
    values = [
        viewer_quality(r["X"], r["on_overlay"], R_wc, C + s * R_wc[:, 0], fov, W, H)["d_av"]
        for s in (0.0, 1.0, 2.0, 4.0)
    ]
    assert values[0] == pytest.approx(r["d_pnp"])
    assert values[0] < values[1] < values[2] < values[3]  # parallax grows with the baseline
    assert values[3] > 10 * values[0]


def test_hand_computed_case():
    """Viewer at the origin looking down +z (OpenCV axes = world), vfov 90°, 200×100 px.

    f = (100/2) / tan(45°) = 50 px, centre (100, 50). Model (1, 0, 5) → (110, 50); overlay
    (1, 0.6, 5) → (110, 56): |d| = 6. Model (0, 0, 10) → (100, 50); overlay (-0.8, 0, 10) →
    (96, 50): |d| = 4. d_av = 5, δx = (0 + 4)/2/200·100 = 1 %, δy = (6 + 0)/2/100·100 = 3 %.
    A third pair behind the viewer is ignored.
    """
    model = [[1.0, 0.0, 5.0], [0.0, 0.0, 10.0], [0.0, 0.0, -3.0]]
    on_overlay = [[1.0, 0.6, 5.0], [-0.8, 0.0, 10.0], [0.0, 1.0, -3.0]]
    result = viewer_quality(
        model, on_overlay, np.eye(3), np.zeros(3), 90.0, 200, 100, ["a", "b", "c"]
    )
    assert result["d_av"] == pytest.approx(5.0)
    assert result["dx_pct"] == pytest.approx(1.0)
    assert result["dy_pct"] == pytest.approx(3.0)
    assert result["n_visible"] == 2
    a, b, c = result["points"]
    assert a == {
        "name": "a",
        "model": {"x": 110.0, "y": 50.0},
        "overlay": pytest.approx({"x": 110.0, "y": 56.0}),
        "visible": True,
    }
    assert b["overlay"] == pytest.approx({"x": 96.0, "y": 50.0})
    assert c == {"name": "c", "model": None, "overlay": None, "visible": False}


def test_viewer_intrinsics():
    K = viewer_intrinsics(60.0, 1920, 1080)
    assert K[0, 0] == K[1, 1] == pytest.approx(540.0 / math.tan(math.radians(30.0)))
    assert (K[0, 2], K[1, 2]) == (960.0, 540.0)


def test_nothing_visible_is_refused():
    with pytest.raises(GeometryError) as err:
        viewer_quality([[0, 0, -1.0]], [[0, 0, -1.0]], np.eye(3), np.zeros(3), 60.0, 100, 100)
    assert err.value.field == "viewer"


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"vertical_fov_deg": 0.0}, "viewer.vertical_fov_deg"),
        ({"vertical_fov_deg": 180.0}, "viewer.vertical_fov_deg"),
        ({"vertical_fov_deg": math.nan}, "viewer.vertical_fov_deg"),
        ({"viewport_width": 0}, "viewer.viewport.width"),
        ({"viewport_height": -5}, "viewer.viewport.height"),
        ({"R_world_from_viewer": np.diag([1.0, 1.0, -1.0])}, "viewer.rotation"),
        ({"R_world_from_viewer": np.eye(3) * 2}, "viewer.rotation"),
        ({"viewer_center": [0.0, 0.0]}, "viewer.position"),
        ({"names": ["only one"]}, "names"),
        ({"points_overlay_world": [[0.0, 0.0, 1.0]]}, "points_overlay_world"),
        ({"points_model_world": np.zeros((0, 3))}, "points_model_world"),
    ],
)
def test_bad_input_is_refused(kwargs, field):
    args = {
        "points_model_world": [[0.0, 0.0, 5.0], [1.0, 0.0, 5.0]],
        "points_overlay_world": [[0.0, 0.1, 5.0], [1.0, 0.1, 5.0]],
        "R_world_from_viewer": np.eye(3),
        "viewer_center": np.zeros(3),
        "vertical_fov_deg": 60.0,
        "viewport_width": 640,
        "viewport_height": 480,
    }
    args.update(kwargs)
    with pytest.raises(GeometryError) as err:
        viewer_quality(**args)
    assert err.value.field == field
