"""Principal point (and k1) with f from many keypoints (issue 14 §2), against pycolmap's
single-focal P4Pf on the same correspondences, and the gates that keep the centred model."""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest

from services.geometry.calibrated import project_distorted
from services.geometry.camera import rotation_angle_deg
from services.geometry.focal import calibrate
from tests.services.geometry.test_berlin import DATA, load_berlin

W, H = 1280, 1024


def off_centre_scene(
    seed: int,
    *,
    n: int = 400,
    offset=(0.01, -0.01),
    k1: float = 0.0,
    noise_px: float = 0.5,
    depth=(5.0, 40.0),
    focal_scale: float = 1.0,
):
    """Points seen at depths spread over `depth` m by a camera whose principal point is off
    the centre by `offset` × the width (x, y); k1 radial distortion. Returns X, uv, K, R, t."""
    rng = np.random.default_rng(seed)
    f = focal_scale * H
    K = np.array([[f, 0, W / 2 + offset[0] * W], [0, f, H / 2 + offset[1] * W], [0, 0, 1.0]])
    uv_true = rng.uniform([20, 20], [W - 20, H - 20], size=(n, 2))
    z = rng.uniform(*depth, n)
    x_cam = np.c_[(uv_true - K[:2, 2]) / f * z[:, None], z]
    R, _ = cv2.Rodrigues(rng.normal(0, 0.3, 3))
    C = rng.uniform(-10, 10, 3)
    X = x_cam @ R + C
    t = -R @ C
    uv = project_distorted(X, K, np.array([k1, 0, 0, 0, 0.0]), R, t)
    return X, uv + rng.normal(0, noise_px, uv.shape), K, R, t


def p4pf(X, uv):
    cam = pycolmap.Camera(
        model="SIMPLE_PINHOLE", width=W, height=H, params=[float(H), W / 2.0, H / 2.0]
    )
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = True
    est.ransac.random_seed = 0
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = True
    out = pycolmap.estimate_and_refine_absolute_pose(uv, X, cam, est, ref)
    assert out is not None
    return float(cam.params[0]), np.asarray(out["cam_from_world"].rotation.matrix())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_off_centre_principal_point_beats_p4pf(seed):
    X, uv, K, R, _ = off_centre_scene(seed)
    r = calibrate(X, uv, W, H)
    fit = r.intrinsics_fit
    assert fit is not None and fit.estimated, fit
    assert abs(r.K[0, 2] - K[0, 2]) < 4 * fit.sigma["cx_px"] + 0.2
    assert abs(r.K[1, 2] - K[1, 2]) < 4 * fit.sigma["cy_px"] + 0.2
    assert abs(r.K[0, 0] - K[0, 0]) < 4 * fit.sigma["f_px"] + 0.2
    assert 0.05 < fit.sigma["cx_px"] < 1.0 and 0.02 < fit.sigma["f_px"] < 1.0
    err_f, err_rot = abs(r.K[0, 0] / K[0, 0] - 1), rotation_angle_deg(r.R_cam_from_world, R)
    f_peer, R_peer = p4pf(X, uv)
    peer_f, peer_rot = abs(f_peer / K[0, 0] - 1), rotation_angle_deg(R_peer, R)
    assert err_f < peer_f and err_rot < 0.1 * peer_rot
    assert err_rot < 0.05 and r.d_pnp < 0.8
    centred = calibrate(X, uv, W, H, principal_point="centred")
    assert centred.intrinsics_fit is None
    assert centred.K[0, 2] == pytest.approx(W / 2) and centred.K[1, 2] == pytest.approx(H / 2)
    assert rotation_angle_deg(centred.R_cam_from_world, R) > 0.5  # what the offset costs


def test_k1_with_the_principal_point():
    X, uv, K, R, _ = off_centre_scene(3, n=600, k1=-0.08, focal_scale=0.8)
    r = calibrate(X, uv, W, H, estimate_k1=True)
    fit = r.intrinsics_fit
    assert fit.estimated and "k1" in fit.sigma
    assert abs(fit.k1 + 0.08) < 4 * fit.sigma["k1"] + 1e-3
    assert r.distortion == {"k1": pytest.approx(fit.k1)}
    assert rotation_angle_deg(r.R_cam_from_world, R) < 0.05
    assert np.median(np.linalg.norm(r.residuals, axis=1)) < 0.8  # distorted pixels


@pytest.mark.parametrize(
    "kw, why",
    [
        (dict(n=60), "needs 100"),
        (dict(depth=(30.0, 31.0)), "depth spread"),
        (dict(offset=(0.0015, 0.001)), "centred model is kept"),
    ],
)
def test_centred_model_kept_when_the_data_cannot_carry_it(kw, why):
    X, uv, K, R, _ = off_centre_scene(4, **kw)
    r = calibrate(X, uv, W, H)
    assert r.intrinsics_fit is not None and not r.intrinsics_fit.estimated
    assert why in r.intrinsics_fit.reason
    assert r.K[0, 2] == pytest.approx(W / 2) and r.K[1, 2] == pytest.approx(H / 2)


@pytest.mark.skipif(not (DATA / "reconstruction_example.json").is_file(), reason="no berlin")
def test_berlin_keeps_its_centred_principal_point():
    data = load_berlin()
    for shot in data["shots"].values():
        r = calibrate(shot["X"], shot["uv"], data["width"], data["height"])
        assert not r.intrinsics_fit.estimated and r.intrinsics_fit.sigma["f_px"] > 0
