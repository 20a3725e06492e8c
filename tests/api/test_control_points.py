"""Control-point accuracy report (paper 000 Table 11), JSON and CSV."""

from __future__ import annotations

import csv
import io

import pytest

# Paper 000 Table 11: label, X, Y, Z error (m), image error (px) and number of images.
TABLE_11 = [
    ("F", -0.0860723, 0.131696, -0.0217955, 2.672, 721),
    ("G", -0.117641, 0.207652, -0.0153825, 1.868, 764),
    ("H", -0.172667, 0.20575, -0.0118351, 2.523, 50),
    ("E", -0.0913591, 0.178404, -0.0113083, 1.652, 4),
    ("Q", 0.106497, -0.105622, -0.00954919, 1.807, 706),
    ("P", 0.0760174, -0.0878003, 0.00645889, 1.417, 781),
    ("R", -0.033518, 0.113241, -0.00928697, 13.549, 12),
    ("J", -0.0588957, -0.0685505, -0.0177888, 6.180, 155),
    ("I", -0.0941688, 0.0315672, -0.0195749, 4.470, 205),
    ("K", -0.0677802, -0.157664, 0.0824398, 10.705, 4),
    ("L", 0.157028, -0.152691, 0.0261215, 0.877, 3),
    ("M", 0.0781087, -0.0310748, 0.0103099, 0.741, 4),
    ("N", 0.155806, -0.128649, -0.000215355, 1.379, 2),
    ("O", 0.148654, -0.136256, -0.00859926, 1.742, 3),
]


def body():
    ref = (440_000.0, 3_880_000.0, 120.0)  # UTM-like reference coordinates
    return {
        "points": [
            {
                "label": label,
                "reference": {"x": ref[0] + i, "y": ref[1] - i, "z": ref[2]},
                "model": {"x": ref[0] + i + dx, "y": ref[1] - i + dy, "z": ref[2] + dz},
                "image_error_px": img,
                "n_images": n,
            }
            for i, (label, dx, dy, dz, img, n) in enumerate(TABLE_11)
        ]
    }


@pytest.fixture
def site(api):
    return api.post("/sites", json={"name": "BM", "kind": "tunnel"}).get_json()


def test_reproduces_table_11(api, site):
    r = api.post(f"/sites/{site['id']}/control-points/report", json=body(), role="viewer")
    assert r.status_code == 200, r.get_json()
    out = r.get_json()
    f = out["points"][0]
    assert f["label"] == "F" and f["total_m"] == pytest.approx(0.158831, abs=2e-6)
    rms = out["rms"]  # the paper's Total row
    assert rms["x_error_m"] == pytest.approx(0.110749, abs=2e-6)
    assert rms["y_error_m"] == pytest.approx(0.135294, abs=2e-6)
    assert rms["z_error_m"] == pytest.approx(0.0261279, abs=2e-6)
    assert rms["total_m"] == pytest.approx(0.176784, abs=2e-6)
    assert rms["image_error_px"] == pytest.approx(2.691, abs=1e-3)
    assert rms["n_images"] == sum(row[5] for row in TABLE_11)


def test_csv_by_query_and_by_accept(api, site):
    url = f"/sites/{site['id']}/control-points/report"
    for r in (
        api.post(url + "?format=csv", json=body(), role="viewer"),
        api.post(url, json=body(), role="viewer", headers={"Accept": "text/csv"}),
    ):
        assert r.status_code == 200 and r.mimetype == "text/csv"
        rows = list(csv.DictReader(io.StringIO(r.get_data(as_text=True))))
        assert [row["label"] for row in rows] == [t[0] for t in TABLE_11] + ["Total"]
        assert float(rows[-1]["total_m"]) == pytest.approx(0.176784, abs=2e-6)


def test_bad_inputs(api, site):
    url = f"/sites/{site['id']}/control-points/report"
    assert (
        api.post("/sites/999/control-points/report", json=body(), role="viewer").status_code == 404
    )
    r = api.post(url, json={"points": []}, role="viewer")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "points"
    b = body()
    b["points"][1]["label"] = "F"
    r = api.post(url, json=b, role="viewer")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "points"
    b = body()
    del b["points"][0]["reference"]
    r = api.post(url, json=b, role="viewer")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "points.0.reference"
    r = api.post(url + "?format=xml", json=body(), role="viewer")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "query.format"
    assert api.post(url, json=body(), role=None).status_code == 401
