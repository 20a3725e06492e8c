"""Pose with known intrinsics and distortion (issue 14 §2): LO-RANSAC P3P + refinement.

Real data: the OpenSfM berlin photos with their reconstruction's intrinsics (focal, k1, k2),
clean and with 30 % of the 3D points replaced; the peer is pycolmap's absolute pose estimator
with the same fixed camera and its default options, run in the same test.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pycolmap
import pytest

from services.geometry.calibrated import (
    DISTORTION_NAMES,
    colmap_camera,
    distortion_vector,
    pose_with_known_intrinsics,
    project_distorted,
    undistort_pixels,
)
from services.geometry.camera import camera_center, rotation_angle_deg
from services.geometry.errors import GeometryError
from services.geometry.focal import calibrate
from tests.services.geometry.test_berlin import DATA, SHOTS, corrupt, load_berlin
from tests.support.scenes import disconnector_scene

HAVE_BERLIN = (DATA / "reconstruction_example.json").is_file()
DIST = np.array([-0.25, 0.08, 0.001, -0.0008, 0.0])


def berlin_camera() -> tuple[np.ndarray, np.ndarray]:
    """K and OpenCV distortion of the berlin reconstruction (OpenSfM's perspective camera:
    radial k1, k2 on normalised coordinates, focal normalised by the larger side)."""
    rec = json.loads((DATA / "reconstruction_example.json").read_text())[0]
    (cam,) = rec["cameras"].values()
    w, h = int(cam["width"]), int(cam["height"])
    f = cam["focal"] * max(w, h)
    K = np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
    return K, np.array([cam["k1"], cam["k2"], 0.0, 0.0, 0.0])


def colmap_pose(X, uv, K, dist, w, h):
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.random_seed = 0
    out = pycolmap.estimate_and_refine_absolute_pose(
        uv, X, colmap_camera(K, dist, w, h), est, pycolmap.AbsolutePoseRefinementOptions()
    )
    assert out is not None
    rig = out["cam_from_world"]
    return np.asarray(rig.rotation.matrix()), np.asarray(rig.translation)


@pytest.fixture(scope="module")
def berlin():
    if not HAVE_BERLIN:
        pytest.skip(f"OpenSfM berlin data not found at {DATA}")
    return load_berlin(), *berlin_camera()


@pytest.mark.parametrize("name", SHOTS)
@pytest.mark.parametrize("fraction", [0.0, 0.3])
def test_berlin_known_intrinsics_match_pycolmap(berlin, name, fraction):
    data, K, dist = berlin
    w, h = data["width"], data["height"]
    shot = data["shots"][name]
    X, bad = corrupt(shot["X"], fraction, seed=SHOTS.index(name))
    r = calibrate(
        X, shot["uv"], w, h, K=K, distortion=dict(zip(DISTORTION_NAMES, dist, strict=True))
    )
    assert r.method == "fixed"
    R_peer, t_peer = colmap_pose(X, shot["uv"], K, dist, w, h)
    C, C_peer, C_ref = (
        camera_center(r.R_cam_from_world, r.t_cam_from_world),
        camera_center(R_peer, t_peer),
        camera_center(shot["R"], shot["t"]),
    )
    # Same correspondences, same camera: the pose agrees with pycolmap's …
    assert rotation_angle_deg(r.R_cam_from_world, R_peer) < 0.005
    assert np.linalg.norm(C - C_peer) < 0.002 * np.linalg.norm(C_ref)
    # … and with the reconstruction (the issue: 0.6–6.1° before, pycolmap ≤ 0.024°).
    err_ref = rotation_angle_deg(r.R_cam_from_world, shot["R"])
    assert err_ref <= rotation_angle_deg(R_peer, shot["R"]) + 0.002
    assert err_ref < 0.04
    # Residuals in the photo's own (distorted) pixels: ~1 px for the kept points.
    assert np.median(np.linalg.norm(r.residuals[r.inliers], axis=1)) < 1.5
    assert r.d_pnp < 2.5
    if fraction:
        assert np.count_nonzero(~r.inliers & bad) >= 0.97 * bad.sum()
    assert np.count_nonzero(~r.inliers & ~bad) <= 0.01 * (~bad).sum()


def test_project_distorted_matches_opencv():
    s = disconnector_scene(seed=5)
    uv = project_distorted(s.points_world, s.K, DIST, s.R_cam_from_world, s.t_cam_from_world)
    rvec, _ = cv2.Rodrigues(s.R_cam_from_world)
    ref, _ = cv2.projectPoints(s.points_world, rvec, s.t_cam_from_world, s.K, DIST)
    assert np.allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    # undistort ∘ distort = the pinhole projection
    pinhole = project_distorted(s.points_world, s.K, None, s.R_cam_from_world, s.t_cam_from_world)
    assert np.allclose(undistort_pixels(uv, s.K, DIST), pinhole, atol=1e-6)


def _distorted_scene(seed: int, n: int = 40, outliers: int = 0):
    s = disconnector_scene(seed=seed, n=n, noise_px=0.0, focal_scale=0.9, distance=12.0)
    rng = np.random.default_rng(seed)
    uv = project_distorted(s.points_world, s.K, DIST, s.R_cam_from_world, s.t_cam_from_world)
    uv = uv + rng.normal(0.0, 0.5, uv.shape)
    bad = np.zeros(n, dtype=bool)
    if outliers:
        idx = rng.choice(n, outliers, replace=False)
        uv[idx] += rng.choice([-1, 1], (outliers, 2)) * rng.uniform(60, 300, (outliers, 2))
        bad[idx] = True
    return s, uv, bad


def test_distortion_and_outliers_synthetic():
    s, uv, bad = _distorted_scene(3, n=40, outliers=10)
    names = dict(zip(DISTORTION_NAMES, DIST, strict=True))
    r = calibrate(s.points_world, uv, s.width, s.height, K=s.K, distortion=names)
    assert np.array_equal(~r.inliers, bad)
    assert rotation_angle_deg(r.R_cam_from_world, s.R_cam_from_world) < 0.1
    assert r.d_pnp < 1.2
    # Ignoring the lens costs accuracy: the same keypoints posed as if pinhole.
    pinhole = calibrate(s.points_world[~bad], uv[~bad], s.width, s.height, K=s.K)
    assert pinhole.d_pnp > 1.2 * r.d_pnp


def test_few_keypoints_use_every_point():
    s, uv, _ = _distorted_scene(4, n=5)
    r = pose_with_known_intrinsics(s.points_world, uv, s.K, DIST, s.width, s.height)
    assert not r.robust and r.inliers.all()
    assert rotation_angle_deg(r.R_cam_from_world, s.R_cam_from_world) < 0.5
    assert np.max(np.linalg.norm(r.residuals, axis=1)) < 2.0


@pytest.mark.parametrize(
    "bad, field",
    [
        ({"k1": float("nan")}, "intrinsics"),
        ({"k1": 3.0}, "intrinsics.k1"),
        ({"p2": -0.5}, "intrinsics.p2"),
    ],
)
def test_distortion_is_validated(bad, field):
    with pytest.raises(GeometryError) as err:
        distortion_vector(bad)
    assert err.value.field == field
    assert np.array_equal(distortion_vector({"k2": 0.1}), [0.0, 0.1, 0.0, 0.0, 0.0])
