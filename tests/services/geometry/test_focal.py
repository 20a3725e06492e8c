"""Focal length autoset (paper 001 §4): smoke, bad input, shape, accuracy.

Tolerances on f are tied to what the geometry allows: `focal_crlb_pct` gives the Cramér–Rao
bound of each synthetic view, so a failure here means the solver, not the scene, got worse.
"""

import numpy as np
import pytest

from services.geometry.camera import camera_center, project_points, rotation_angle_deg
from services.geometry.errors import GeometryError
from services.geometry.focal import (
    CalibrationResult,
    calibrate,
    d_pnp_curve,
    validate_correspondences,
)
from tests.services.geometry.scenes import focal_crlb_pct, synthetic_scene

CAMERAS = [(1280, 1024, 1.8), (720, 624, 1.3)]  # colour and thermal, like paper Table 1


def _scene(seed, cam=0, **kw):
    w, h, f = CAMERAS[cam]
    return synthetic_scene(seed=seed, width=w, height=h, focal_scale=f, **kw)


def _f_err_pct(result: CalibrationResult, scene) -> float:
    return abs(result.focal_length_scale / scene.focal_scale - 1.0) * 100.0


def _cal(scene, **kw) -> CalibrationResult:
    return calibrate(scene.points_world, scene.points_image, scene.width, scene.height, **kw)


# ----------------------------------------------------------------------------- smoke, shape


@pytest.mark.parametrize("method", ["auto", "ternary"])
def test_result_shapes_and_consistency(method):
    s = _scene(0, n=32)
    r = _cal(s, method=method)
    assert r.method == method
    assert r.K.shape == (3, 3) and r.R_cam_from_world.shape == (3, 3)
    assert r.t_cam_from_world.shape == (3,)
    assert r.inliers.shape == (32,) and r.inliers.dtype == bool
    assert r.residuals.shape == (32, 2)
    assert r.K[0, 0] == pytest.approx(r.focal_length_scale * s.height)
    assert r.K[1, 1] == r.K[0, 0] and tuple(r.K[:2, 2]) == (640.0, 512.0)
    # Residuals are reprojected − observed, and the metrics are eqs. 15, 17, 18 over inliers.
    proj = project_points(s.points_world, r.K, r.R_cam_from_world, r.t_cam_from_world)
    np.testing.assert_allclose(r.residuals, proj - s.points_image, atol=1e-9)
    res = r.residuals[r.inliers]
    assert r.d_pnp == pytest.approx(np.mean(np.linalg.norm(res, axis=1)))
    assert r.ex_pct == pytest.approx(np.mean(np.abs(res[:, 0])) / 1280 * 100)
    assert r.ey_pct == pytest.approx(np.mean(np.abs(res[:, 1])) / 1024 * 100)
    assert r.elapsed_ms > 0 and r.iterations > 0 and len(r.search_trace) > 0
    assert all(len(pair) == 2 for pair in r.search_trace)


def test_known_intrinsics_give_pose_only():
    s = _scene(1, n=20)
    r = _cal(s, K=s.K, method="ternary")  # K given wins over the method
    assert r.method == "fixed" and r.iterations == 0 and r.search_trace == ()
    assert r.focal_length_scale == pytest.approx(s.focal_scale)
    assert r.inliers.all()
    assert rotation_angle_deg(r.R_cam_from_world, s.R_cam_from_world) < 0.1


def test_known_intrinsics_accept_a_fronto_parallel_plane():
    exact = synthetic_scene(seed=0, n=16, planar="fronto", noise_px=0.0)
    r = _cal(exact, K=exact.K)
    assert rotation_angle_deg(r.R_cam_from_world, exact.R_cam_from_world) < 1e-4
    # With noise the tilt of a plane seen head-on at 19 m is weakly observed (IPPE's two-fold
    # ambiguity), so only a loose bound on rotation; the reprojection must still be tight.
    s = synthetic_scene(seed=0, n=16, planar="fronto")
    r = _cal(s, K=s.K)
    assert rotation_angle_deg(r.R_cam_from_world, s.R_cam_from_world) < 1.0
    assert r.d_pnp < 0.8


