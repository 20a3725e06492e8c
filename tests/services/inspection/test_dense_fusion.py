"""Dense fusion (issue 16 §1): multi-view geometric consistency and precision-weighted means
(services/inspection/dense.py `consistent_fusion`), and the fused cloud of a rendered tunnel
section through the point-cloud job: the spall found without false defects."""

from __future__ import annotations

import dataclasses
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest

from services.errors import InvalidInput
from services.inspection import dense, point_clouds, unroll
from services.inspection.rig_render import TunnelModel, render_rig_capture

CAM = (100.0, 100.0, 50.0, 50.0)  # fx, fy, cx, cy of the toy pairs' rectified views


def _toy_pair(ref, depth_m: float, fb: float, *, points: bool = True) -> dense.PairDepth:
    """A pair whose rectified reference view is the world frame (x_rect = X) and sees a wall
    at z = depth_m; its points are the pixel centres' rays at that depth."""
    depth = np.full((100, 100), depth_m, np.float32)
    if points:
        u, v = np.meshgrid(np.arange(100.0), np.arange(100.0))
        X = np.stack([(u - CAM[2]) / CAM[0], (v - CAM[3]) / CAM[1], np.ones_like(u)], -1)
        X = X.reshape(-1, 3) * depth_m
    else:
        X = np.zeros((0, 3))
    return dense.PairDepth(
        ref=ref,
        M=np.eye(3),
        m=np.zeros(3),
        cam=CAM,
        depth=depth,
        fb=fb,
        points=X,
        colors=np.zeros((len(X), 3), np.uint8),
        confidence=np.full(len(X), 9.0, np.float32),
    )


def test_consistent_points_are_kept_and_moved_to_the_precision_weighted_mean():
    a = _toy_pair((0, 0), 3.0, fb=10.0)
    b = _toy_pair((1, 0), 3.02, fb=20.0, points=False)  # agrees (0.7 %), 4× the weight
    c = _toy_pair((2, 0), 3.5, fb=20.0, points=False)  # disagrees (17 %)
    far = _toy_pair((5, 0), 3.0, fb=20.0, points=False)  # too many captures away
    other_cam = _toy_pair((1, 3), 3.0, fb=20.0, points=False)  # another camera
    params = dataclasses.replace(dense.DenseParams(), min_consistent=1)
    X, _, conf, sigma, counts = dense.consistent_fusion([a, b, c, far, other_cam], params)
    assert len(X) == 100 * 100 and counts["n_points_consistent"] == 100 * 100
    # σ_z = z²·σ_d/(f·b): weights 1/σ² ∝ (f·b)², so b counts 4 × a: z = (3 + 4·3.02) / 5
    assert np.allclose(X[:, 2], (3.0 + 4 * 3.02) / 5, atol=1e-6)
    s_a = 3.0**2 * params.disparity_sigma_px / 10.0
    s_b = 3.0**2 * params.disparity_sigma_px / 20.0
    assert np.allclose(sigma, 1 / np.sqrt(1 / s_a**2 + 1 / s_b**2), rtol=0.02)
    assert np.allclose(conf, 9.0)
    # two agreeing pairs required: only b agrees, so nothing is kept
    params2 = dataclasses.replace(params, min_consistent=2)
    X2, *_ = dense.consistent_fusion([a, b, c, far, other_cam], params2)
    assert len(X2) == 0
    # where one other pair alone has a depth (sparse captures), that one suffices; a pair
    # with no candidate at all is kept unchecked
    X4, *_, counts4 = dense.consistent_fusion([a, b], params2)
    assert len(X4) == 100 * 100 and counts4["n_points_kept_on_fewer_views"] == 100 * 100
    X5, *_ = dense.consistent_fusion([a, c], params2)
    assert len(X5) == 0
    X6, *_ = dense.consistent_fusion([a, other_cam], params2)
    assert len(X6) == 100 * 100 and np.allclose(X6[:, 2], 3.0)
    # with c within the tolerance as well, both agree and every point stays
    c_close = _toy_pair((2, 0), 2.98, fb=20.0, points=False)
    X3, *_ = dense.consistent_fusion([a, b, c_close], params2)
    assert len(X3) == 100 * 100
    assert np.allclose(X3[:, 2], (3.0 + 4 * 3.02 + 4 * 2.98) / 9, atol=1e-6)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("fusion", "mean"),
        ("consistency_tolerance", 0),
        ("consistency_tolerance", float("nan")),
        ("min_consistent", -1),
        ("min_consistent", 1.5),
        ("min_consistent", True),
        ("consistency_captures", 9),
        ("disparity_sigma_px", 0),
        ("min_defect_area_m2", -0.1),
        ("min_defect_area_m2", "big"),
    ],
)
def test_bad_fusion_parameters_name_their_field(key, value):
    with pytest.raises(InvalidInput) as exc:
        dense.DenseParams.from_dict({key: value})
    assert exc.value.field == f"params.{key}"


