"""Issue 16 §2 in a real browser: the 360° tour viewer. A tour of three rendered rig
captures (the jobs run in-process); the page shows the panorama on a three.js sphere, a drag
turns the view, the next button, the chainage strip and the hotspot in the view hop between
stations, and "Mark anomaly" + a click pins an annotation on the fitted tunnel. The tunnel
page links the tour. No page may ask another host for anything."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect
from sqlalchemy import select

from app.extensions import db
from models import Annotation
from services.inspection import tours
from tests.support.tours import tour_site
from tests.ui.conftest import LiveServer, _migrated_app, create_users, serve

SCREENSHOTS = Path(__file__).resolve().parents[2] / "docs" / "screenshots"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Any:
    app = _migrated_app(tmp_path_factory.mktemp("tour-ui"))
    create_users(app)
    srv, thread, url = serve(app)
    live = LiveServer(app=app, url=url)
    big = os.environ.get("AVREG_SCREENSHOTS") == "1"
    with live.work() as session:
        ids = tour_site(session, app.extensions["storage"], stations=(80.0, 81.0, 82.0),
                        width=640 if big else 160, height=512 if big else 128)  # fmt: skip
        tour = tours.create_tour(
            session, app.extensions["jobs"], ids["site_id"], capture_ids=ids["capture_ids"],
            width=4096 if big else 1024, name="Outflow tunnel walk",
        )  # fmt: skip
        live.site_id, live.tour_id = ids["site_id"], tour.id  # type: ignore[attr-defined]
    try:
        yield live
    finally:
        srv.shutdown()
        thread.join(timeout=5)
        db.dispose(app)


pytestmark = pytest.mark.usefixtures("patient_expect")  # fixtures in tests/ui/conftest.py


def _open(page: Any, server: Any) -> None:
    page.goto(f"{server.url}/admin/tours/{server.tour_id}")
    expect(page.locator("#tour-root")).to_have_attribute("data-loaded-index", "0")
    expect(page.locator("#tour-root")).to_have_attribute("data-loaded-level", "0")
    # the smallest level (512 wide) was shown first, then the full 1024 over it
    levels = page.evaluate("window.avregTour.tour.stations[0].levels.map((l) => l.width)")
    assert levels == ([4096, 2048, 512] if os.environ.get("AVREG_SCREENSHOTS") == "1"
                      else [1024, 512])  # fmt: skip
    assert page.evaluate("window.avregTour.loads") == [len(levels) - 1, 0]


def test_the_tunnel_page_links_the_tour(server, page_as):
    page = page_as("viewer")
    page.goto(f"{server.url}/admin/sites/{server.site_id}/tunnel")
    link = page.locator(f"#tours-table tr[data-tour-id='{server.tour_id}'] a.tour-link")
    expect(link).to_have_text("Outflow tunnel walk")
    link.click()
    page.wait_for_url(f"**/admin/tours/{server.tour_id}")
    expect(page.locator("#tour-root")).to_have_attribute("data-loaded-index", "0")
    expect(page.locator("#mark-toggle")).to_have_count(0)  # viewers do not mark
    assert page.console_errors == []


def test_look_and_hop(server, page_as):
    page = page_as("operator")
    _open(page, server)
    expect(page.locator("#station-label")).to_contain_text("Station 1 of 3")
    box = page.locator("#tour-canvas").bounding_box()
    lon0 = page.evaluate("window.avregTour.lon")
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx + 120, cy + 40, steps=6)
    page.mouse.up()
    fov = page.evaluate("window.avregTour.fov")
    turned = page.evaluate("window.avregTour.lon") - lon0
    assert turned == pytest.approx(120 * fov / box["height"], rel=0.05)
    assert page.evaluate("window.avregTour.lat") > 0  # dragged down: looks up

    page.click("#next-station")
    expect(page.locator("#tour-root")).to_have_attribute("data-loaded-index", "1")
    expect(page.locator("#station-label")).to_contain_text("Station 2 of 3")
    expect(page.locator("#chainage-strip button[data-index='1']")).to_have_class("on")
    # the strip places the stations by chainage (1 m apart: 0 %, 50 %, 100 %)
    lefts = page.evaluate(
        "[...document.querySelectorAll('#chainage-strip button')].map((b) => b.style.left)"
    )
    assert [float(v.rstrip("%")) for v in lefts] == pytest.approx([0, 50, 100], abs=5)

    page.click("#chainage-strip button[data-index='2']")
    expect(page.locator("#tour-root")).to_have_attribute("data-loaded-index", "2")
    expect(page.locator("#next-station")).to_be_disabled()

    # the hotspot to the previous station, clicked where the view shows it
    page.evaluate("() => { const s = window.avregTour; s.look(s.lon + 180, -5); }")
    spot = page.evaluate("window.avregTour.hotspotOnScreen('previous')")
    assert spot is not None
    page.mouse.click(spot["x"], spot["y"])
    expect(page.locator("#tour-root")).to_have_attribute("data-loaded-index", "1")
    assert page.console_errors == []


def test_mark_anomaly_pins_an_annotation_on_the_fitted_tunnel(server, page_as):
    page = page_as("operator")
    _open(page, server)
    page.fill("#mark-label", "wet spot")
    page.click("#mark-toggle")
    expect(page.locator("#mark-toggle")).to_have_attribute("aria-pressed", "true")
    page.evaluate("() => { const s = window.avregTour; s.look(s.lon + 90, 10); }")
    box = page.locator("#tour-canvas").bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    expect(page.locator("#last-mark")).to_be_visible()
    with server.work() as session:
        rows = list(session.scalars(select(Annotation).where(Annotation.label == "wet spot")))
    assert len(rows) == 1
    a = rows[0]
    assert a.surface == "cylinder" and a.surface_detail["tour_id"] == server.tour_id
    assert a.surface_detail["station"] == 0 and "source" in a.surface_detail
    assert 2.5 < a.distance < 4.5  # the 3.5 m lining, from a rig near the axis
    expect(page.locator("#tour-root")).to_have_attribute("data-pins", "1")
    # the same pin is there after a reload (the site's annotations, drawn on the sphere)
    page.reload()
    expect(page.locator("#tour-root")).to_have_attribute("data-pins", "1")
    assert page.console_errors == []


@pytest.mark.skipif(os.environ.get("AVREG_SCREENSHOTS") != "1", reason="AVREG_SCREENSHOTS=1")
def test_screenshot(server, page_as):
    page = page_as("operator")
    _open(page, server)
    page.click("#mark-toggle")
    page.evaluate("() => { const s = window.avregTour; s.look(s.lon + 70, 15); }")
    box = page.locator("#tour-canvas").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.45, box["y"] + box["height"] * 0.45)
    expect(page.locator("#last-mark")).to_be_visible()
    page.evaluate("() => { const s = window.avregTour; s.look(s.lon - 30, 22); }")
    page.wait_for_timeout(300)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.locator("main").screenshot(path=str(SCREENSHOTS / "tour-viewer.png"))
