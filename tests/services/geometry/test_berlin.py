"""Focal autoset on real photos: the OpenSfM "berlin" reconstruction (three iPhone 4S shots).

Reference focal length: the reconstruction's bundle adjustment (with radial distortion
k1 ≈ 0.089, k2 ≈ −0.23), so an undistorted pinhole fit leaves residuals of several px and only
agreement within a tolerance is expected. Compared with a state-of-the-art estimator on the
same input: pycolmap's P4Pf LO-RANSAC with focal refinement.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from services.geometry.camera import rotation_angle_deg, rotation_from_rvec
from services.geometry.focal import calibrate
from tests.support.data import data_dir

DATA = data_dir("opensfm-berlin")
if os.environ.get("CI") == "true" and not (DATA / "reconstruction_example.json").is_file():
    raise RuntimeError(f"CI must run the real-data tests: no OpenSfM berlin data at {DATA}")
SHOTS = ("01.jpg", "02.jpg", "03.jpg")

pytestmark = pytest.mark.skipif(not (DATA / "reconstruction_example.json").is_file(),
                                reason=f"OpenSfM berlin data not found at {DATA}")


def load_berlin(data_dir: Path = DATA) -> dict:
    """Per shot: world points (n, 3), pixels (n, 2), reference R, t, and the camera."""
    rec = json.loads((data_dir / "reconstruction_example.json").read_text())[0]
    (cam,) = rec["cameras"].values()
    w, h = int(cam["width"]), int(cam["height"])
    side = max(w, h)
    points = {pid: p["coordinates"] for pid, p in rec["points"].items()}
    lines = (data_dir / "tracks_example.csv").read_text().splitlines()[1:]  # after the version
    obs: dict[str, tuple[list, list]] = {shot: ([], []) for shot in rec["shots"]}
    for line in lines:
        image, track_id, _feature, x, y = line.split("\t")[:5]
        if image in obs and track_id in points:
            obs[image][0].append(points[track_id])
            # OpenSfM normalised coordinates → pixels (origin at the top-left corner).
            obs[image][1].append([float(x) * side + w / 2.0, float(y) * side + h / 2.0])
    shots = {}
    for name, shot in rec["shots"].items():
        shots[name] = {
            "X": np.asarray(obs[name][0], dtype=float),
            "uv": np.asarray(obs[name][1], dtype=float),
            "R": rotation_from_rvec(np.asarray(shot["rotation"], dtype=float)),
            "t": np.asarray(shot["translation"], dtype=float),
        }
    return {"width": w, "height": h, "f_scale": cam["focal"] * side / h, "shots": shots}


@pytest.fixture(scope="module")
def berlin() -> dict:
    return load_berlin()


def corrupt(X: np.ndarray, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Replace `fraction` of the 3D points by random points of the cloud's bounding box."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(X), size=int(round(fraction * len(X))), replace=False)
    Xc = X.copy()
    Xc[idx] = rng.uniform(X.min(axis=0), X.max(axis=0), size=(len(idx), 3))
    bad = np.zeros(len(X), dtype=bool)
    bad[idx] = True
    return Xc, bad


def colmap_focal_scale(X, uv, w, h, seed=0) -> float:
    """pycolmap P4Pf LO-RANSAC + focal refinement, default thresholds: the peer."""
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=w, height=h,
                             params=[float(h), w / 2.0, h / 2.0])
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = True
    est.ransac.random_seed = seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = True
    out = pycolmap.estimate_and_refine_absolute_pose(uv, X, camera, est, ref)
    assert out is not None
    return float(camera.params[0]) / h


def test_berlin_loads_hundreds_of_correspondences(berlin):
    for name in SHOTS:
        shot = berlin["shots"][name]
        assert shot["X"].shape[0] > 500 and shot["uv"].shape == (shot["X"].shape[0], 2)
        assert np.all((shot["uv"] >= 0) & (shot["uv"] <= [berlin["width"], berlin["height"]]))


@pytest.mark.parametrize("name", SHOTS)
@pytest.mark.parametrize("fraction", [0.0, 0.3])
def test_auto_finds_the_reconstruction_focal(berlin, name, fraction):
    w, h, f_ref = berlin["width"], berlin["height"], berlin["f_scale"]
    shot = berlin["shots"][name]
    X, bad = corrupt(shot["X"], fraction, seed=SHOTS.index(name))
    r = calibrate(X, shot["uv"], w, h)
    err = abs(r.focal_length_scale / f_ref - 1.0) * 100.0
    assert err < 3.0
    assert rotation_angle_deg(r.R_cam_from_world, shot["R"]) < 0.5
    if fraction:
        # Random 3D points of the bounding box can land near the true ray; nearly all are
        # caught, and distortion makes a handful of real corner points look bad.
        assert np.count_nonzero(~r.inliers & bad) >= 0.97 * bad.sum()
        assert np.count_nonzero(~r.inliers & ~bad) <= 0.02 * (~bad).sum()
    else:
        assert r.inliers.mean() > 0.97
    peer = abs(colmap_focal_scale(X, shot["uv"], w, h) / f_ref - 1.0) * 100.0
    assert err <= peer + 0.5
