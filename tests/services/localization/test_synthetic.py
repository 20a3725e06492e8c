"""The benchmark renderer: XYZ maps consistent with the pose, photo ≠ render, drift 1–90 px."""

from __future__ import annotations

import numpy as np

from services.geometry.camera import project_points
from services.localization import synthetic as sy
from tests.support import localization as L


def test_xyz_map_reprojects_onto_its_pixels_and_is_nan_where_empty():
    fr = L.corridor_frame()
    h, w = fr.xyz.shape[:2]
    assert fr.xyz.dtype == np.float32 and fr.xyz.shape == (L.H, L.W, 3)
    ii, jj = np.mgrid[0:h:17, 0:w:23]
    X = fr.xyz[ii, jj].reshape(-1, 3).astype(float)
    finite = np.all(np.isfinite(X), axis=1)
    assert finite.mean() > 0.99  # a closed corridor: every ray hits something
    uv = project_points(X[finite], fr.K, fr.R_drift, fr.t_drift)
    expected = np.stack([jj.ravel() + 0.5, ii.ravel() + 0.5], 1)[finite]
    np.testing.assert_allclose(uv, expected, atol=1e-3)
    # looking out of the corridor's open end (no window there) leaves empty pixels
    K = sy.intrinsics(64, 36)
    scene = sy.Scene()
    scene.add(0, 5.0, (-1.0, 0.0), (1.0, 2.0), "wall")
    R, t = sy.pose_from_center(sy.look_rotation(0.0), np.array([0.0, 0.0, 1.0]))
    _, xyz = sy.render_model(scene, K, R, t, 64, 36)
    assert np.isnan(xyz).any() and np.isfinite(xyz).any()
    assert np.allclose(xyz[np.isfinite(xyz[..., 0]), 0], 5.0)


def test_photo_is_textured_lit_and_seeded():
    K = sy.intrinsics(L.W, L.H)
    fr = L.corridor_frame()
    a = sy.render_photo(L.scene(), K, fr.R_true, fr.t_true, np.random.default_rng(1),
                        width=L.W, height=L.H)  # fmt: skip
    b = sy.render_photo(L.scene(), K, fr.R_true, fr.t_true, np.random.default_rng(1),
                        width=L.W, height=L.H)  # fmt: skip
    model, _ = sy.render_model(L.scene(), K, fr.R_true, fr.t_true, L.W, L.H)
    assert a.shape == model.shape and a.dtype == np.uint8
    assert np.array_equal(a, b)
    # not the flat render: different tone and texture inside faces
    assert np.abs(a.astype(int) - model.astype(int)).mean() > 20


def test_trajectory_drift_spans_the_papers_range():
    traj = sy.drifting_trajectory(120, seed=0)
    drift = np.array([f.drift_px for f in traj])
    assert drift.min() < 2.0 and 60.0 < drift.max() <= 90.0 + 1e-9
    # true poses are proper rotations and the drift really moves the camera
    for f in traj[::30]:
        assert np.allclose(f.R_true @ f.R_true.T, np.eye(3), atol=1e-9)
        assert not np.allclose(f.R_true, f.R_drifted)
