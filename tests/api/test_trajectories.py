"""Trajectories (zip → job → per-frame results, CSV, PNG plots) and device alignments."""

from __future__ import annotations

import csv
import io
import json
import zipfile

import numpy as np
import pytest
from sqlalchemy import func, select

from app.extensions import db
from models import Trajectory
from tests.support import localization as L

FAST = {"detector": "akaze", "adapter": "none"}


def _zip(frames=2, *, manifest=None, extra=None, drop=None):
    fr = L.corridor_frame()
    buf = io.BytesIO()
    items = []
    with zipfile.ZipFile(buf, "w") as z:
        for i in range(frames):
            names = {k: f"f{i}/{k}.{ext}" for k, ext in
                     (("image", "png"), ("render", "png"), ("xyz", "npy"))}  # fmt: skip
            photo = fr.photo if i == 0 else np.full_like(fr.photo, 128)  # frame 1 is a plain wall
            for key, data in (("image", L.png(photo)), ("render", L.png(fr.render)),
                              ("xyz", L.npy(fr.xyz))):  # fmt: skip
                if names[key] != drop:
                    z.writestr(names[key], data)
            items.append({"name": f"f{i}", **names,
                          "cam_from_world": L.pose_json(fr.R_drift, fr.t_drift),
                          "true_cam_from_world": L.pose_json(fr.R_true, fr.t_true)})  # fmt: skip
        m = manifest if manifest is not None else {"K": fr.K.tolist(), "params": FAST,
                                                   "frames": items}  # fmt: skip
        z.writestr("manifest.json", m if isinstance(m, str) else json.dumps(m))
        for name, data in (extra or {}).items():
            z.writestr(name, data)
    return buf.getvalue()


def upload(api, data, role="operator", **form):
    body = {"file": (io.BytesIO(data), "walk.zip"), **form}
    return api.post("/trajectories", role=role, **L.multipart(body))


def test_zip_to_job_to_results_csv_and_plots(api, app):
    r = upload(api, _zip(), name="walk")
    assert r.status_code == 202, r.get_json()
    traj = r.get_json()
    assert traj["n_frames"] == 2 and traj["job"]["kind"] == "localize.trajectory"
    job = api.get(traj["job"]["url"], role="viewer").get_json()
    assert job["status"] == "done", job
    got = api.get(f"/trajectories/{traj['id']}", role="viewer").get_json()
    assert got["status"] == "done" and got["summary"]["localized"] == 1
    assert got["summary"]["insufficient"] == 1
    frames = api.get(f"/trajectories/{traj['id']}/frames", role="viewer").get_json()["items"]
    assert [f["status"] for f in frames] == ["ok", "insufficient_matches"]
    ok = frames[0]
    assert ok["rotation_error_deg"] < 0.3 and ok["rotation_error_before_deg"] > 1.0
    assert ok["rmse_after_px"] < 1.5 < ok["rmse_before_px"]
    r = api.get(f"/trajectories/{traj['id']}.csv", role="viewer")
    assert r.status_code == 200 and r.mimetype == "text/csv"
    rows = list(csv.DictReader(io.StringIO(r.get_data(as_text=True))))
    assert [row["status"] for row in rows] == ["ok", "insufficient_matches"]
    assert float(rows[0]["rmse_after_px"]) == pytest.approx(ok["rmse_after_px"])
    for plot in ("rmse", "cdf"):
        r = api.get(f"/trajectories/{traj['id']}/plots/{plot}.png", role="viewer")
        assert r.status_code == 200 and r.mimetype == "image/png"
        from PIL import Image

        with Image.open(io.BytesIO(r.data)) as im:
            im.verify()
            assert im.format == "PNG" and im.size[0] > 300


def _bad_zips():
    fr = L.corridor_frame()
    return {
        "not_a_zip": (b"PK\x03\x04 certainly not a zip", "file"),
        "no_manifest": (_zip(manifest="", extra=None).replace(b"manifest.json", b"manifest.jsox"),
                        "file"),  # fmt: skip
        "manifest_not_json": (_zip(manifest="{oops"), "manifest.json"),
        "missing_file": (_zip(drop="f1/xyz.npy"), "manifest.frames[1].xyz"),
        "zip_slip": (_zip(extra={"../../etc/evil": b"x"}), "file"),
        "no_frames": (_zip(manifest={"K": fr.K.tolist(), "frames": []}), "manifest.frames"),
    }


@pytest.mark.parametrize("case", list(_bad_zips()))
def test_bad_zips_are_422_naming_it_and_store_nothing(api, app, case):
    data, field = _bad_zips()[case]
    r = upload(api, data)
    assert r.status_code == 422, (case, r.get_json())
    assert r.get_json()["errors"][0]["field"] == field
    with app.app_context():
        assert db.session.scalar(select(func.count()).select_from(Trajectory)) == 0
        assert not list(app.extensions["storage"].keys("trajectories/"))


def test_too_big_zip_is_413_and_roles(api, app):
    assert upload(api, _zip(1), role="viewer").status_code == 403
    app.config["TRAJECTORY_MAX_BYTES"] = 1000
    r = upload(api, _zip(1))
    assert r.status_code == 413 and r.get_json()["errors"][0]["field"] == "file"
    assert api.get("/trajectories/999", role="viewer").status_code == 404


def test_device_alignment_from_pairs_and_clouds(api):
    site = api.post("/sites", json={"name": "House", "kind": "building"}).get_json()
    rng = np.random.default_rng(2)
    a = np.radians(30)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    t = np.array([-1.04, 0.48, 1.17])
    pts = rng.uniform([0, 0, 0], [5, 4, 2.7], (800, 3))
    pts[:300, 2] = 0.0
    pts[300:550, 0] = 0.0
    pts[550:, 1] = 4.0
    model = pts @ R.T + t
    picks = [0, 400, 700]
    pairs = [{"device": (pts[i] + rng.normal(0, 0.03, 3)).tolist(), "model": model[i].tolist()}
             for i in picks]  # fmt: skip
    form = {"pairs": json.dumps(pairs), "with_scale": "false",
            "device_cloud": (io.BytesIO(L.npy(pts)), "device.npy"),
            "model_cloud": (io.BytesIO(L.npy(model)), "model.npy")}  # fmt: skip
    r = api.post(f"/sites/{site['id']}/device-alignments", role="operator", **L.multipart(form))
    assert r.status_code == 201, r.get_json()
    body = r.get_json()
    M = np.array(body["model_from_device"])
    assert np.allclose(M[:3, :3], R, atol=2e-3) and np.allclose(M[:3, 3], t, atol=5e-3)
    assert body["rmse_m"] < 0.005 < body["coarse_rmse_m"] and body["scale"] == 1.0
    assert api.get(f"/device-alignments/{body['id']}", role="viewer").status_code == 200
    # too few pairs and a lone cloud are 422s naming the field
    bad = {"pairs": json.dumps(pairs[:2])}
    r = api.post(f"/sites/{site['id']}/device-alignments", role="operator", **L.multipart(bad))
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"].startswith("pairs")
    lone = {"pairs": json.dumps(pairs), "device_cloud": (io.BytesIO(L.npy(pts)), "d.npy")}
    r = api.post(f"/sites/{site['id']}/device-alignments", role="operator", **L.multipart(lone))
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "model_cloud"
