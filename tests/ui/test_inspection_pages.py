"""Issue 15 §2 in a real browser: tunnel inspection (a site's clouds with live job progress,
links), one cloud's page (the tolerance slider changes the defect list, the defect table and
the map select each other, a click on the unrolled map creates an annotation on the fitted
surface, the control-point report), drift correction (upload, plots, frame stepper with the
corrected render) and the jobs page (live progress, retry). One live server for the module;
the data come from the API's own services. No page may ask another host for anything."""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from playwright.sync_api import expect
from sqlalchemy import func, select

from app.extensions import db
from models import Annotation, Job, PointCloud, Trajectory
from services import catalog
from services.inspection import point_clouds, point_io
from services.inspection.synthetic import Defect, make_tunnel
from tests.ui.conftest import LiveServer, _migrated_app, create_users, serve

SCREENSHOTS = Path(__file__).resolve().parents[2] / "docs" / "screenshots"
SPALL = Defect(chainage_m=12.0, angle_deg=60.0, length_m=2.0, width_m=1.2, depth_mm=25.0)
BULGE = Defect(chainage_m=28.0, angle_deg=200.0, length_m=2.0, width_m=1.2, depth_mm=-40.0)


def _cloud(session: Any, storage: Any, site_id: int) -> int:
    t = make_tunnel(40_000, length_m=40.0, seed=5, defects=(SPALL, BULGE), azimuth_deg=15.0,
                    slope=0.0)  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "t.ply"
        point_io.write_ply(path, t.points, colors=t.colors, confidence=t.confidence)
        data = path.read_bytes()
        pc, _ = point_clouds.create_point_cloud(
            session, storage, None, site_id, path, size=len(data),
            sha256=hashlib.sha256(data).hexdigest(), name="Outflow tunnel",
            params={"min_confidence": 2.0, "axis": "straight"},
        )  # fmt: skip
    point_clouds.process_point_cloud(session, storage, pc.id)
    return pc.id


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Any:
    app = _migrated_app(tmp_path_factory.mktemp("inspection-ui"))
    create_users(app)
    srv, thread, url = serve(app)
    live = LiveServer(app=app, url=url)
    with live.work() as session:
        site = catalog.create_site(session, name="Tunnel T1", kind="tunnel")
        live.site_id = site.id  # type: ignore[attr-defined]
        live.cloud_id = _cloud(session, app.extensions["storage"], site.id)  # type: ignore[attr-defined]
    try:
        yield live
    finally:
        srv.shutdown()
        thread.join(timeout=5)
        db.dispose(app)


pytestmark = pytest.mark.usefixtures("patient_expect")  # fixtures in tests/ui/conftest.py


def _running_job(session: Any, kind: str, progress: float, stage: str) -> Job:
    job = Job(kind=kind, status="running", payload={}, progress=progress, stage=stage,
              attempts=1, max_attempts=3)  # fmt: skip
    session.add(job)
    session.flush()
    return job


def _set_job(server: Any, job_id: int, **values: Any) -> None:
    with server.work() as session:
        job = session.get(Job, job_id)
        for k, v in values.items():
            setattr(job, k, v)


def test_tunnel_page_live_progress_and_links(server, page_as):
    with server.work() as session:
        job = _running_job(session, point_clouds.JOB_KIND, 0.2, "fit")
        busy = PointCloud(site_id=server.site_id, name="Being fitted", status="queued",
                          format="ply", source_key="pointclouds/x/source.ply", bytes=1,
                          sha256="0" * 64, n_points=1000, has_color=False,
                          has_confidence=False, params={}, job_id=job.id)  # fmt: skip
        session.add(busy)
        session.flush()
        busy_id, job_id = busy.id, job.id
    try:
        page = page_as("operator")
        page.goto(f"{server.url}/admin/sites/{server.site_id}")
        page.click("#open-tunnel")
        page.wait_for_url(f"{server.url}/admin/sites/{server.site_id}/tunnel")
        page.evaluate("() => { window.__same = true; }")
        busy_row = page.locator(f"tr[data-cloud-id='{busy_id}']")
        expect(busy_row).to_contain_text("20 %")
        expect(busy_row).to_contain_text("processing")
        _set_job(server, job_id, progress=0.65, stage="deviation and unrolling")
        expect(busy_row).to_contain_text("65 %")
        expect(busy_row).to_contain_text("deviation and unrolling")
        _set_job(server, job_id, status="failed", error="boom: bad file")
        expect(busy_row).to_contain_text("failed")
        assert page.evaluate("() => window.__same") is True  # no reload
        done_row = page.locator(f"tr[data-cloud-id='{server.cloud_id}']")
        expect(done_row).to_contain_text("done")
        expect(done_row.locator("td.defects")).to_have_text("2")
        done_row.locator("a.cloud-link").click()
        page.wait_for_url(f"{server.url}/admin/point-clouds/{server.cloud_id}")
        page.click("#back-to-tunnel")
        page.wait_for_url(f"{server.url}/admin/sites/{server.site_id}/tunnel")
        assert page.console_errors == []
    finally:
        with server.work() as session:
            session.delete(session.get(PointCloud, busy_id))
            session.delete(session.get(Job, job_id))


