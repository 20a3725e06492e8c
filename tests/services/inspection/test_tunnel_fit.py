"""Cylinder fit, chainage/angle conventions, deviation and defects on synthetic tunnels with
known truth (paper 000 §Primitive Fitting)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.errors import InvalidInput
from services.inspection import cylinder, tunnel, unroll
from services.inspection.synthetic import Defect, make_tunnel


def _local(t):
    offset = np.floor(t.points.min(axis=0))
    return (t.points - offset).astype(np.float32), offset


def _angle_deg(a, b):
    return math.degrees(math.acos(min(1.0, abs(float(np.dot(a, b))))))


def _axis_offset_mm(point, direction, truth_point, truth_dir):
    q = np.asarray(point) - np.asarray(truth_point)
    d = np.asarray(truth_dir)
    return float(np.linalg.norm(q - (q @ d) * d) * 1000)


@pytest.fixture(scope="module")
def straight():
    return make_tunnel(120_000, length_m=120.0, seed=11, defects=())


def test_straight_tunnel_with_outliers_recovers_axis_and_radius(straight):
    X, offset = _local(straight)
    fit = tunnel.fit_tunnel(X, np.random.default_rng(0))
    assert fit.mode == "straight"
    truth_d = np.array(straight.truth["axis_direction"])
    assert _angle_deg(fit.axis_direction, truth_d) < 0.001
    assert fit.axis_direction @ truth_d > 0  # the canonical sign: largest component positive
    assert (
        _axis_offset_mm(
            fit.axis_point + offset, fit.axis_direction, straight.truth["axis_point"], truth_d
        )
        < 1.0
    )
    assert abs(fit.radius - 3.5) * 1000 < 0.2
    summary = tunnel.fit_summary(fit, offset, tunnel.coordinates(X, fit))
    assert 0.78 < summary["inlier_ratio"] < 0.82  # 20 % outliers
    assert 4.5 < summary["rms_mm"] < 5.5
    assert summary["axis_point"] == pytest.approx(straight.truth["axis_point"], abs=0.05)
    assert summary["length_m"] == pytest.approx(120.0, abs=0.05)


def test_survey_scale_coordinates_keep_millimetres(straight):
    # fitting in float64 world coordinates directly vs offset-subtracted float32 agree
    X, offset = _local(straight)
    assert np.abs(X.astype(np.float64) + offset - straight.points).max() < 1e-4
    bad = straight.points.astype(np.float32)  # what a naive reader would do
    assert np.abs(bad.astype(np.float64) - straight.points).max() > 0.05


def test_curved_tunnel_piecewise_residual_close_to_noise():
    t = make_tunnel(150_000, length_m=150.0, curve_radius_m=600.0, seed=12, defects=())
    X, _ = _local(t)
    fit = tunnel.fit_tunnel(X, np.random.default_rng(0), segment_length_m=10.0)
    assert fit.mode == "piecewise"
    coords = tunnel.coordinates(X, fit)
    summary = tunnel.fit_summary(fit, np.zeros(3), coords)
    assert summary["rms_mm"] <= 1.5 * 5.0
    assert len(summary["segments"]) == 15
    assert max(s["gap_mm"] for s in summary["segments"]) < 20
    inl = ~t.is_outlier
    # chainage follows the arc length of the curved centreline
    err = coords.chainage[inl] - t.chainage[inl]
    assert abs(np.median(err)) < 0.05 and np.percentile(np.abs(err), 99) < 0.3
    # the same cloud forced straight fits far worse: the chained axis is what helps
    straight = tunnel.fit_tunnel(X, np.random.default_rng(0), axis="straight")
    s2 = tunnel.fit_summary(straight, np.zeros(3), tunnel.coordinates(X, straight))
    assert s2["rms_mm"] > 3 * summary["rms_mm"]


def _perfect_cylinder(direction, radius=2.0, n=20_000, seed=0):
    rng = np.random.default_rng(seed)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    u, v = cylinder.basis(d)
    s = rng.uniform(0, 40, n)
    th = rng.uniform(0, 2 * np.pi, n)
    return (s[:, None] * d + radius * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * v)), d


def test_hand_placed_points_crown_clockwise_and_signs():
    X, d = _perfect_cylinder([0.0, 1.0, 0.0])
    fit = tunnel.fit_tunnel(X, np.random.default_rng(1))
    assert fit.axis_direction == pytest.approx([0, 1, 0], abs=1e-6)
    y0 = fit.axis_point[1]
    # looking along +y with +z up, +x is on the right: clockwise from the crown
    pts = np.array(
        [
            [0.0, 10.0, 2.1],  # crown, 100 mm outside: a spall
            [2.0, 10.0, 0.0],  # right: 90°
            [0.0, 10.0, -1.95],  # invert, 50 mm inside: a bulge
            [-2.0, 20.0, 0.0],  # left: 270°
            [math.sqrt(2), 30.0, math.sqrt(2)],  # 45°
        ]
    )
    c = tunnel.coordinates(pts, fit)
    assert c.angle_deg == pytest.approx([0, 90, 180, 270, 45], abs=1e-3)
    assert c.deviation_mm[:3] == pytest.approx([100, 0, -50], abs=0.05)
    assert c.chainage == pytest.approx([10 - y0, 10 - y0, 10 - y0, 20 - y0, 30 - y0], abs=1e-6)
    assert abs(y0) < 0.05  # chainage 0 at the low end of the cloud


def test_axis_sign_is_canonical_and_chainage_starts_at_low_end():
    X, d = _perfect_cylinder([-1.0, 0.2, 0.0], seed=3)  # points built running towards −x
    fit = tunnel.fit_tunnel(X, np.random.default_rng(1))
    assert fit.axis_direction[0] > 0
    c = tunnel.coordinates(X, fit)
    assert c.chainage.min() == pytest.approx(0.0, abs=1e-3)
    assert c.chainage.max() == pytest.approx(40.0, abs=0.05)


def test_defects_found_with_sign_location_and_size():
    spall = Defect(chainage_m=30.0, angle_deg=60.0, length_m=1.5, width_m=1.0, depth_mm=25.0)
    bulge = Defect(chainage_m=70.0, angle_deg=250.0, length_m=2.0, width_m=1.4, depth_mm=-35.0)
    t = make_tunnel(150_000, length_m=100.0, seed=13, defects=(spall, bulge), azimuth_deg=0.0)
    X, offset = _local(t)
    fit = tunnel.fit_tunnel(X, np.random.default_rng(0))
    c = tunnel.coordinates(X, fit)
    grid, flat, keep = unroll.build_grid(
        c.chainage, c.angle_deg, c.deviation_mm, radius_m=fit.radius, length_m=fit.length
    )
    found = unroll.find_defects(
        grid, flat, keep, c.chainage, c.angle_deg, c.deviation_mm, tolerance_mm=15.0
    )
    assert [d["kind"] for d in found] == ["spall", "bulge"]
    s, b = found
    assert abs(s["chainage_m"] - 30.0) < 0.25 and abs(s["angle_deg"] - 60.0) < 3.0
    assert s["peak_mm"] > 15 and b["peak_mm"] < -15
    assert abs(b["chainage_m"] - 70.0) < 0.25 and abs(b["angle_deg"] - 250.0) < 3.0
    assert 0.8 < s["area_m2"] < 2.5 and 1.0 < s["length_m"] < 1.8
    # a tighter tolerance than the noise floods the map; a looser one than the spall hides it
    none = unroll.find_defects(
        grid, flat, keep, c.chainage, c.angle_deg, c.deviation_mm, tolerance_mm=40.0
    )
    assert none == []


def test_defect_across_the_crown_is_one_region():
    spall = Defect(chainage_m=20.0, angle_deg=0.0, length_m=1.5, width_m=1.2, depth_mm=30.0)
    t = make_tunnel(80_000, length_m=40.0, seed=14, defects=(spall,), outlier_ratio=0.0)
    X, _ = _local(t)
    fit = tunnel.fit_tunnel(X, np.random.default_rng(0))
    c = tunnel.coordinates(X, fit)
    grid, flat, keep = unroll.build_grid(
        c.chainage, c.angle_deg, c.deviation_mm, radius_m=fit.radius, length_m=fit.length
    )
    found = unroll.find_defects(
        grid, flat, keep, c.chainage, c.angle_deg, c.deviation_mm, tolerance_mm=15.0
    )
    assert len(found) == 1
    ang = found[0]["angle_deg"]
    assert min(ang, 360 - ang) < 3.0


def test_unrolled_png_has_colour_bar_and_rgb_layer():
    t = make_tunnel(20_000, length_m=30.0, seed=15)
    X, _ = _local(t)
    fit = tunnel.fit_tunnel(X, np.random.default_rng(0))
    c = tunnel.coordinates(X, fit)
    grid, _, _ = unroll.build_grid(
        c.chainage,
        c.angle_deg,
        c.deviation_mm,
        radius_m=fit.radius,
        length_m=fit.length,
        colors=t.colors,
    )
    import io

    from PIL import Image

    dev = Image.open(io.BytesIO(unroll.render_png(grid, "deviation", tolerance_mm=15)))
    rgb = Image.open(io.BytesIO(unroll.render_png(grid, "rgb", tolerance_mm=15)))
    assert dev.format == "PNG" and dev.width > rgb.width  # the bar sits on the right
    grid.rgb = None
    with pytest.raises(ValueError):
        unroll.render_png(grid, "rgb", tolerance_mm=15)


def test_bad_inputs():
    with pytest.raises(InvalidInput) as exc:
        tunnel.fit_tunnel(np.zeros((5, 3)), np.random.default_rng(0))
    assert exc.value.field == "file"
    X, _ = _perfect_cylinder([1.0, 0, 0])
    with pytest.raises(InvalidInput) as exc:
        tunnel.fit_tunnel(X, np.random.default_rng(0), axis="wiggly")
    assert exc.value.field == "axis"


def test_mad_sigma_of_no_residuals_is_nan_without_a_warning():
    # a start across the tunnel can leave no point near it; numpy's empty-slice warning
    # (an error under the suite's filter) failed the demo's dense fit
    assert math.isnan(cylinder.mad_sigma(np.empty(0)))
    assert cylinder.mad_sigma(np.array([-1.0, 0.0, 1.0])) == pytest.approx(1.4826)
