"""Point clouds over the API: upload (PLY/LAS/LAZ), the job, fit, defects, images, export."""

from __future__ import annotations

import io

import laspy
import numpy as np
import pytest
from PIL import Image

from services.inspection import point_io
from services.inspection.synthetic import Defect, make_tunnel
from tests.support.multipart import multipart

PROBLEM = "application/problem+json"
SPALL = Defect(chainage_m=20.0, angle_deg=60.0, length_m=1.5, width_m=1.0, depth_mm=25.0)


@pytest.fixture(scope="module")
def tunnel():
    return make_tunnel(40_000, length_m=40.0, seed=21, defects=(SPALL,), azimuth_deg=0.0, slope=0.0)


@pytest.fixture(scope="module")
def files(tunnel, tmp_path_factory):
    d = tmp_path_factory.mktemp("clouds")
    offset = np.floor(tunnel.points.min(axis=0))
    local = (tunnel.points - offset).astype(np.float32)
    out = {}
    point_io.write_ply(
        d / "t.ply", tunnel.points, colors=tunnel.colors, confidence=tunnel.confidence
    )
    point_io.write_las(d / "t.las", local, offset, colors=tunnel.colors)
    point_io.write_las(d / "t.laz", local, offset, confidence=tunnel.confidence, compress=True)
    for name in ("t.ply", "t.las", "t.laz"):
        out[name] = (d / name).read_bytes()
    return out


@pytest.fixture
def site(api):
    return api.post("/sites", json={"name": "Blue Mountain", "kind": "tunnel"}).get_json()


def fetch(api, path):
    """GET a file response and close it (send_file keeps the file open until closed)."""
    r = api.get(path, role="viewer")
    r.get_data()
    r.close()
    return r


def upload(api, site_id, data, filename="t.ply", role="operator", **form):
    body, ctype = multipart([("file", (data, filename)), *form.items()])
    return api.post(f"/sites/{site_id}/point-clouds", data=body, content_type=ctype, role=role)


@pytest.mark.parametrize("name", ["t.ply", "t.las", "t.laz"])
def test_upload_fit_defects_images_export(api, site, files, tunnel, name):
    r = upload(api, site["id"], files[name], filename=name, tolerance_mm="15")
    assert r.status_code == 202, r.get_json()
    body = r.get_json()
    assert body["job"]["kind"] == "point_cloud.process"
    assert body["point_cloud"]["format"] == name[-3:]
    assert r.headers["Location"] == f"/api/v1/point-clouds/{body['point_cloud']['id']}"
    job = api.get(f"/jobs/{body['job']['id']}", role="viewer").get_json()
    assert job["status"] == "done", job
    pc = api.get(f"/point-clouds/{body['point_cloud']['id']}", role="viewer").get_json()
    assert pc["status"] == "done"
    fit = pc["fit"]
    assert fit["radius"] == pytest.approx(3.5, abs=0.002)
    assert fit["axis_direction"] == pytest.approx([1, 0, 0], abs=1e-4)
    assert fit["axis_point"] == pytest.approx(tunnel.truth["axis_point"], abs=0.05)
    assert 0.75 < fit["inlier_ratio"] < 0.85 and fit["rms_mm"] < 6
    assert fit["segments"][0]["axis_point"] == fit["axis_point"]
    assert pc["offset"][0] == pytest.approx(np.floor(tunnel.points[:, 0].min()))
    spalls = [d for d in pc["defects"] if d["peak_mm"] > 0]
    assert len(spalls) == 1, pc["defects"]
    s = spalls[0]
    assert abs(s["chainage_m"] - 20.0) < 0.25 and abs(s["angle_deg"] - 60.0) < 3.0
    assert set(s) >= {"chainage_m", "angle_deg", "length_m", "width_deg", "area_m2", "peak_mm"}
    img = fetch(api, pc["unrolled"]["urls"]["deviation"])
    assert img.status_code == 200 and img.mimetype == "image/png"
    assert Image.open(io.BytesIO(img.data)).format == "PNG"
    rgb = fetch(api, f"/point-clouds/{pc['id']}/unrolled.png?layer=rgb")
    if pc["has_color"]:
        assert rgb.status_code == 200
    else:
        assert rgb.status_code == 422 and rgb.get_json()["errors"][0]["field"] == "layer"
    las = fetch(api, pc["export_url"])
    assert las.status_code == 200
    data = laspy.read(io.BytesIO(las.data))
    assert {"deviation_mm", "chainage_m", "angle_deg"} <= set(data.point_format.dimension_names)
    assert len(data.points) == tunnel.points.shape[0]
    xyz = np.stack([data.x, data.y, data.z], axis=1)
    assert np.abs(xyz - tunnel.points).max() < 0.001  # survey coordinates kept to the mm