def _set_range(page: Any, selector: str, value: float) -> None:
    page.eval_on_selector(
        selector,
        "(el, v) => { el.value = String(v);"
        " el.dispatchEvent(new Event('input', {bubbles: true})); }",
        value,
    )


def _map_point(page: Any, chainage: float, angle: float) -> tuple[float, float]:
    """Page coordinates of (chainage, angle) on the map, from the page's own view transform."""
    page.locator("#map-canvas").scroll_into_view_if_needed()  # mouse clicks need it on screen
    box = page.locator("#map-canvas").bounding_box()
    v = page.evaluate("() => window.avregCloud.view")
    scale = box["width"] / page.eval_on_selector("#map-canvas", "el => el.width")
    return (box["x"] + (v["ox"] + chainage * v["sx"]) * scale,
            box["y"] + (v["oy"] + angle * v["sy"]) * scale)  # fmt: skip


def test_cloud_page_slider_defects_map_and_annotation(server, page_as):
    page = page_as("operator")
    page.goto(f"{server.url}/admin/point-clouds/{server.cloud_id}")
    page.wait_for_selector("#cloud-root[data-ready=true]", state="attached")
    expect(page.locator("#cloud-body")).to_be_visible()
    expect(page.locator("#fit-facts")).to_contain_text("Radius")
    expect(page.locator("#fit-facts")).to_contain_text("3.5")
    expect(page.locator("#segments-table tbody tr")).to_have_count(1)
    rows = page.locator("#defects-table tbody tr")
    expect(rows).to_have_count(2)
    cloud = page.evaluate("() => window.avregCloud.cloud")
    peaks = sorted(abs(d["peak_mm"]) for d in cloud["defects"])
    assert peaks[0] < 33 < peaks[1], peaks  # the spall (~25 mm) and the bulge (~40 mm)
    assert page.evaluate("() => window.avregCloud.preview.n_returned") > 10_000

    # the slider filters the defects: above the spall's peak only the bulge is left
    _set_range(page, "#tolerance", 33)
    expect(rows).to_have_count(1)
    expect(rows.first).to_contain_text("bulge")
    expect(page.locator("#defect-count")).to_contain_text("1 of 2")
    _set_range(page, "#tolerance", peaks[1] + 1)
    expect(page.locator("#defects-table tbody")).to_contain_text("No defect at this tolerance")
    _set_range(page, "#tolerance", cloud["params"]["tolerance_mm"])
    expect(rows).to_have_count(2)

    # table → map: a row selects its defect; map → table: a click on a defect box selects it
    rows.nth(1).click()
    assert page.evaluate("() => window.avregCloud.selected") == 1
    expect(rows.nth(1)).to_have_class("on")
    page.click("#map-reset")
    spall = next(d for d in cloud["defects"] if d["kind"] == "spall")
    x, y = _map_point(page, spall["chainage_m"], spall["angle_deg"])
    page.mouse.click(x, y)
    index = cloud["defects"].index(spall)
    assert page.evaluate("() => window.avregCloud.selected") == index
    expect(rows.nth(index)).to_have_class("on")

    # a click on a plain part of the map pins an annotation on the fitted surface there
    page.fill("#mark-label", "efflorescence")
    x, y = _map_point(page, 20.0, 100.0)
    page.mouse.click(x, y)
    mark = page.locator("#mark-result a.mark-link")
    expect(mark).to_contain_text("efflorescence")
    annotation_id = int(mark.get_attribute("href").rsplit("/", 1)[1])
    with server.work() as session:
        a = session.get(Annotation, annotation_id)
        world = np.array([a.x, a.y, a.z])
        assert a.site_id == server.site_id and a.label == "efflorescence"
    fit = page.evaluate("() => window.avregCloud.cloud.fit")
    p0, d = np.array(fit["axis_point"]), np.array(fit["axis_direction"])
    w = world - p0
    radial = w - (w @ d) * d
    assert abs(np.linalg.norm(radial) - fit["radius"]) < 0.01  # on the fitted surface (1 cm)
    px_m = 1 / page.evaluate("() => window.avregCloud.view.sx")  # one map pixel, metres
    assert abs(w @ d - 20.0) < 2 * px_m + 0.01
    crown = np.array([0, 0, 1.0]) - d[2] * d
    crown /= np.linalg.norm(crown)
    angle = np.degrees(np.arctan2(radial @ np.cross(d, crown), radial @ crown)) % 360
    px_deg = 1 / page.evaluate("() => window.avregCloud.view.sy")
    assert abs(angle - 100.0) < 2 * px_deg + 0.05
    mark.click()
    page.wait_for_url(f"{server.url}/admin/annotations/{annotation_id}")
    # back on the map, the site's pins on this lining are drawn; a click on one opens it
    page.go_back()
    page.wait_for_selector("#cloud-root[data-ready=true]", state="attached")
    pins = page.evaluate("() => window.avregCloud.marks")
    pin = next(p for p in pins if p["id"] == annotation_id)
    assert abs(pin["chainage_m"] - (w @ d)) < 0.01 and abs(pin["angle_deg"] - angle) < 0.1
    page.mouse.click(*_map_point(page, pin["chainage_m"], pin["angle_deg"]))
    page.wait_for_url(f"{server.url}/admin/annotations/{annotation_id}")

    # the control-point report
    page.go_back()
    page.wait_for_selector("#cloud-root[data-ready=true]", state="attached")
    page.fill("#gcp-input", "G1, 10, 20, 30, 10.003, 20, 30\nG2, 1, 2, 3, 1, 2.004, 3")
    page.click("#gcp-submit")
    expect(page.locator("#gcp-table tbody tr")).to_have_count(2)
    rms = float(page.locator("#gcp-table .rms-total").inner_text())
    assert rms == pytest.approx(np.sqrt((0.003**2 + 0.004**2) / 2), abs=1e-4)
    page.fill("#gcp-input", "G1, 10, 20")
    page.click("#gcp-submit")
    expect(page.locator("#gcp-errors")).to_contain_text("line 1")
    assert page.console_errors == []


