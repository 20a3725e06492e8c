"""Robust PnP and the whole pipeline on rendered scenes with known truth."""

from __future__ import annotations

import numpy as np
import pytest

from services.geometry.camera import camera_center, project_points, rotation_angle_deg
from services.localization import pipeline, pose
from tests.support import localization as L


@pytest.mark.parametrize("estimator", pose.ESTIMATORS)
def test_estimators_recover_the_pose_with_40_percent_outliers(estimator):
    rng = np.random.default_rng(1)
    fr = L.corridor_frame()
    X = fr.xyz[rng.integers(0, L.H, 300), rng.integers(0, L.W, 300)].astype(float)
    X = X[np.all(np.isfinite(X), axis=1)]
    uv = project_points(X, fr.K, fr.R_true, fr.t_true) + rng.normal(0, 0.3, (len(X), 2))
    bad = rng.random(len(X)) < 0.4
    offset = rng.uniform(-80, 80, (bad.sum(), 2))
    uv[bad] += offset
    far = np.zeros(len(X), bool)
    far[np.flatnonzero(bad)[np.linalg.norm(offset, axis=1) > 5.0]] = True
    est = pose.estimate(X, uv, fr.K, estimator=estimator)
    assert est is not None
    assert rotation_angle_deg(est.R_cam_from_world, fr.R_true) < 0.1
    assert np.linalg.norm(camera_center(est.R_cam_from_world, est.t_cam_from_world)
                          - camera_center(fr.R_true, fr.t_true)) < 0.02  # fmt: skip
    assert not np.any(far[est.inliers])  # real outliers are never inliers


def test_rmse_is_the_papers_formula():
    fr = L.corridor_frame()
    X = fr.xyz[100:110, 50].astype(float)
    uv = project_points(X, fr.K, fr.R_true, fr.t_true)
    assert pose.rmse_px(uv, X, fr.K, fr.R_true, fr.t_true) == pytest.approx(0.0, abs=1e-9)
    assert pose.rmse_px(uv + [3.0, 4.0], X, fr.K, fr.R_true, fr.t_true) == pytest.approx(5.0)


@pytest.mark.parametrize(
    "kw", [{}, {"detector": "akaze", "adapter": "none"}, {"detector": "sift", "adapter": "clahe"}]
)
def test_pipeline_corrects_a_drifted_pose(kw):
    fr = L.corridor_frame()
    r = pipeline.localize(fr.photo, fr.render, fr.xyz, fr.K, fr.R_drift, fr.t_drift,
                          pipeline.Params(**kw))  # fmt: skip
    assert r.status == "ok" and r.inliers >= 20
    assert rotation_angle_deg(fr.R_drift, fr.R_true) > 1.0
    assert rotation_angle_deg(r.R_cam_from_world, fr.R_true) < 0.3
    assert r.rmse_before_px > 5.0 and r.rmse_after_px < 1.5


def test_a_plain_wall_is_insufficient_not_an_error():
    fr = L.corridor_frame()
    flat = np.full_like(fr.photo, 128)
    r = pipeline.localize(flat, flat, fr.xyz, fr.K, fr.R_drift, fr.t_drift, pipeline.Params())
    assert r.status == "insufficient_matches" and r.inliers < 10
    np.testing.assert_array_equal(r.R_cam_from_world, fr.R_drift)