def test_auto_is_reproducible():
    s = _scene(3, n=16, outlier_fraction=0.25)
    a, b = _cal(s, seed=7), _cal(s, seed=7)
    assert a.focal_length_scale == b.focal_length_scale
    np.testing.assert_array_equal(a.inliers, b.inliers)
    np.testing.assert_array_equal(a.R_cam_from_world, b.R_cam_from_world)


# ----------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("cam", [0, 1])
@pytest.mark.parametrize("seed", range(4))
def test_auto_recovers_focal_and_pose(cam, seed):
    s = _scene(seed, cam, n=32)
    r = _cal(s)
    crlb = focal_crlb_pct(s)
    assert _f_err_pct(r, s) < 3.0 * crlb  # 3σ of the best any estimator can do here
    # 0.5 px of noise is 0.016° at the colour camera's 1843 px focal length, 0.035° at the
    # thermal camera's 811 px: the rotation bound scales with it.
    assert rotation_angle_deg(r.R_cam_from_world, s.R_cam_from_world) < (0.1, 0.2)[cam]
    dist = np.linalg.norm(s.center)
    C = camera_center(r.R_cam_from_world, r.t_cam_from_world)
    assert np.linalg.norm(C - s.center) < 3.0 * crlb / 100 * dist + 0.01  # f and depth trade
    assert r.inliers.all()


@pytest.mark.parametrize("seed", range(5))
def test_auto_within_0_3_percent_where_the_geometry_allows_it(seed):
    # 0.3 % at 0.5 px needs σ_f ≈ 0.1 %: with 32 keypoints on a disconnector 10–30 m away the
    # Cramér–Rao bound alone is 0.2–0.5 % (see bench/RESULTS.md), so this uses 400 keypoints.
    s = synthetic_scene(seed=seed, n=400, width=1280, height=1024, focal_scale=1.0, fill=0.9)
    assert focal_crlb_pct(s) < 0.12
    assert _f_err_pct(_cal(s), s) < 0.3


def test_auto_is_as_efficient_as_the_geometry_allows_and_beats_ternary():
    errs_auto, errs_tern, crlbs = [], [], []
    for seed in range(24):
        s = _scene(seed, seed % 2, n=32)
        auto, tern = _cal(s), _cal(s, method="ternary")
        errs_auto.append(_f_err_pct(auto, s))
        errs_tern.append(_f_err_pct(tern, s))
        crlbs.append(focal_crlb_pct(s))
        # The paper's metric: the pose polish keeps auto's d_pnp at ternary's level; the
        # tolerance is 2 % of the 0.5 px noise (least squares picks f, not d_pnp; see focal.py).
        assert auto.d_pnp <= tern.d_pnp + 0.01
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    assert rms(errs_auto) <= 1.2 * rms(crlbs)
    assert rms(errs_auto) <= rms(errs_tern)
    assert np.mean(errs_auto) <= np.mean(errs_tern)


def test_auto_matches_ternary_minimum_closely():
    s = _scene(5, n=32)
    auto, tern = _cal(s), _cal(s, method="ternary")
    assert abs(auto.focal_length_scale - tern.focal_length_scale) < 0.02 * s.focal_scale
    assert auto.d_pnp <= tern.d_pnp + 0.01


@pytest.mark.parametrize("n", [12, 16, 32])
@pytest.mark.parametrize("seed", range(3))
def test_auto_rejects_exactly_the_gross_outliers(n, seed):
    # Outliers are moved by 5–40 % of the larger image side; good keypoints carry 0.5 px noise.
    # Every corrupted keypoint must be rejected and no good one, and f found within 2 %; the
    # view is chosen so that the good keypoints alone pin f down (CRLB < 0.7 %).
    s = _scene(seed, seed % 2, n=n, outlier_fraction=0.25, fill=0.9)
    assert s.outliers.sum() == n // 4
    assert focal_crlb_pct(s, ~s.outliers) < 0.7
    r = _cal(s, seed=seed)
    np.testing.assert_array_equal(~r.inliers, s.outliers)
    assert _f_err_pct(r, s) < 2.0
    assert rotation_angle_deg(r.R_cam_from_world, s.R_cam_from_world) < 0.5
    # As good as a fit that was told which keypoints are bad (within the Huber loss' price).
    oracle = calibrate(s.points_world[~s.outliers], s.points_image[~s.outliers], s.width,
                       s.height)
    assert abs(r.focal_length_scale - oracle.focal_length_scale) < 0.01 * s.focal_scale