def test_viewer_cannot_mark(server, page_as):
    page = page_as("viewer")
    page.goto(f"{server.url}/admin/point-clouds/{server.cloud_id}")
    page.wait_for_selector("#cloud-root[data-ready=true]", state="attached")
    with server.work() as session:
        before = session.scalar(select(func.count(Annotation.id)))
    x, y = _map_point(page, 5.0, 300.0)
    page.mouse.click(x, y)
    page.wait_for_timeout(300)
    assert page.locator("#mark-label").count() == 0
    with server.work() as session:
        assert session.scalar(select(func.count(Annotation.id))) == before


def test_drift_correction_pages(server, page_as):
    from tests.api.test_trajectories import _zip

    page = page_as("operator")
    page.goto(server.url + "/admin/")
    page.click("header.top nav >> text=Drift correction")
    page.wait_for_url(server.url + "/admin/drift")
    page.set_input_files("#trajectory-file", files=[
        {"name": "walk.zip", "mimeType": "application/zip", "buffer": _zip(2)}])  # fmt: skip
    page.fill("#trajectory-name", "corridor walk")
    page.click("#trajectory-upload-submit")
    row = page.locator("#trajectories-table tbody tr", has_text="corridor walk")
    expect(row).to_contain_text("done", timeout=90_000)  # localised in the request (test queue)
    expect(row).to_contain_text("1 / 2")
    row.locator("a.trajectory-link").click()
    page.wait_for_url(f"{server.url}/admin/drift/*")
    page.wait_for_selector("#trajectory-root[data-frame='0']", state="attached")
    for img in ("#rmse-plot", "#cdf-plot"):
        page.wait_for_function(f"() => document.querySelector('{img}').naturalWidth > 300")
    expect(page.locator("#frame-facts")).to_contain_text("ok")
    agreement = page.evaluate("() => window.avregTrajectory.agreement")
    assert agreement["after"] > agreement["before"], agreement  # the correction aligns edges
    page.click("#frame-next")
    page.wait_for_selector("#trajectory-root[data-frame='1']", state="attached")
    expect(page.locator("#frame-facts")).to_contain_text("insufficient_matches")
    expect(page.locator("#after-caption")).to_contain_text("No correction")
    page.click("#back-to-drift")
    page.wait_for_url(server.url + "/admin/drift")

    # live progress of a trajectory still running
    with server.work() as session:
        job = _running_job(session, "localize.trajectory", 0.5, "frame 1/2")
        traj = Trajectory(name="running", job_id=job.id, storage_key="trajectories/x/upload.zip",
                          n_frames=2, params={})  # fmt: skip
        session.add(traj)
        session.flush()
        traj_id, job_id = traj.id, job.id
    page.goto(f"{server.url}/admin/drift/{traj_id}")
    expect(page.locator("#trajectory-status")).to_contain_text("50 %")
    _set_job(server, job_id, progress=0.75, stage="frame 2/2")
    expect(page.locator("#trajectory-status")).to_contain_text("75 %")
    expect(page.locator("#trajectory-status")).to_contain_text("frame 2/2")
    assert page.console_errors == []


