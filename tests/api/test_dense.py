"""Dense reconstruction over the API (issue 16 §1): a job over rendered captures, its pairs
with PNGs, and the fused cloud processed by the ordinary fit/deviation job."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from tests.support.rig_captures import registered_captures

PROBLEM = "application/problem+json"
FULL = os.environ.get("RUN_SLOW") == "1"


@pytest.mark.slow
def test_dense_job_builds_the_site_cloud(api, backend):
    """Short form: 4 captures on SQLite; RUN_SLOW=1: 7 captures on both backends."""
    if backend == "postgresql" and not FULL:
        pytest.skip("the long form (RUN_SLOW=1) runs the job on PostgreSQL too")
    # a section longer than the tunnel is wide, so the fit's PCA finds the axis
    n, step = (7, 1.0) if FULL else (5, 1.5)
    stations = tuple(84.0 + step * k for k in range(n))
    rig, captures, renders = registered_captures(api, stations=stations, width=96, height=72)
    r = api.post(
        f"/rigs/{rig['id']}/dense",
        json={
            "params": {
                "pairs": "sequential",
                "sequential_steps": [1],
                "voxel_m": 0.05,
                "fusion": "precision",
            }
        },
    )
    assert r.status_code == 202, r.get_json()
    dense_id = r.get_json()["id"]
    out = api.get(f"/dense-reconstructions/{dense_id}", role="viewer").get_json()
    assert out["status"] == "done", out
    assert out["job"]["status"] == "done" and out["job"]["progress"] > 0.99
    assert out["capture_ids"] == [c["id"] for c in captures]
    assert len(out["pairs"]) == 7 * (n - 1)  # each camera with the previous capture
    # at 96×72 px a pair can come out empty (its window is a sliver); nearly all do not
    full = [p.get("n_points", 0) > 100 for p in out["pairs"]]
    assert sum(full) >= 0.9 * len(full)
    assert out["counts"]["n_points"] > 5000
    assert out["counts"]["n_points"] <= out["counts"]["n_points_raw"]
    # the pair PNGs: depth in mm near the lining's distance, confidence in 0…250
    pair = out["pairs"][0]
    png = api.get(pair["depth_url"].removeprefix("/api/v1"), role="viewer")
    assert png.status_code == 200 and png.mimetype == "image/png"
    depth = cv2.imdecode(np.frombuffer(png.data, np.uint8), cv2.IMREAD_UNCHANGED)
    png.close()
    assert depth.dtype == np.uint16
    valid = depth[depth > 0]
    assert 1500 < np.median(valid) < 4500
    conf = api.get(pair["confidence_url"].removeprefix("/api/v1"), role="viewer")
    c = cv2.imdecode(np.frombuffer(conf.data, np.uint8), cv2.IMREAD_UNCHANGED)
    conf.close()
    assert c.shape == depth.shape and c.max() <= 250 and c[depth > 0].mean() > 50
    # the cloud went through the ordinary point-cloud job: a fit near the true radius
    pc = api.get(f"/point-clouds/{out['point_cloud_id']}", role="viewer").get_json()
    assert pc["status"] == "done", pc
    assert pc["has_confidence"] and pc["has_color"]
    # with the dense job's settings: its confidence threshold and grid cell
    assert out["params"]["fusion"] == "precision" and out["params"]["cell_m"] == pytest.approx(0.05)
    assert pc["params"]["min_confidence"] == pytest.approx(2.0)
    assert pc["params"]["cell_m"] == pytest.approx(0.05)
    # and its minimum defect area (an uploaded cloud's is null: every region): "auto", four
    # matcher blocks at the pairs' ground sample (96 px over 90°: f 48 px, ~3 m: ~65 mm/px)
    assert out["params"]["min_defect_area_m2"] == "auto"
    g = out["counts"]["ground_sample_mm"]
    assert 45 < g < 90
    assert all(p["ground_sample_mm"] > 0 for p in out["pairs"] if p.get("n_points"))
    area = out["counts"]["min_defect_area_m2"]
    assert area == pytest.approx(4 * (7 * g / 1000) ** 2, rel=1e-3)
    assert pc["params"]["min_defect_area_m2"] == pytest.approx(area)
    assert abs(pc["fit"]["radius"] - 3.5) < 0.05


def test_dense_bad_inputs(api):
    rig, (capture,), _ = registered_captures(api, stations=(86.0,), width=64, height=48)
    rid = rig["id"]
    cases = [
        ({"params": {"pairs": "sequential"}}, "params.pairs"),  # one capture only
        ({"params": {"pairs": "all"}}, "params.pairs"),
        ({"params": {"voxel_m": 0}}, "params.voxel_m"),
        ({"params": {"sgbm": {"block_size": 4}}}, "params.sgbm"),
        ({"params": {"sgbm": {"num_disparities": 20}}}, "params.sgbm.num_disparities"),
        ({"params": {"sgbm": {"colour": 1}}}, "params.sgbm.colour"),
        ({"params": {"sgbm": {"normalise_window": 8}}}, "params.sgbm"),
        ({"params": {"sequential_steps": [0]}}, "params.sequential_steps"),
        ({"params": {"sequential_steps": [1, 1]}}, "params.sequential_steps"),
        ({"params": {"sequential_steps": 2}}, "params.sequential_steps"),
        ({"params": {"sequential_steps": [5]}}, "params.sequential_steps"),
        ({"params": {"sequential_steps": [True]}}, "params.sequential_steps"),
        ({"params": {"fusion": "mean"}}, "params.fusion"),
        ({"params": {"min_consistent": -1}}, "params.min_consistent"),
        ({"params": {"consistency_tolerance": 0}}, "params.consistency_tolerance"),
        ({"params": {"min_defect_area_m2": -0.5}}, "params.min_defect_area_m2"),
        ({"params": {"min_defect_area_m2": "large"}}, "params.min_defect_area_m2"),
        ({"params": {"cell_m": 0}}, "params.cell_m"),
        ({"params": {"cell_m": "5 cm"}}, "params.cell_m"),
        ({"capture_ids": [capture["id"] + 1000]}, "capture_ids.0"),
        ({"capture_ids": [capture["id"], capture["id"]]}, "capture_ids"),
    ]
    for body, field in cases:
        r = api.post(f"/rigs/{rid}/dense", json=body)
        assert r.status_code == 422, (body, r.get_json())
        assert r.mimetype == PROBLEM
        fields = [e["field"] for e in r.get_json().get("errors", [])]
        assert any(f.startswith(field) or field.startswith(f) for f in fields), (body, fields)
    assert api.post(f"/rigs/{rid}/dense", json={}, role="viewer").status_code == 403
    assert api.post(f"/rigs/{rid + 99}/dense", json={}).status_code == 404
    assert api.get("/dense-reconstructions/99999", role="viewer").status_code == 404
    # no photos yet on a second capture: refused by id
    rig2, (bare,), _ = registered_captures(api, stations=(86.0,), width=64, height=48, photos=False)
    r = api.post(f"/rigs/{rig2['id']}/dense", json={"capture_ids": [bare["id"]]})
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "capture_ids.0"
    r = api.post(f"/rigs/{rig2['id']}/dense", json={})
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "capture_ids"
