"""Dense two-view stereo (services/geometry/stereo.py): rectification from the calibration,
SGBM with its filters and sub-pixel refinement, triangulation, voxel fusion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.geometry import stereo
from services.geometry.errors import GeometryError
from services.inspection.rig_render import cast_rays, render_rig_capture


def _texture(w: int, h: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (h // 4, w // 4)).astype(np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


@pytest.mark.parametrize("along", ["x", "y"])
def test_rectified_rows_are_epipolar_lines(along):
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    a = np.radians(8.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    base = np.array([-0.3, 0.02, 0.01]) if along == "x" else np.array([0.02, 0.3, 0.01])
    rect = stereo.rectify_pair(K, K, R, base, (320, 240))
    assert rect.vertical == (along == "y")
    rng = np.random.default_rng(1)
    X1 = np.stack([rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(3, 6, 50)], 1)
    X2 = X1 @ R.T + base
    ref, other = (X2, X1) if rect.swapped else (X1, X2)
    K_ref, K_other = stereo.opencv_K(K), stereo.opencv_K(K)
    xr = ref @ rect.R1.T  # the reference's rectified frame
    p1 = xr @ rect.P1[:, :3].T + rect.P1[:, 3]
    p2 = xr @ rect.P2[:, :3].T + rect.P2[:, 3]
    uv1, uv2 = p1[:, :2] / p1[:, 2:], p2[:, :2] / p2[:, 2:]
    q = 1 if rect.vertical else 0
    assert np.allclose(uv1[:, 1 - q], uv2[:, 1 - q], atol=1e-9)  # the same epipolar line
    disp = uv1[:, q] - uv2[:, q]
    assert np.all(disp > 0)
    # the rectification maps send those rectified pixels to where each camera sees the point
    w, h = rect.size
    for uv, maps, X in ((uv1, rect.maps1, ref), (uv2, rect.maps2, other)):
        src = X @ K_ref.T if maps is rect.maps1 else X @ K_other.T
        src = src[:, :2] / src[:, 2:]
        c, r = np.round(uv).astype(int).T
        inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        assert inside.mean() > 0.5
        got = np.stack([maps[0][r[inside], c[inside]], maps[1][r[inside], c[inside]]], 1)
        assert np.max(np.abs(got - src[inside])) < 1.5
    # triangulating through Q from the rectified disparity gives the point back
    hom = np.c_[uv1, disp, np.ones(len(disp))] @ rect.Q.T
    back = (hom[:, :3] / hom[:, 3:]) @ rect.R1
    assert np.allclose(back, ref, atol=1e-9)


def test_match_recovers_a_known_shift_sub_pixel():
    left = _texture(240, 160)
    shift = 7.3
    right = cv2.warpAffine(left, np.float32([[1, 0, -shift], [0, 1, 0]]), (240, 160))
    p = stereo.StereoParams(num_disparities=16)
    refined = stereo.match(left, right, p)
    raw = stereo.match(left, right, stereo.replace(p, refine_iterations=0))
    core = np.s_[20:-20, 40:-20]
    d = refined.disparity[core]
    assert (d > stereo.INVALID).mean() > 0.95
    assert abs(np.median(d) - shift) < 0.05
    # SGBM's parabola alone is pulled towards the integer (pixel locking)
    assert abs(np.median(raw.disparity[core]) - shift) > abs(np.median(d) - shift)
    c = refined.confidence[core]
    assert c.min() >= 0.0 and c.max() <= 10.0 and np.median(c) > 7.0


def test_filters_reject_what_cannot_match():
    left = _texture(200, 120, seed=2)
    right = _texture(200, 120, seed=3)  # unrelated views: no true match anywhere
    ours = stereo.match(left, right, stereo.StereoParams(num_disparities=32))
    raw = stereo.match(
        left, right, stereo.StereoParams.unfiltered(stereo.StereoParams(num_disparities=32))
    )
    assert (raw.disparity > stereo.INVALID).mean() > 0.5
    assert (ours.disparity > stereo.INVALID).mean() < 0.1
    assert ours.counts["lr_rejected"] + ours.counts["score_rejected"] > 0


def test_reconstruct_pair_on_the_rendered_rig():
    a = render_rig_capture(station=86.0, seed=1, width=160, height=128)
    b = render_rig_capture(station=86.5, seed=2, width=160, height=128)
    R1, t1 = a.cam_from_world(2)
    R2, t2 = b.cam_from_world(2)
    R, t = R2 @ R1.T, t2 - R2 @ R1.T @ t1
    pc = stereo.reconstruct_pair(a.images[2], b.images[2], a.K[2], b.K[2], R, t)
    assert pc.rect.vertical  # along the tunnel: image y
    ref, (Rr, tr) = (b, (R2, t2)) if pc.rect.swapped else (a, (R1, t1))
    rays = stereo.rectified_rays(pc.rect) @ Rr
    truth = cast_rays(ref.tunnel, ref.station, -Rr.T @ tr, rays)
    ok = np.isfinite(pc.depth)
    assert ok.sum() > 5000
    rel = np.abs(pc.depth[ok] - truth[ok]) / truth[ok]
    assert np.median(rel) < 0.015  # 160 px wide: f = 80 px
    assert len(pc.points_cam) == ok.sum() == len(pc.colors) == len(pc.confidence)
    assert np.allclose(pc.points_cam[:, 2] > 0, True)


def test_voxel_fusion_keeps_the_best_observation():
    pts = np.array([[0.001, 0.001, 0.001], [0.004, 0.002, 0.003], [0.5, 0.5, 0.5]])
    conf = np.array([1.0, 9.0, 3.0], dtype=np.float32)
    keep = stereo.voxel_fuse(pts, conf, 0.01)
    assert keep.tolist() == [1, 2]
    with pytest.raises(GeometryError):
        stereo.voxel_fuse(pts, conf, 0.0)


def test_bad_inputs():
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    with pytest.raises(GeometryError, match="baseline"):
        stereo.rectify_pair(K, K, np.eye(3), np.zeros(3), (320, 240))
    with pytest.raises(GeometryError, match="multiple of 16"):
        stereo.StereoParams(num_disparities=20).check()
    with pytest.raises(GeometryError, match="odd"):
        stereo.StereoParams(block_size=4).check()
    with pytest.raises(GeometryError, match="same size"):
        stereo.reconstruct_pair(
            np.zeros((10, 10), np.uint8),
            np.zeros((12, 10), np.uint8),
            K,
            K,
            np.eye(3),
            np.array([-0.1, 0, 0]),
        )


def test_normalised_matching_survives_an_exposure_and_fall_off_difference():
    """Issue 16 §1: the second view 0.6× as bright with a fall-off across it (another
    capture's exposure, the rig's LEDs): on locally normalised images SGBM still matches
    nearly every pixel at the right disparity (bench/dense.py measures the gain on the rig),
    and the per-pixel stage map accounts for every lost pixel, with and without."""
    left = _texture(240, 160, seed=4)
    shift = 6.6
    right = cv2.warpAffine(left, np.float32([[1, 0, -shift], [0, 1, 0]]), (240, 160))
    ramp = np.linspace(1.0, 0.45, 240)[None, :]
    right = np.clip(right.astype(np.float64) * 0.6 * ramp + 12, 0, 255).astype(np.uint8)
    core = np.s_[20:-20, 40:-20]
    kept = {}
    for w in (0, 9):
        d = stereo.match(left, right, stereo.StereoParams(num_disparities=16, normalise_window=w))
        ok = d.disparity[core] > stereo.INVALID
        kept[w] = ok.mean()
        # every dropped pixel names the stage that dropped it, and the counts agree
        assert np.array_equal(d.stage == stereo.STAGE_KEPT, d.disparity > stereo.INVALID)
        assert (d.stage == stereo.STAGE_LR).sum() == d.counts["lr_rejected"]
        assert (d.stage == stereo.STAGE_SCORE).sum() == d.counts["score_rejected"]
        assert (d.stage == stereo.STAGE_REFINE).sum() == d.counts["refine_rejected"]
        if w:
            assert abs(np.median(d.disparity[core][ok]) - shift) < 0.1
    assert kept[9] > 0.95