def test_ternary_is_fooled_by_outliers_but_auto_is_not():
    s = _scene(1, n=32, outlier_fraction=0.25)
    assert _f_err_pct(_cal(s, method="ternary"), s) > 2.0
    assert _f_err_pct(_cal(s), s) < 2.0


def test_planar_oblique_set_with_unknown_focal():
    exact = synthetic_scene(seed=1, n=20, planar="oblique", noise_px=0.0)
    assert _f_err_pct(_cal(exact), exact) < 1e-6
    for seed in range(3):
        s = synthetic_scene(seed=seed, n=20, planar="oblique")
        assert _f_err_pct(_cal(s), s) < 3.0 * focal_crlb_pct(s)


@pytest.mark.parametrize("n", [4, 5])
def test_minimal_noncoplanar_sets_with_unknown_focal(n):
    s = _scene(2, n=n, noise_px=0.0)
    r = _cal(s)
    assert _f_err_pct(r, s) < 1e-4
    assert r.d_pnp < 1e-6


def test_five_thousand_keypoints():
    s = _scene(0, n=5000)
    auto = _cal(s)
    assert _f_err_pct(auto, s) < 3.0 * focal_crlb_pct(s)
    assert auto.inliers.all()
    tern = _cal(s, method="ternary")
    assert _f_err_pct(tern, s) < 0.5


def test_optimum_outside_the_range_is_refused_not_clipped():
    s = synthetic_scene(seed=0, n=32, focal_scale=4.5)
    with pytest.raises(GeometryError) as exc:
        _cal(s)
    assert exc.value.field == "f_max" and "4.5" in str(exc.value)
    low = synthetic_scene(seed=0, n=32, focal_scale=0.7)
    with pytest.raises(GeometryError) as exc:
        _cal(low, f_min=0.8)
    assert exc.value.field == "f_min"
    assert _f_err_pct(_cal(s, f_max=5.0), s) < 1.0


# ----------------------------------------------------------------------------- Algorithm 1


def test_ternary_follows_algorithm_1():
    s = _scene(0, n=32)
    r = _cal(s, method="ternary")
    f_min, f_max, eps = 0.4, 4.0, 1e-5
    trace = r.search_trace
    # First evaluations at the thirds of [f_min, f_max] (lines 4–5).
    assert trace[0][0] == pytest.approx(f_min + (f_max - f_min) / 3)
    assert trace[1][0] == pytest.approx(f_min + 2 * (f_max - f_min) / 3)
    # Replay the bracket from the recorded errors (lines 8–12).
    f1, f4 = f_min, f_max
    for i in range(r.iterations):
        (f2, e2), (f3, e3) = trace[2 * i], trace[2 * i + 1]
        assert f2 == pytest.approx(f1 + (f4 - f1) / 3, abs=1e-12)
        assert f3 == pytest.approx(f1 + 2 * (f4 - f1) / 3, abs=1e-12)
        if e2 < e3:
            f4 = f3
        else:
            f1 = f2
    assert len(trace) == 2 * r.iterations
    assert f4 - f1 <= eps < (f4 - f1) * 1.5  # stopped as soon as the bracket fell below ε
    assert r.iterations == 32 <= 50  # ⌈log(3.6/1e-5) / log 1.5⌉
    # Lines 14–18: the better of the last pair.
    (f2, e2), (f3, e3) = trace[-2], trace[-1]
    assert r.focal_length_scale == pytest.approx(f2 if e2 < e3 else f3)
    assert r.d_pnp == pytest.approx(min(e2, e3))
    assert _f_err_pct(r, s) < 3.0 * focal_crlb_pct(s)


def test_ternary_stops_at_max_iterations():
    s = _scene(0, n=32)
    r = _cal(s, method="ternary", max_iterations=10)
    assert r.iterations == 10 and len(r.search_trace) == 20


def test_d_pnp_curve_is_algorithm_1_objective():
    s = _scene(0, n=32)
    fs = np.array([1.0, 1.8, 3.0])
    curve = d_pnp_curve(s.points_world, s.points_image, s.width, s.height, fs)
    assert curve.shape == (3,)
    assert curve[1] < curve[0] and curve[1] < curve[2]  # minimum near the true f = 1.8
    tern = _cal(s, method="ternary", max_iterations=1)
    f2, e2 = tern.search_trace[0]
    assert d_pnp_curve(s.points_world, s.points_image, s.width, s.height,
                       np.array([f2]))[0] == pytest.approx(e2)


