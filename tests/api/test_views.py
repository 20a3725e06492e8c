"""The API the issue 15 pages use: a site's point clouds, a cloud's preview and a point of
the fitted surface at (chainage, angle), the job list and retry, trajectory lists and
per-frame pictures (photo, render, render at the corrected pose)."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
from PIL import Image

from app.extensions import db
from models import Job
from services.inspection import point_io
from services.inspection.synthetic import Defect, make_tunnel
from tests.api.test_trajectories import _zip
from tests.api.test_trajectories import upload as upload_zip
from tests.support.multipart import multipart

PROBLEM = "application/problem+json"
SPALL = Defect(chainage_m=12.0, angle_deg=60.0, length_m=1.5, width_m=1.0, depth_mm=25.0)


@pytest.fixture(scope="module")
def ply(tmp_path_factory):
    t = make_tunnel(20_000, length_m=25.0, seed=3, defects=(SPALL,), azimuth_deg=30.0, slope=0.01)
    path = tmp_path_factory.mktemp("views") / "t.ply"
    point_io.write_ply(path, t.points, colors=t.colors, confidence=t.confidence)
    return path.read_bytes()


@pytest.fixture
def cloud(api, ply):
    site = api.post("/sites", json={"name": "Tunnel", "kind": "tunnel"}).get_json()
    body, ctype = multipart([("file", (ply, "t.ply"))])
    r = api.post(f"/sites/{site['id']}/point-clouds", data=body, content_type=ctype)
    assert r.status_code == 202, r.get_json()
    return r.get_json()["point_cloud"]


def _fields(r):
    assert r.mimetype == PROBLEM, r.get_data(as_text=True)
    names = {e["field"] for e in r.get_json().get("errors", [])}
    return names | {n.removeprefix("query.") for n in names}


def test_site_point_clouds_preview_and_surface_point(api, cloud):
    pc = api.get(f"/point-clouds/{cloud['id']}", role="viewer").get_json()
    assert pc["status"] == "done"
    page = api.get(f"/sites/{pc['site_id']}/point-clouds", role="viewer").get_json()
    assert [c["id"] for c in page["items"]] == [pc["id"]] and page["next_cursor"] is None
    assert api.get("/sites/999/point-clouds", role="viewer").status_code == 404

    pv = api.get(f"/point-clouds/{pc['id']}/preview?max_points=3000", role="viewer").get_json()
    n = pv["n_returned"]
    assert 0 < n <= 3000 and pv["n_lining"] <= pc["n_points"]
    assert len(pv["positions"]) == 3 * n and len(pv["deviation_mm"]) == n
    assert len(pv["colors"]) == 3 * n
    assert (
        "max-age"
        in api.get(f"/point-clouds/{pc['id']}/preview", role="viewer").headers["Cache-Control"]
    )
    assert max(abs(d) for d in pv["deviation_mm"]) <= pc["params"]["max_deviation_mm"] + 1e-6
    # the preview's coordinates agree with the fit: a point at (chainage, angle) + deviation
    fit = pc["fit"]
    xyz = np.asarray(pv["positions"]).reshape(-1, 3) + np.asarray(pv["origin"])
    for i in range(0, n, max(1, n // 5)):
        sp = api.get(
            f"/point-clouds/{pc['id']}/surface-point?chainage_m={pv['chainage_m'][i]}"
            f"&angle_deg={pv['angle_deg'][i]}",
            role="viewer",
        ).get_json()
        expected = np.asarray(sp["world"]) + np.asarray(sp["normal"]) * pv["deviation_mm"][i] / 1000
        assert np.linalg.norm(expected - xyz[i]) < 0.01, (i, sp)
    # the surface point lies on the fitted cylinder, at its radius from the axis
    sp = api.get(
        f"/point-clouds/{pc['id']}/surface-point?chainage_m=12.5&angle_deg=-30", role="viewer"
    ).get_json()
    assert sp["angle_deg"] == pytest.approx(330.0)
    d = np.asarray(fit["axis_direction"])
    w = np.asarray(sp["world"]) - np.asarray(fit["axis_point"])
    rho = np.linalg.norm(w - (w @ d) * d)
    assert abs(rho - sp["radius"]) < 0.01 and w @ d == pytest.approx(12.5, abs=0.05)
    assert sp["world"][2] < sp["axis_point"][2] + sp["radius"] * math.cos(math.radians(30)) + 1e-6

    for query, field in (
        ("chainage_m=-1&angle_deg=0", "chainage_m"),
        ("chainage_m=1e6&angle_deg=0", "chainage_m"),
        ("chainage_m=nan&angle_deg=0", "chainage_m"),
        ("chainage_m=1", "angle_deg"),
    ):
        r = api.get(f"/point-clouds/{pc['id']}/surface-point?{query}", role="viewer")
        assert r.status_code == 422 and field in _fields(r), (query, r.get_json())
    for bad in ("0", "200001", "x"):
        r = api.get(f"/point-clouds/{pc['id']}/preview?max_points={bad}", role="viewer")
        assert r.status_code == 422 and "max_points" in _fields(r)
    assert api.get("/point-clouds/999/preview", role="viewer").status_code == 404
    assert api.get(f"/point-clouds/{pc['id']}/preview", role=None).status_code == 401


def test_job_list_and_retry(api, app):
    r = api.post("/jobs/selftest", json={"fail": True})
    failed = api.get(r.get_json()["url"], role="viewer").get_json()
    assert failed["status"] == "failed"  # the test queue runs a job once its request commits
    ok = api.post("/jobs/selftest", json={"echo": "hi"}).get_json()
    page = api.get("/jobs", role="viewer").get_json()
    assert [j["id"] for j in page["items"]][:2] == [ok["id"], failed["id"]]
    page = api.get("/jobs?status=failed&limit=1", role="viewer").get_json()
    assert [j["id"] for j in page["items"]] == [failed["id"]]
    assert api.get("/jobs?kind=point_cloud.process", role="viewer").get_json()["items"] == []
    for q, field in (("status=lost", "status"), ("limit=0", "limit"), ("kind=A;B", "kind")):
        r = api.get(f"/jobs?{q}", role="viewer")
        assert r.status_code == 422 and field in _fields(r), q

    assert api.post(f"/jobs/{ok['id']}/retry", role="operator").status_code == 409
    assert api.post(f"/jobs/{failed['id']}/retry", role="viewer").status_code == 403
    assert api.post("/jobs/999/retry", role="operator").status_code == 404
    # a job that failed (its worker lost for good) but whose payload is fine runs again
    with app.app_context(), db.unit_of_work() as session:
        job = session.get(Job, failed["id"])
        job.payload = {"echo": "again"}
    r = api.post(f"/jobs/{failed['id']}/retry", role="operator")
    assert r.status_code == 202 and r.get_json()["id"] == failed["id"]
    got = api.get(f"/jobs/{failed['id']}", role="viewer").get_json()
    assert got["status"] == "done" and got["error"] is None and got["attempts"] == 1


def test_trajectory_list_and_frame_pictures(api):
    traj = upload_zip(api, _zip(2), name="walk").get_json()
    page = api.get("/trajectories", role="viewer").get_json()
    assert [t["id"] for t in page["items"]] == [traj["id"]]
    base = f"/trajectories/{traj['id']}/frames"
    images = {}
    for view in ("image", "render", "render_corrected"):
        r = api.get(f"{base}/0.png?view={view}", role="viewer")
        assert r.status_code == 200 and r.mimetype == "image/png", view
        with Image.open(io.BytesIO(r.data)) as im:
            images[view] = np.asarray(im.convert("RGB"), dtype=np.float64)
    assert images["image"].shape == images["render"].shape == images["render_corrected"].shape
    # the corrected render is closer to the photo than the drifted one (paper 002's point)
    photo = images["image"]

    def err(img):
        seen = img.sum(axis=2) > 0
        return float(np.mean(np.abs(img[seen] - photo[seen])))

    assert err(images["render_corrected"]) < err(images["render"])
    # frame 1 (a plain wall) was not localised: no corrected render
    assert api.get(f"{base}/1.png?view=render_corrected", role="viewer").status_code == 404
    assert api.get(f"{base}/1.png?view=image", role="viewer").status_code == 200
    assert api.get(f"{base}/2.png", role="viewer").status_code == 404
    r = api.get(f"{base}/0.png?view=depth", role="viewer")
    assert r.status_code == 422 and "view" in _fields(r)


def test_preview_reads_the_export_in_chunks_with_the_same_sample(api, cloud, monkeypatch):
    """Issue 17: the preview reads the export chunk by chunk (bounded memory); chunk borders
    anywhere give the very sample one chunk gives (every step-th lining point)."""
    from services.inspection import preview

    url = f"/point-clouds/{cloud['id']}/preview?max_points=2500"
    whole = api.get(url, role="viewer").get_json()
    monkeypatch.setattr(preview, "PREVIEW_CHUNK_POINTS", 777)
    chunked = api.get(url, role="viewer").get_json()
    assert whole["step"] > 1 and whole["n_returned"] == chunked["n_returned"] > 0
    for key in ("n_lining", "step", "origin", "positions", "deviation_mm", "chainage_m", "colors"):
        assert chunked[key] == whole[key], key
