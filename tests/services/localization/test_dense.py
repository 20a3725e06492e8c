"""Guided template matching (`detector="template"`): its parts on known truth, and the whole
default pipeline on frames of the benchmark's own 300-frame trajectory."""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
import pytest

from services.geometry.camera import camera_center, project_points, rotation_angle_deg
from services.localization import dense, pipeline
from services.localization import synthetic as sy
from tests.support import localization as L


def _centre_error(R, t, fr) -> float:
    return float(np.linalg.norm(camera_center(R, t) - camera_center(fr.R_true, fr.t_true)))


def _correspondences(seed: int = 0):
    """World points of the corridor frame, their true projections with 0.2 px noise, edge
    weights on half of them (those slid along their edge by up to 10 px) and 20 % outliers."""
    rng = np.random.default_rng(seed)
    fr = L.corridor_frame()
    X = fr.xyz[rng.integers(0, L.H, 400), rng.integers(0, L.W, 400)].astype(float)
    X = X[np.all(np.isfinite(X), axis=1)]
    n = len(X)
    uv = project_points(X, fr.K, fr.R_true, fr.t_true) + rng.normal(0, 0.2, (n, 2))
    angle = rng.uniform(0, np.pi, n)
    axes = np.empty((n, 2, 2))
    axes[:, :, 0] = np.stack([np.cos(angle), np.sin(angle)], 1)  # along the edge
    axes[:, :, 1] = np.stack([-np.sin(angle), np.cos(angle)], 1)  # across it
    weights = np.ones((n, 2))
    edge = rng.random(n) < 0.5
    weights[edge, 0] = 0.0
    uv[edge] += axes[edge, :, 0] * rng.uniform(-10, 10, edge.sum())[:, None]
    bad = rng.random(n) < 0.2
    uv[bad] += rng.uniform(15, 40, (bad.sum(), 2)) * rng.choice([-1, 1], (bad.sum(), 2))
    return fr, X, uv, weights, axes, bad


def test_weighted_fit_recovers_the_pose_from_edges_corners_and_outliers():
    fr, X, uv, weights, axes, bad = _correspondences()
    assert rotation_angle_deg(fr.R_drift, fr.R_true) > 1.0
    fit = dense.fit_pose(X, uv, weights, axes, fr.K, fr.R_drift, fr.t_drift,
                         scales=(16.0, 8.0, 4.0, 2.0, 1.0), kernel="cauchy")  # fmt: skip
    fit = dense.fit_pose(X, uv, weights, axes, fr.K, fit.R_cam_from_world,
                         fit.t_cam_from_world, scales=(1.0, 1.0), kernel="tukey")  # fmt: skip
    assert rotation_angle_deg(fit.R_cam_from_world, fr.R_true) < 0.05
    assert _centre_error(fit.R_cam_from_world, fit.t_cam_from_world, fr) < 0.01
    # edge points slid along their edge are inliers; outliers whose error is across their
    # edge (or at a corner) by more than 4 px are not
    true_err = dense.weighted_residuals(X, uv, weights, axes, fr.K, fr.R_true, fr.t_true)
    far = bad & (np.linalg.norm(true_err, axis=1) > 4.0)
    assert far.sum() > 20
    assert np.all(fit.residuals[~bad] < 1.5) and np.all(fit.residuals[far] > 2.0)
    assert dense.rotation_std_deg(fit.hessian) < 0.05


def test_residuals_along_an_edge_do_not_count():
    fr, X, uv, weights, axes, _ = _correspondences()
    proj = project_points(X[:5], fr.K, fr.R_true, fr.t_true)
    w = np.array([[0.0, 1.0]] * 5)
    along = proj + axes[:5, :, 0] * 7.0
    e = dense.weighted_residuals(X[:5], along, w, axes[:5], fr.K, fr.R_true, fr.t_true)
    np.testing.assert_allclose(e, 0.0, atol=1e-9)
    across = proj + axes[:5, :, 1] * 3.0
    e = dense.weighted_residuals(X[:5], across, w, axes[:5], fr.K, fr.R_true, fr.t_true)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 3.0, atol=1e-9)