def test_d_pnp_curve_refuses_bad_focal_scales():
    s = _scene(0, n=8)
    with pytest.raises(GeometryError):
        d_pnp_curve(s.points_world, s.points_image, s.width, s.height, np.array([1.0, -1.0]))


# ----------------------------------------------------------------------------- bad input


def test_three_points_refused():
    s = _scene(0, n=8)
    with pytest.raises(GeometryError, match="at least 4") as exc:
        _cal(synthetic_scene(seed=0, n=3))
    assert exc.value.field == "keypoints"
    with pytest.raises(GeometryError):  # known intrinsics do not lower the minimum
        calibrate(s.points_world[:3], s.points_image[:3], 1280, 1024, K=s.K)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_and_inf_refused(bad):
    s = _scene(0, n=8)
    uv = s.points_image.copy()
    uv[2, 1] = bad
    with pytest.raises(GeometryError, match="NaN or infinite") as exc:
        calibrate(s.points_world, uv, 1280, 1024)
    assert exc.value.field == "keypoints"
    X = s.points_world.copy()
    X[0, 0] = bad
    with pytest.raises(GeometryError):
        calibrate(X, s.points_image, 1280, 1024, method="ternary")


def test_collinear_world_points_refused():
    t = np.linspace(0.0, 1.0, 6)[:, None]
    X = np.array([0.0, 0.0, 0.0]) + t * np.array([1.0, 2.0, 0.5])
    uv = np.column_stack([100 + 50 * t[:, 0], 200 + 10 * t[:, 0] ** 2 * 100])
    with pytest.raises(GeometryError, match="world keypoints are collinear") as exc:
        calibrate(X, uv, 1280, 1024)
    assert exc.value.field == "keypoints"


def test_collinear_image_points_refused():
    s = _scene(0, n=8)
    uv = np.column_stack([np.linspace(100, 900, 8), np.full(8, 300.0)])
    with pytest.raises(GeometryError, match="image keypoints are collinear"):
        calibrate(s.points_world, uv, 1280, 1024)


def test_fronto_parallel_plane_refused_when_focal_unknown():
    for seed in range(3):
        s = synthetic_scene(seed=seed, n=16, planar="fronto")
        with pytest.raises(GeometryError, match="fronto-parallel") as exc:
            _cal(s)
        assert exc.value.field == "keypoints"
        validate_correspondences(s.points_world, s.points_image, s.width, s.height,
                                 focal_unknown=False)


@pytest.mark.parametrize("f_min, f_max", [(2.0, 2.0), (3.0, 1.0), (0.0, 4.0), (-1.0, 4.0),
                                          (float("nan"), 4.0)])
def test_bad_focal_range_refused(f_min, f_max):
    s = _scene(0, n=8)
    with pytest.raises(GeometryError) as exc:
        _cal(s, f_min=f_min, f_max=f_max)
    assert exc.value.field == "f_min"


@pytest.mark.parametrize("kw, field", [({"method": "brent"}, "method"),
                                       ({"max_iterations": 0}, "max_iterations"),
                                       ({"epsilon": 0.0}, "epsilon"),
                                       ({"K": np.eye(2)}, "K"),
                                       ({"K": -np.eye(3)}, "K")])
def test_bad_options_refused(kw, field):
    s = _scene(0, n=8)
    with pytest.raises(GeometryError) as exc:
        _cal(s, **kw)
    assert exc.value.field == field


def test_bad_shapes_and_sizes_refused():
    s = _scene(0, n=8)
    with pytest.raises(GeometryError):
        calibrate(s.points_world[:, :2], s.points_image, 1280, 1024)
    with pytest.raises(GeometryError):
        calibrate(s.points_world, s.points_image[:6], 1280, 1024)
    with pytest.raises(GeometryError):
        calibrate(s.points_world, s.points_image.T, 1280, 1024)
    with pytest.raises(GeometryError) as exc:
        calibrate(s.points_world, s.points_image, 0, 1024)
    assert exc.value.field == "image"
    with pytest.raises(GeometryError):
        calibrate([["a", "b", "c"]] * 4, s.points_image[:4], 1280, 1024)
