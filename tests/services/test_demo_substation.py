"""The synthetic substation of paper 001 §6 (Table 1, Table 2 counts and focal scales)."""

from __future__ import annotations

import numpy as np
import pytest

from services.demo.substation import build_substation, look_at
from services.geometry.camera import camera_center, project_points
from services.geometry.errors import GeometryError

# Table 1 (asset, detail) and Table 2 (n, f) of paper 001.
TABLE = {
    "T1": ("Disconnector 1", "thermal", 32, 1.34),
    "T2": ("Disconnector 2", "thermal", 32, 0.94),
    "T3": ("Disconnector 3", "thermal", 30, 1.10),
    "C1": ("Disconnector 1", "color", 32, 1.30),
    "C2": ("Disconnector 1", "color", 32, 1.80),
    "C3": ("Disconnector 2", "color", 30, 2.00),
    "C4": ("Disconnector 2", "color", 32, 1.79),
    "C5": ("Disconnector 3", "color", 32, 2.13),
}
AIMED_LINES = {"C1": "AB", "C2": "BC", "C3": "AB", "C4": "BC"}


@pytest.fixture(scope="module")
def scene():
    return build_substation(seed=0)


def test_site_and_assets(scene):
    assert scene.site["kind"] == "substation" and scene.site["name"]
    assert [a.name for a in scene.assets] == ["Disconnector 1", "Disconnector 2", "Disconnector 3"]
    assert [a.scada_tag for a in scene.assets] == ["SS1.Q1", "SS1.Q2", "SS1.Q3"]
    expected = {f"{line}{k}" for line in "ABC" for k in range(1, 13)}
    for asset in scene.assets:
        assert asset.kind == "disconnector"
        assert set(asset.model_keypoints) == expected
        X = np.array(list(asset.model_keypoints.values()))
        assert X.shape == (36, 3)
        assert X[:, 2].min() == pytest.approx(0.0) and 4.0 < X[:, 2].max() < 6.0  # z up, metres
        # Phases ~3 m apart.
        centroids = [
            np.mean([p for n, p in asset.model_keypoints.items() if n[0] == line], axis=0)
            for line in "ABC"
        ]
        assert np.linalg.norm(centroids[1] - centroids[0]) == pytest.approx(3.0, abs=0.3)
    # The three assets do not overlap.
    firsts = [a.model_keypoints["B6"] for a in scene.assets]
    assert min(np.linalg.norm(firsts[i] - firsts[j]) for i in range(3) for j in range(i)) > 8.0


def test_cameras_match_table_1_and_2(scene):
    assert [c.name for c in scene.cameras] == list(TABLE)
    for cam in scene.cameras:
        asset_name, mode, n, f = TABLE[cam.name]
        assert (cam.asset_name, cam.mode, cam.focal_scale_true) == (asset_name, mode, f)
        assert (cam.width, cam.height) == ((720, 624) if mode == "thermal" else (1280, 1024))
        assert len(cam.keypoints) == n, cam.name


def test_keypoint_names_match_the_model_and_lie_inside(scene):
    for cam in scene.cameras:
        model = scene.asset(cam.asset_name).model_keypoints
        assert set(cam.keypoints) <= set(model)
        q = np.array(list(cam.keypoints.values()))
        assert q.shape == (len(cam.keypoints), 2)
        assert np.all((q >= 0) & (q < (cam.width, cam.height))), cam.name


def test_two_line_views_see_their_lines_whole(scene):
    for name, lines in AIMED_LINES.items():
        cam = scene.camera(name)
        for line in lines:
            assert {f"{line}{k}" for k in range(1, 13)} <= set(cam.keypoints), (name, line)


def test_true_pose_reproduces_the_keypoints_within_noise(scene):
    for cam in scene.cameras:
        model = scene.asset(cam.asset_name).model_keypoints
        names = list(cam.keypoints)
        X = np.array([model[n] for n in names])
        q = np.array([cam.keypoints[n] for n in names])
        reprojected = project_points(
            X, cam.K_true, cam.R_cam_from_world_true, cam.t_cam_from_world_true
        )
        err = np.linalg.norm(reprojected - q, axis=1)
        assert err.max() <= 2.0, cam.name
        assert 0.2 < err.mean() < 1.0  # 0.5 px Gaussian noise really is there


def test_camera_placement_is_realistic(scene):
    for cam in scene.cameras:
        R, t = cam.R_cam_from_world_true, cam.t_cam_from_world_true
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        C = camera_center(R, t)
        X = np.array([scene.asset(cam.asset_name).model_keypoints[n] for n in cam.keypoints])
        horizontal = np.linalg.norm((X.mean(axis=0) - C)[:2])
        assert 14.0 <= horizontal <= 41.0, cam.name
        assert 5.0 - 1e-9 <= C[2] <= 10.0 + 1e-9, cam.name
        assert np.all(X @ R[2] + t[2] > 5.0)  # all in front, well away
        # Keypoints fill a good part of the image.
        q = np.array(list(cam.keypoints.values()))
        extent = (q.max(axis=0) - q.min(axis=0)) / (cam.width, cam.height)
        assert extent.min() > 0.3, cam.name


def test_geometry_is_not_degenerate(scene):
    for cam in scene.cameras:
        X = np.array([scene.asset(cam.asset_name).model_keypoints[n] for n in cam.keypoints])
        s = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
        assert s[2] / s[0] > 0.05, cam.name  # not planar
        # Oblique: the optical axis is 30–70° off the bay's normal (world y), not fronto-parallel.
        z = cam.R_cam_from_world_true[2]
        azimuth = np.degrees(np.arccos(abs(z[1]) / np.linalg.norm(z[:2])))
        assert 30.0 < azimuth < 70.0, cam.name


def test_deterministic_per_seed():
    a, b, c = build_substation(seed=3), build_substation(seed=3), build_substation(seed=4)
    for ca, cb, cc in zip(a.cameras, b.cameras, c.cameras, strict=True):
        assert list(ca.keypoints) == list(cb.keypoints)
        for n in ca.keypoints:
            np.testing.assert_array_equal(ca.keypoints[n], cb.keypoints[n])
        np.testing.assert_array_equal(ca.R_cam_from_world_true, cc.R_cam_from_world_true)
        common = set(ca.keypoints) & set(cc.keypoints)
        assert any(not np.array_equal(ca.keypoints[n], cc.keypoints[n]) for n in common)


def test_look_at_is_opencv():
    R, t = look_at([0.0, -10.0, 2.0], [0.0, 0.0, 2.0])
    np.testing.assert_allclose(R[2], [0, 1, 0], atol=1e-15)  # looks along +y
    np.testing.assert_allclose(R[0], [1, 0, 0], atol=1e-15)  # x right
    np.testing.assert_allclose(R[1], [0, 0, -1], atol=1e-15)  # y down
    np.testing.assert_allclose(camera_center(R, t), [0, -10, 2], atol=1e-12)
    with pytest.raises(GeometryError):
        look_at([0, 0, 0], [0, 0, 5])  # straight up: no "right"
    with pytest.raises(GeometryError):
        look_at([1, 2, 3], [1, 2, 3])