def test_parallel_edges_alone_leave_the_pose_undetermined():
    fr, X, uv, _, _, _ = _correspondences()
    # every point on a vertical edge: only the horizontal position is measured
    axes = np.tile(np.array([[0.0, 1.0], [1.0, 0.0]]), (len(X), 1, 1))
    weights = np.tile([0.0, 1.0], (len(X), 1))
    true_uv = project_points(X, fr.K, fr.R_true, fr.t_true)
    fit = dense.fit_pose(X, true_uv, weights, axes, fr.K, fr.R_true, fr.t_true, scales=(1.0,))
    assert dense.rotation_std_deg(fit.hessian) > 1.0
    full = dense.fit_pose(X, true_uv, np.ones_like(weights), axes, fr.K, fr.R_true, fr.t_true,
                          scales=(1.0,))  # fmt: skip
    assert dense.rotation_std_deg(full.hessian) < 0.05


def test_template_matching_is_sub_pixel():
    fr = L.corridor_frame()
    grey = cv2.cvtColor(fr.render, cv2.COLOR_RGB2GRAY)
    shift = np.array([2.3, -1.6])
    A = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    moved = cv2.warpAffine(grey, A, (L.W, L.H), flags=cv2.INTER_CUBIC,
                           borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
    samples = dense.edge_samples(grey, fr.xyz, camera_center(fr.R_drift, fr.t_drift))
    corners = samples.weights.min(1) > 0.5
    assert corners.sum() >= 10 and len(samples.xy) >= 50
    m, score = dense.match_templates(dense.log_gradient(moved), dense.log_gradient(grey),
                                     samples.xy, samples.xy, half=10, search=4)  # fmt: skip
    ok = np.isfinite(m[:, 0]) & (score > 0.9) & corners
    assert ok.sum() >= 10
    err = m[ok] - samples.xy[ok] - shift
    assert np.median(np.linalg.norm(err, axis=1)) < 0.25


def test_template_matching_leaves_out_what_it_cannot_search():
    # a NaN prediction, a window beyond the image, a patch over the border: NaN and score 0,
    # the other points matched as if alone (the window arithmetic is done for all at once)
    fr = L.corridor_frame()
    grey = cv2.cvtColor(fr.render, cv2.COLOR_RGB2GRAY)
    rep = dense.log_gradient(grey)
    samples = dense.edge_samples(grey, fr.xyz, camera_center(fr.R_drift, fr.t_drift))
    xy = np.vstack([samples.xy[:20], [[3.5, 60.5]]])  # the last: its patch leaves the image
    predicted = xy + 1.0
    predicted[2] = np.nan
    predicted[5] = [1e9, -1e9]
    m, score = dense.match_templates(rep, rep, xy, predicted, half=10, search=4)
    for k in (2, 5, 20):
        assert np.isnan(m[k]).all() and score[k] == pytest.approx(0.0, abs=1e-12)
    alone = [dense.match_templates(rep, rep, xy[k : k + 1], predicted[k : k + 1], half=10,
                                   search=4) for k in range(20)]  # fmt: skip
    np.testing.assert_allclose(m[:20], np.vstack([a[0] for a in alone]), atol=1e-6)
    np.testing.assert_allclose(score[:20], np.concatenate([a[1] for a in alone]), atol=1e-6)
    # a point matched against itself lands on itself (one on a straight edge may slide along
    # it: the median)
    same = np.isfinite(m[:20, 0]) & (score[:20] > 0.99)
    assert same.sum() >= 10
    assert np.median(np.linalg.norm(m[:20][same] - xy[:20][same], axis=1)) < 0.05
    empty = dense.match_templates(rep, rep, np.zeros((0, 2)), np.zeros((0, 2)), half=10, search=4)
    assert empty[0].shape == (0, 2) and empty[1].shape == (0,)


@lru_cache(maxsize=8)
def _benchmark_frame(index: int) -> sy.FramePair:
    """Frame `index` of bench/localize.py's 300-frame trajectory (seed 0), full size."""
    traj = sy.drifting_trajectory(300, seed=0)
    return sy.make_frame(L.scene(), traj[index], sy.intrinsics(), seed=0)


@pytest.mark.parametrize("index", [0, 60, 180])
def test_default_recovers_the_true_pose_on_benchmark_frames(index):
    fp = _benchmark_frame(index)
    f = fp.frame
    r = pipeline.localize(fp.photo, fp.render, fp.xyz, fp.K, f.R_drifted, f.t_drifted)
    assert pipeline.Params().detector == "auto" and r.method == "template"
    assert r.status == "ok" and r.inliers >= 50
    assert rotation_angle_deg(f.R_drifted, f.R_true) > 0.3
    assert rotation_angle_deg(r.R_cam_from_world, f.R_true) < 0.2
    err = np.linalg.norm(camera_center(r.R_cam_from_world, r.t_cam_from_world)
                         - camera_center(f.R_true, f.t_true))  # fmt: skip
    assert err < 0.03
    assert r.rmse_before_px > 3.0 and r.rmse_after_px < 1.0
    assert r.rotation_std_deg is not None and r.rotation_std_deg <= 0.25


def test_a_view_that_does_not_fix_the_pose_is_refused_not_answered_wrongly():
    # frame 222: a doorway and a pilaster on plain walls, parallel edges only
    fp = _benchmark_frame(222)
    f = fp.frame
    template = pipeline.Params(detector="template")
    r = pipeline.localize(fp.photo, fp.render, fp.xyz, fp.K, f.R_drifted, f.t_drifted, template)
    assert r.status == "insufficient_matches"
    assert r.rotation_std_deg is None or r.rotation_std_deg > 0.25
    np.testing.assert_array_equal(r.R_cam_from_world, f.R_drifted)
    # the default (auto) keeps that refusal: the geometry does not fix the pose, so edges,
    # seeing the same geometry, are not asked (pipeline.template_hands_over)
    r = pipeline.localize(fp.photo, fp.render, fp.xyz, fp.K, f.R_drifted, f.t_drifted)
    assert r.status == "insufficient_matches" and r.method == "template"
    np.testing.assert_array_equal(r.R_cam_from_world, f.R_drifted)


def test_auto_hands_over_to_edges_only_when_the_template_fit_fixed_the_pose():
    p = pipeline.Params()

    def refused(matches: int, std: float | None) -> pipeline.Result:
        return pipeline.Result("insufficient_matches", np.eye(3), np.zeros(3), None, None, 0,
                               matches, matches, 0, 0, 0.0, rotation_std_deg=std)  # fmt: skip

    assert pipeline.template_hands_over(refused(200, 0.12), p)  # matches disagree: real photos
    assert not pipeline.template_hands_over(refused(200, 0.30), p)  # parallel edges only
    assert not pipeline.template_hands_over(refused(200, None), p)
    assert not pipeline.template_hands_over(refused(p.min_inliers - 1, 0.05), p)  # nothing matched
    # stopped after the coarse stage (the render unlike the photo): edges, whatever else
    gap = refused(0, None)
    gap.appearance_gap = True
    assert pipeline.template_hands_over(gap, p)


@pytest.mark.parametrize("index", [0, 60, 122, 180, 229])
def test_the_appearance_gap_exit_spares_the_synthetic_walk(index):
    # auto's cheap exit (template stops after its coarse stage when its best coarse pose
    # lines the render up with the photo worse than min_coarse_alignment) must not fire on
    # the synthetic walk, where the render looks like the photo: even at 1.5 × the gate the
    # full template runs (its fine stage), so the frames it localises (0, 60, 180), the one
    # it refuses for disagreeing matches and hands to edges (122) and the one it refuses as
    # undetermined (229) keep their verdicts (coarse scores: ≥ 0.33 on the walk, ≤ 0.15 on
    # real photos against untextured renders)
    fp = _benchmark_frame(index)
    f = fp.frame
    strict = pipeline.Params(min_coarse_alignment=1.5 * pipeline.TEMPLATE_MIN_COARSE)
    r = pipeline.localize(fp.photo, fp.render, fp.xyz, fp.K, f.R_drifted, f.t_drifted, strict)
    assert "fine" in r.timings_ms
    expected = {0: "ok", 60: "ok", 180: "ok", 122: "ok", 229: "insufficient_matches"}[index]
    assert r.status == expected
    assert r.method == ("edges" if index == 122 else "template")


def test_alignment_score_is_highest_at_the_true_pose():
    fp = _benchmark_frame(60)
    f = fp.frame
    grey_photo = cv2.cvtColor(fp.photo, cv2.COLOR_RGB2GRAY)
    grey_render = cv2.cvtColor(fp.render, cv2.COLOR_RGB2GRAY)
    s = dense.edge_samples(grey_render, fp.xyz, camera_center(f.R_drifted, f.t_drifted))
    a, b = dense.log_gradient(grey_photo), dense.log_gradient(grey_render)

    def score(R, t):
        uv = project_points(s.points_world, fp.K, R, t)
        return dense.alignment_score(a, b, s.xy, uv, half=dense.FINE_HALF)

    at_truth, at_drift = score(f.R_true, f.t_true), score(f.R_drifted, f.t_drifted)
    # An NCC of unit vectors is ≤ 1 only up to rounding.
    assert 0.0 <= at_drift < at_truth <= 1.0 + 1e-9
    assert at_truth > 0.5
    # a point whose patch leaves the image counts 0, it does not raise
    off = np.full((len(s.xy), 2), np.nan)
    assert dense.alignment_score(a, b, s.xy, off, half=dense.FINE_HALF) == 0.0


def test_shift_candidates_include_the_shift_of_a_shifted_image():
    fr = L.corridor_frame()
    grey = cv2.cvtColor(fr.render, cv2.COLOR_RGB2GRAY)
    A = np.float32([[1, 0, -30.0], [0, 1, 12.0]])
    moved = cv2.warpAffine(grey, A, (L.W, L.H), borderMode=cv2.BORDER_REPLICATE)
    found = dense.shift_candidates(moved, grey, 60.0)
    assert 1 <= len(found) <= 2
    assert np.linalg.norm(found[0] - [-30.0, 12.0]) < 3.0


@pytest.mark.parametrize("index", [8, 142])
def test_frames_the_shift_prior_misled_are_now_localised(index):
    # 8: phase correlation reports a 196 px shift for a 7 px drift; 142: plain room walls at
    # 86 px of drift, where phase correlation finds nothing and the true displacement lies
    # outside the ±40 px window around no shift (before: accepted 16.6° and 8.1° off)
    fp = _benchmark_frame(index)
    f = fp.frame
    r = pipeline.localize(fp.photo, fp.render, fp.xyz, fp.K, f.R_drifted, f.t_drifted)
    assert r.status == "ok"
    assert rotation_angle_deg(r.R_cam_from_world, f.R_true) < 0.2
    assert r.alignment_score is not None and r.alignment_score > 0.4


def test_a_fit_most_matches_disagree_with_is_refused_and_handed_to_edges():
    # frame 122: repeated corridor bays; template's best prior pose is 1.6° off with a confident
    # rotation, but a third of its fine matches are not inliers
    fp = _benchmark_frame(122)
    f = fp.frame
    template = pipeline.Params(detector="template")
    r = pipeline.localize(fp.photo, fp.render, fp.xyz, fp.K, f.R_drifted, f.t_drifted, template)
    assert r.status == "insufficient_matches"
    assert r.inliers < 0.75 * r.matches
    np.testing.assert_array_equal(r.R_cam_from_world, f.R_drifted)
    # its fit fixed the pose, so the default (auto) hands the frame to edges, which land on
    # the true pose (measured 0.18° off from a 4.3° drift)
    assert pipeline.template_hands_over(r, template)
    r = pipeline.localize(fp.photo, fp.render, fp.xyz, fp.K, f.R_drifted, f.t_drifted)
    assert r.status == "ok" and r.method == "edges"
    assert rotation_angle_deg(f.R_drifted, f.R_true) > 2.0
    assert rotation_angle_deg(r.R_cam_from_world, f.R_true) < 0.5
