"""The synthetic rig renderer (issue 16): exact depth on the lining, overlapping neighbours
that see the same texture, the spall, per-camera exposure; deterministic."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.inspection.rig_render import TunnelModel, render_rig_capture


@pytest.fixture(scope="module")
def capture():
    return render_rig_capture(station=87.0, seed=3, width=160, height=128)


def _project(capture, j, X):
    R, t = capture.cam_from_world(j)
    x = X @ R.T + t
    uv = (x @ capture.K[j].T)[:, :2] / x[:, 2:3]
    return uv, x[:, 2]


def test_depth_is_exact_on_the_lining(capture):
    for i in range(7):
        X = capture.world_points(i).reshape(-1, 3)
        assert np.isfinite(X).all()
        s, theta, rad = capture.tunnel.surface_coords(87.0, X)
        target = capture.tunnel.radius_m + capture.tunnel.deviation_mm(s, theta) / 1000.0
        assert np.max(np.abs(rad - target)) < 1e-5  # metres
        # the depth is along the camera z: re-projecting gives the pixel centres back
        uv, z = _project(capture, i, X)
        h, w = capture.depth[i].shape
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        assert np.max(np.abs(uv - np.stack([u.ravel(), v.ravel()], 1))) < 1e-6
        assert np.allclose(z, capture.depth[i].ravel(), rtol=1e-6)


def _detail(image):
    grey = image.mean(axis=2)
    return grey - cv2.GaussianBlur(grey, (0, 0), 4.0)


def test_neighbours_overlap_and_see_the_same_texture(capture):
    h, w = capture.depth[0].shape
    for i in range(7):
        j = (i + 1) % 7
        X = capture.world_points(i).reshape(-1, 3)
        uv, z = _project(capture, j, X)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w - 1) & (uv[:, 1] >= 0)
        inside &= uv[:, 1] < h - 1
        assert 0.25 < inside.mean() < 0.75, (i, inside.mean())
        # the same point is at camera j's depth there (no occlusion inside a cylinder)
        c, r = np.floor(uv[inside]).astype(int).T
        Xj = capture.world_points(j)[r, c]
        assert np.median(np.linalg.norm(Xj - X[inside], axis=1)) < 0.03
        # and has the same texture (high-passed: shading, vignetting and exposure differ)
        gi = _detail(capture.images[i]).ravel()[inside]
        gj = _detail(capture.images[j])[r, c]
        same = np.corrcoef(gi, gj)[0, 1]
        shifted = np.roll(gj, len(gj) // 2)  # other points: far less alike
        assert same > 0.6 and same > abs(np.corrcoef(gi, shifted)[0, 1]) + 0.25


def test_spall_exposure_and_determinism(capture):
    again = render_rig_capture(station=87.0, seed=3, width=160, height=128)
    assert all(np.array_equal(a, b) for a, b in zip(capture.images, again.images, strict=True))
    other = render_rig_capture(station=87.0, seed=4, width=160, height=128)
    assert not np.allclose(other.R_rig_from_world, capture.R_rig_from_world)
    assert max(capture.exposures) / min(capture.exposures) > 1.2
    spall_px = 0
    for i in range(7):
        X = capture.world_points(i).reshape(-1, 3)
        s, theta, _ = capture.tunnel.surface_coords(87.0, X)
        dev = capture.tunnel.deviation_mm(s, theta)
        deep = dev > 20.0
        spall_px += int(deep.sum())
        if deep.sum() > 20:
            bgr = capture.images[i].reshape(-1, 3).astype(float)
            # exposed aggregate is reddish: red above blue, unlike the grey lining
            assert np.mean(bgr[deep, 2] - bgr[deep, 0]) > 20
            assert abs(np.mean(bgr[~deep, 2] - bgr[~deep, 0])) < 15
    assert spall_px > 200
    # without defects the lining is the plain cylinder
    plain = render_rig_capture(
        station=87.0, seed=3, width=64, height=48, tunnel=TunnelModel(defects=())
    )
    X = plain.world_points(1).reshape(-1, 3)
    _, _, rad = plain.tunnel.surface_coords(87.0, X)
    assert np.max(np.abs(rad - 3.5)) < 1e-6


def test_bad_arguments():
    with pytest.raises(ValueError, match="width"):
        render_rig_capture(station=0.0, seed=0, width=4)
    with pytest.raises(ValueError, match="hfov"):
        render_rig_capture(station=0.0, seed=0, hfov_deg=179.0)
