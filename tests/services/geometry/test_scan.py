"""The d_pnp(f) curve (paper 001 Fig. 14): smoke, bad input, shape, accuracy."""

import numpy as np
import pytest

from services.geometry.errors import GeometryError
from services.geometry.focal import calibrate
from services.geometry.scan import MAX_POINTS, focal_scan
from tests.services.geometry.scenes import synthetic_scene


def _scan(scene, **kw):
    return focal_scan(scene.points_world, scene.points_image, scene.width, scene.height, **kw)


# ----------------------------------------------------------------------------- smoke, shape


def test_grid_is_even_and_includes_both_ends():
    s = synthetic_scene(seed=1, n=12)
    scan = _scan(s, f_min=0.5, f_max=3.5, n=31)
    assert scan.focal_scales.shape == scan.d_pnp.shape == (31,)
    assert scan.focal_scales[0] == 0.5 and scan.focal_scales[-1] == 3.5
    np.testing.assert_allclose(np.diff(scan.focal_scales), 0.1, atol=1e-12)
    assert (scan.f_min, scan.f_max) == (0.5, 3.5)
    assert np.all(np.isfinite(scan.d_pnp)) and np.all(scan.d_pnp >= 0)


def test_defaults_are_the_calibration_range():
    s = synthetic_scene(seed=2, n=10)
    scan = _scan(s)
    assert (scan.f_min, scan.f_max, scan.focal_scales.shape[0]) == (0.4, 4.0, 60)


# ----------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize(("focal_scale", "seed"), [(1.8, 3), (1.3, 4)])
def test_minimum_lies_at_the_true_focal_scale(focal_scale, seed):
    s = synthetic_scene(seed=seed, n=32, focal_scale=focal_scale)
    scan = _scan(s, f_min=0.4, f_max=4.0, n=181)  # 0.02 steps
    f_best = scan.focal_scales[scan.best_index]
    assert abs(f_best - focal_scale) <= 0.05 * focal_scale
    # One clear valley: d_pnp far from the truth is many times its minimum (Fig. 14's shape).
    assert scan.d_pnp[0] > 5 * scan.d_pnp[scan.best_index]
    assert scan.d_pnp[-1] > 2 * scan.d_pnp[scan.best_index]


def test_curve_is_the_objective_of_algorithm_1():
    """Every point the ternary search evaluated lies on the curve at its f."""
    s = synthetic_scene(seed=5, n=20)
    tern = calibrate(
        s.points_world, s.points_image, s.width, s.height, method="ternary", max_iterations=4
    )
    for f, d in tern.search_trace:
        scan = _scan(s, f_min=f, f_max=f + 1.0, n=2)
        assert scan.d_pnp[0] == pytest.approx(d, rel=1e-9)


def test_noise_free_minimum_is_zero_at_the_truth():
    s = synthetic_scene(seed=6, n=16, noise_px=0.0, focal_scale=2.0)
    scan = _scan(s, f_min=1.0, f_max=3.0, n=21)  # 2.0 is on the grid
    assert scan.focal_scales[scan.best_index] == pytest.approx(2.0)
    assert scan.d_pnp[scan.best_index] < 1e-3


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"f_min": 0.0}, "f_min"),
        ({"f_min": -1.0}, "f_min"),
        ({"f_min": float("nan")}, "f_min"),
        ({"f_max": float("inf")}, "f_max"),
        ({"f_max": 1000.0}, "f_max"),
        ({"f_min": 2.0, "f_max": 2.0}, "f_min"),
        ({"f_min": 3.0, "f_max": 1.0}, "f_min"),
        ({"n": 1}, "n"),
        ({"n": MAX_POINTS + 1}, "n"),
        ({"n": 2.5}, "n"),
        ({"n": True}, "n"),
    ],
)
def test_bad_range_or_count_names_the_field(kw, field):
    s = synthetic_scene(seed=7, n=8)
    with pytest.raises(GeometryError) as info:
        _scan(s, **kw)
    assert info.value.field == field


def test_too_few_or_degenerate_keypoints_are_refused():
    s = synthetic_scene(seed=8, n=8)
    with pytest.raises(GeometryError) as info:
        focal_scan(s.points_world[:3], s.points_image[:3], s.width, s.height)
    assert info.value.field == "keypoints" and "at least 4" in str(info.value)
    line = np.column_stack([np.arange(6.0), np.zeros(6), np.zeros(6)])
    with pytest.raises(GeometryError) as info:
        focal_scan(line, s.points_image[:6], s.width, s.height)
    assert info.value.field == "keypoints" and "collinear" in str(info.value)