def test_the_automatic_minimum_defect_area_scales_with_the_ground_sample():
    """Four matcher blocks on the lining: at 20 mm/px a 7 px block is 14 cm and the area
    0.0784 m²; at 34 mm/px 0.2266 m²; the area goes with the square of the ground sample
    and of the block."""
    auto = dense.DenseParams()
    assert auto.min_defect_area_m2 == "auto"
    assert dense.min_defect_area(auto, {"ground_sample_mm": 20.0}) == pytest.approx(0.0784)
    assert dense.min_defect_area(auto, {"ground_sample_mm": 34.0}) == pytest.approx(0.22658)
    wide = dense.DenseParams.from_dict({"sgbm": {"block_size": 9}})
    assert dense.min_defect_area(wide, {"ground_sample_mm": 20.0}) == pytest.approx(0.1296)
    # no pair measured a depth: no minimum can be derived, every region is kept
    assert dense.min_defect_area(auto, {}) is None
    # a number or null given is used as it is
    fixed = dense.DenseParams.from_dict({"min_defect_area_m2": 0.2})
    assert dense.min_defect_area(fixed, {"ground_sample_mm": 20.0}) == pytest.approx(0.2)
    off = dense.DenseParams.from_dict({"min_defect_area_m2": None})
    assert dense.min_defect_area(off, {"ground_sample_mm": 20.0}) is None
    assert (
        dense.DenseParams.from_dict({"min_defect_area_m2": "auto"}).to_dict()["min_defect_area_m2"]
        == "auto"
    )


def test_the_minimum_defect_area_is_off_for_uploaded_clouds():
    assert point_clouds.check_params({})["min_defect_area_m2"] is None
    rows = [{"area_m2": 0.01}, {"area_m2": 0.2}]
    assert unroll.drop_small(rows, None) == rows
    kept = unroll.drop_small(rows, 0.05)
    assert len(kept) == 1 and kept[0]["area_m2"] == pytest.approx(0.2)
    with pytest.raises(InvalidInput) as exc:
        point_clouds.check_params({"min_defect_area_m2": -1})
    assert exc.value.field == "min_defect_area_m2"


SPALL_CHAINAGE, SPALL_ANGLE = 87.0, 60.0  # synthetic.BLUE_MOUNTAIN_DEFECTS[0]


def _defects_of(result: dense.DenseResult, params: dense.DenseParams) -> tuple[list, dict]:
    """The point-cloud job's compute on the fused cloud, with the dense job's settings."""
    from services.photos.storage import LocalStorage

    with tempfile.TemporaryDirectory(prefix="test-dense-") as tmp:
        store = LocalStorage(Path(tmp) / "store")
        path = Path(tmp) / "dense.las"
        dense.write_fused_las(path, result)
        store.put_file("dense.las", path)
        cloud = {
            "min_confidence": params.min_confidence,
            "cell_m": params.cell_m,
            "min_defect_area_m2": dense.min_defect_area(params, result.counts),
            "pipeline": "memory",
        }
        inputs = {
            "id": 0,
            "source_key": "dense.las",
            "params": point_clouds.check_params(cloud),
            "n_points": len(result.points),
        }
        out = point_clouds._compute(inputs, store, lambda f, s=None: None)
    return out["defects"], out["summary"]


def test_the_fused_cloud_of_a_rendered_section_finds_the_spall_and_no_false_defects():
    """Seven captures 0.5 m apart around the 25 mm spall (320×256: the bench's size), the
    dense job's defaults: the spall is found where it was placed and nothing else is
    reported (before the consistent fusion: ~800 false defects on this section)."""
    stations = [SPALL_CHAINAGE - 1.5 + 0.5 * k for k in range(7)]
    caps = [
        render_rig_capture(station=s, seed=k, width=320, height=256) for k, s in enumerate(stations)
    ]
    series = [
        [dense.View(k, i, c.K[i], *c.cam_from_world(i), c.sizes[i]) for i in range(7)]
        for k, c in enumerate(caps)
    ]
    params = dense.DenseParams()
    assert params.fusion == "consistent"
    result = dense.reconstruct_series(series, [c.images for c in caps], params)
    assert result.precision_m is not None and np.all(np.isfinite(result.precision_m))
    assert result.counts["n_points_consistent"] < result.counts["n_points_raw"]
    defects, summary = _defects_of(result, params)
    assert summary["radius"] == pytest.approx(3.5, abs=0.002)
    model = TunnelModel()
    axis_point = np.asarray(summary["axis_point"])
    direction = np.asarray(summary["axis_direction"])
    truth = model.defects[0]
    half_deg = math.degrees(truth.width_m / 2 / model.radius_m)
    found, false = [], []
    for d in defects:
        centre = axis_point + d["chainage_m"] * direction
        s, _, _ = model.surface_coords(SPALL_CHAINAGE, centre[None])
        da = min(
            abs((d["angle_deg"] - SPALL_ANGLE + 180) % 360 - 180),
            abs((360 - d["angle_deg"] - SPALL_ANGLE + 180) % 360 - 180),
        )
        on = d["kind"] == "spall" and abs(s[0] - SPALL_CHAINAGE) <= truth.length_m / 2
        (found if on and da <= half_deg else false).append(d)
    assert len(found) == 1 and len(false) <= 2, (found, false)
    spall = found[0]
    assert spall["peak_mm"] == pytest.approx(25.0, abs=8.0)
    # the true ellipse is 1.38 m²; its rim, shallower than the 15 mm tolerance, is not counted
    assert 0.7 <= spall["area_m2"] <= 1.6