def test_confidence_threshold_is_honoured(api, site, files):
    r = upload(api, site["id"], files["t.ply"], min_confidence="4.0")
    pc = api.get(r.get_json()["point_cloud"]["url"], role="viewer").get_json()
    assert pc["has_confidence"] and pc["n_used"] < pc["n_points"]
    assert pc["fit"]["inlier_ratio"] > 0.9  # most outliers had a low confidence


def test_bad_inputs(api, app, site, files):
    r = upload(api, site["id"], b"not a cloud at all", filename="x.ply")
    assert r.status_code == 422 and r.mimetype == PROBLEM
    assert r.get_json()["errors"][0]["field"] == "file"
    truncated = files["t.las"][: len(files["t.las"]) // 2]
    r = upload(api, site["id"], truncated, filename="t.las")
    assert r.status_code == 422 and "truncated" in r.get_json()["detail"]
    r = upload(api, site["id"], files["t.ply"][:5000], filename="t.ply")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "file"
    r = upload(api, 999, files["t.ply"])
    assert r.status_code == 404
    r = upload(api, site["id"], files["t.ply"], tolerance_mm="-3")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "tolerance_mm"
    r = upload(api, site["id"], files["t.ply"], axis="wiggly")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "axis"
    r = upload(api, site["id"], files["t.ply"], role="viewer")
    assert r.status_code == 403
    r = api.post(f"/sites/{site['id']}/point-clouds", json={}, role="operator")
    assert r.status_code == 415
    assert api.get("/point-clouds/12345", role="viewer").status_code == 404
    r = api.get("/point-clouds/1/unrolled.png?layer=thermal", role="viewer")
    assert r.status_code == 422


def test_too_big_is_413(api, app, site, files):
    app.config["POINT_CLOUD_MAX_BYTES"] = 10_000
    r = upload(api, site["id"], files["t.ply"])
    assert r.status_code == 413 and r.mimetype == PROBLEM
    # over the streaming limit but under the request cap (the multipart slack): still 413
    app.config["POINT_CLOUD_MAX_BYTES"] = len(files["t.ply"]) - 10
    r = upload(api, site["id"], files["t.ply"])
    assert r.status_code == 413 and r.get_json()["errors"][0]["field"] == "file"


def test_failed_processing_is_reported(api, site):
    # a valid header but points that are no cylinder (all in one spot): the job fails
    xyz = np.zeros((200, 3)) + [500000.0, 7000000.0, 10.0]
    buf = io.BytesIO()
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        point_io.write_ply(Path(tmp) / "p.ply", xyz)
        data = (Path(tmp) / "p.ply").read_bytes()
    del buf
    r = upload(api, site["id"], data)
    assert r.status_code == 202
    pc = api.get(r.get_json()["point_cloud"]["url"], role="viewer").get_json()
    assert pc["status"] == "failed" and pc["error"] and pc["fit"] is None
    assert api.get(f"/point-clouds/{pc['id']}/export.las", role="viewer").status_code == 404


def test_tiled_pipeline_equals_the_in_memory_one(api, site, files):
    """Issue 17: pipeline=tiles streams the cloud and reduces chainage tiles as jobs of their
    own; a tile border runs through the spall (tiles of ~10 m: borders near 10, 20, 30 m)."""
    mem = upload(api, site["id"], files["t.laz"], filename="t.laz", pipeline="memory")
    til = upload(
        api, site["id"], files["t.laz"], filename="t.laz", pipeline="tiles", tile_length_m="10"
    )
    assert mem.status_code == til.status_code == 202, til.get_json()
    a = api.get(mem.get_json()["point_cloud"]["url"], role="viewer").get_json()
    b = api.get(til.get_json()["point_cloud"]["url"], role="viewer").get_json()
    assert a["status"] == b["status"] == "done", b
    assert a["tiles"] is None and b["tiles"]["total"] == b["tiles"]["done"] >= 4
    assert b["fit"]["radius"] == pytest.approx(a["fit"]["radius"], abs=1e-6)
    assert b["fit"]["rms_mm"] == pytest.approx(a["fit"]["rms_mm"], abs=1e-6)
    assert len(a["defects"]) == len(b["defects"]) >= 1
    cell = a["unrolled"]["cell_m"]
    for x, y in zip(a["defects"], b["defects"], strict=True):
        assert abs(x["chainage_m"] - y["chainage_m"]) < cell and x["kind"] == y["kind"]
        assert x["n_points"] == y["n_points"]
    img = fetch(api, b["unrolled"]["urls"]["deviation"])
    assert img.status_code == 200 and img.mimetype == "image/png"
    las = fetch(api, b["export_url"])
    assert len(laspy.read(io.BytesIO(las.data)).points) == b["n_points"]
    r = upload(api, site["id"], files["t.laz"], filename="t.laz", pipeline="bogus")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "pipeline"
    r = upload(api, site["id"], files["t.laz"], filename="t.laz", tile_length_m="-1")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "tile_length_m"


def test_tiled_pipeline_in_ranges_with_a_laz_export(api, site, files, tunnel):
    """Issue 17: range_points cuts the per-point work into range jobs (here 50,000-point
    ranges of a 40,000-point cloud: one; and the 40 k cloud in one range equals the memory
    path); export_format=laz writes the export as LAZ, served at …/export.laz only."""
    mem = upload(api, site["id"], files["t.laz"], filename="t.laz", pipeline="memory")
    til = upload(
        api,
        site["id"],
        files["t.laz"],
        filename="t.laz",
        pipeline="tiles",
        range_points="50000",
        export_format="laz",
    )
    assert til.status_code == 202, til.get_json()
    a = api.get(mem.get_json()["point_cloud"]["url"], role="viewer").get_json()
    b = api.get(til.get_json()["point_cloud"]["url"], role="viewer").get_json()
    assert b["status"] == "done", b
    assert b["ranges"] == {"total": 1, "done": 1} and a["ranges"] is None
    assert b["n_used"] == a["n_used"] == len(tunnel.points)
    assert b["export_url"].endswith("/export.laz") and a["export_url"].endswith("/export.las")
    laz = fetch(api, b["export_url"])
    assert laz.status_code == 200 and laz.mimetype == "application/vnd.laszip"
    assert laz.data[:4] == b"LASF" and laz.data[104] & 0x80  # a compressed point format
    got = laspy.read(io.BytesIO(laz.data))
    ref = laspy.read(io.BytesIO(fetch(api, a["export_url"]).data))
    assert len(got.points) == len(ref.points) == len(tunnel.points)
    assert np.array_equal(got.X, ref.X) and np.array_equal(got.Z, ref.Z)
    dev = np.asarray(got["deviation_mm"]) - np.asarray(ref["deviation_mm"])
    assert np.abs(dev).max() < 0.05  # the fits differ within the noise (sample vs all)
    wrong = api.get(f"/point-clouds/{b['id']}/export.las", role="viewer")
    assert wrong.status_code == 404 and "export.laz" in wrong.get_json()["detail"]
    for field, value in (("export_format", "zip"), ("range_points", "10")):
        r = upload(api, site["id"], files["t.laz"], filename="t.laz", **{field: value})
        assert r.status_code == 422, (field, r.get_json())
        assert r.get_json()["errors"][0]["field"] == field


def test_e57_upload_keeps_scans_and_bad_e57_is_422(api, site, tunnel, tmp_path):
    import pye57

    path = tmp_path / "t.e57"
    n = len(tunnel.points)
    half = n // 2
    origin = np.floor(tunnel.points.min(axis=0))
    with pye57.E57(str(path), mode="w") as e:
        for i, sl in enumerate((slice(0, half), slice(half, n))):
            local = tunnel.points[sl] - origin - [10.0 * i, 0, 0]
            e.write_scan_raw(
                {
                    "cartesianX": local[:, 0],
                    "cartesianY": local[:, 1],
                    "cartesianZ": local[:, 2],
                    "colorRed": tunnel.colors[sl, 0],
                    "colorGreen": tunnel.colors[sl, 1],
                    "colorBlue": tunnel.colors[sl, 2],
                },
                name=f"station {i}",
                rotation=np.array([1.0, 0, 0, 0]),
                translation=origin + [10.0 * i, 0, 0],
            )
    data = path.read_bytes()
    r = upload(api, site["id"], data, filename="t.e57")
    assert r.status_code == 202, r.get_json()
    pc = api.get(r.get_json()["point_cloud"]["url"], role="viewer").get_json()
    assert pc["format"] == "e57" and pc["status"] == "done", pc
    assert [s["name"] for s in pc["scans"]] == ["station 0", "station 1"]
    assert pc["scans"][1]["origin"] == pytest.approx(list(origin + [10.0, 0, 0]))
    assert pc["fit"]["radius"] == pytest.approx(3.5, abs=0.005)
    assert any(abs(d["chainage_m"] - 20.0) < 0.3 for d in pc["defects"] if d["peak_mm"] > 0)
    for bad in (data[: len(data) // 2], b"ASTM-E57" + b"\0" * 4000):
        r = upload(api, site["id"], bad, filename="t.e57")
        assert r.status_code == 422 and r.mimetype == PROBLEM, r.get_json()
        assert r.get_json()["errors"][0]["field"] == "file"