def test_jobs_page_live_and_retry(server, page_as):
    with server.work() as session:
        running = _running_job(session, "selftest", 0.1, "sleeping")
        failed = Job(kind="selftest", status="failed", payload={"echo": "again"},
                     error="worker lost 3 times", attempts=3, max_attempts=3)  # fmt: skip
        session.add(failed)
        session.flush()
        running_id, failed_id = running.id, failed.id
    page = page_as("operator")
    page.goto(server.url + "/admin/")
    page.click("header.top nav >> text=Jobs")
    page.wait_for_url(server.url + "/admin/jobs")
    run_row = page.locator(f"#job-{running_id}")
    expect(run_row).to_contain_text("10 %")
    expect(run_row).to_contain_text("running")
    _set_job(server, running_id, progress=0.9)
    expect(run_row).to_contain_text("90 %")
    fail_row = page.locator(f"#job-{failed_id}")
    expect(fail_row).to_contain_text("worker lost 3 times")
    fail_row.locator("button.retry").click()
    expect(fail_row).to_contain_text("done")
    expect(fail_row.locator("button.retry")).to_have_count(0)
    with server.work() as session:
        assert session.get(Job, failed_id).result["echo"] == "again"
    page.select_option("#jobs-status", "running")
    expect(fail_row).to_have_count(0)
    expect(run_row).to_be_visible()
    statuses = page.eval_on_selector_all(
        "#jobs-table tbody tr", "rs => rs.map(r => r.dataset.status)"
    )
    assert statuses and set(statuses) == {"running"}, statuses
    _set_job(server, running_id, status="done", progress=1.0)
    assert page.console_errors == []


def _walk_zip(n: int) -> bytes:
    """A corridor walk of `n` frames drifting by 0.5°…3° and 2…12 cm (the README's shot)."""
    import io
    import json
    import zipfile

    from tests.support import localization as L

    buf = io.BytesIO()
    frames = []
    with zipfile.ZipFile(buf, "w") as z:
        for i in range(n):
            fr = L.corridor_frame(drift_deg=0.5 + 2.5 * i / max(n - 1, 1),
                                  shift_m=0.02 + 0.1 * i / max(n - 1, 1), seed=10 + i)  # fmt: skip
            names = {k: f"f{i}/{k}.{e}" for k, e in (("image", "png"), ("render", "png"),
                                                     ("xyz", "npy"))}  # fmt: skip
            z.writestr(names["image"], L.png(fr.photo))
            z.writestr(names["render"], L.png(fr.render))
            z.writestr(names["xyz"], L.npy(fr.xyz))
            frames.append({"name": f"f{i}", **names,
                           "cam_from_world": L.pose_json(fr.R_drift, fr.t_drift),
                           "true_cam_from_world": L.pose_json(fr.R_true, fr.t_true)})  # fmt: skip
        z.writestr("manifest.json", json.dumps({"K": fr.K.tolist(), "frames": frames,
                                                "params": {"detector": "akaze"}}))  # fmt: skip
    return buf.getvalue()


@pytest.mark.skipif(os.environ.get("AVREG_SCREENSHOTS") != "1", reason="AVREG_SCREENSHOTS=1")
def test_screenshots(server, page_as):

    page = page_as("operator")
    page.set_viewport_size({"width": 1400, "height": 1500})
    page.goto(f"{server.url}/admin/point-clouds/{server.cloud_id}")
    page.wait_for_selector("#cloud-root[data-ready=true]", state="attached")
    page.wait_for_timeout(500)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "tunnel-cloud.png"), full_page=True)
    page.goto(server.url + "/admin/drift")
    page.set_input_files("#trajectory-file", files=[
        {"name": "walk.zip", "mimeType": "application/zip", "buffer": _walk_zip(6)}])  # fmt: skip
    page.fill("#trajectory-name", "corridor walk (screenshot)")
    page.click("#trajectory-upload-submit")
    row = page.locator("#trajectories-table tbody tr", has_text="screenshot")
    expect(row).to_contain_text("done", timeout=90_000)
    row.locator("a.trajectory-link").click()
    page.wait_for_selector("#trajectory-root[data-frame='0']", state="attached")
    page.wait_for_function("() => document.querySelector('#cdf-plot').naturalWidth > 300")
    page.click("#frame-next")
    page.click("#frame-next")
    page.wait_for_selector("#trajectory-root[data-frame='2']", state="attached")
    page.screenshot(path=str(SCREENSHOTS / "drift-correction.png"), full_page=True)
