"""The SCADA report and the event log in a real browser (issue 5 §5): an asset whose SCADA
state contradicts its photo is flagged, and turns so live when SCADA changes; the event log
lists events newest first, pages back, filters by type and appends new ones as they come."""

from __future__ import annotations

import os
import re
from typing import Any

import pytest
from playwright.sync_api import expect
from sqlalchemy import select

from models import Photo
from services import events
from tests.ui.test_alarms import SCREENSHOTS, no_on_delay, push, switch


def open_report(page: Any, live_server: Any, query: str = "") -> None:
    page.goto(live_server.url + "/admin/scada" + query)
    expect(page.locator("body")).to_have_attribute("data-scada", "ready")


def report_row(page: Any, asset_id: int) -> Any:
    return page.locator(f"#scada-table tr[data-asset-id='{asset_id}']")


def test_the_scada_report_flags_a_mismatch_and_follows_scada_live(live_server, signed_in):
    no_on_delay(live_server)
    with live_server.work() as session:
        agree = switch(session, site="Substation A", tag="Q1", seed=3)
        differ = switch(session, site="Substation A", tag="Q2", seed=4, scada="open")
        blind = switch(session, site="Substation B", tag="Q7", registered=False, scada="closed")
        photo_id = session.scalar(select(Photo.id).where(Photo.camera_id == agree.camera_id))
    page = signed_in("viewer")
    open_report(page, live_server)
    expect(page.locator("#scada-table tbody tr")).to_have_count(3)
    bad = report_row(page, differ.asset_id)
    expect(bad).to_have_class(re.compile(r"\bmismatch\b"))
    expect(bad.locator("td.verdict")).to_have_text("no — mismatch")
    expect(bad.locator("td.scada-state")).to_have_text("open")
    expect(bad.locator("td.inferred-state")).to_have_text("closed")
    good = report_row(page, agree.asset_id)
    expect(good).to_have_attribute("data-consistent", "true")
    expect(good.locator("td.verdict")).to_have_text("yes")
    expect(good.locator(f"td.photo a[href='/api/v1/photos/{photo_id}']")).to_have_count(1)
    unknown = report_row(page, blind.asset_id)
    expect(unknown).to_have_attribute("data-consistent", "null")
    expect(unknown.locator("td.verdict .badge")).to_have_attribute("title", "no usable photo")
    expect(page.locator("#scada-summary")).to_have_text("3 assets, 1 inconsistent")

    # SCADA changes its mind about Q1: the report re-reads itself, no reload.
    page.evaluate("window.__sameDocument = true")
    with live_server.work() as session:
        push(session, "Q1", "open")
    expect(good).to_have_class(re.compile(r"\bmismatch\b"))
    expect(page.locator("#scada-summary")).to_have_text("3 assets, 2 inconsistent")
    assert page.evaluate("window.__sameDocument") is True

    page.select_option("#scada-filters select[name=site_id]", label="Substation B")
    expect(page.locator("#scada-table tbody tr")).to_have_count(1)
    expect(report_row(page, blind.asset_id)).to_be_visible()
    assert f"site_id={blind.site_id}" in page.url
    assert page.console_errors == []


def open_log(page: Any, live_server: Any, query: str = "") -> None:
    page.goto(live_server.url + "/admin/events" + query)
    expect(page.locator("body")).to_have_attribute("data-events", "ready")


def shown_ids(page: Any) -> list[int]:
    return [
        int(i)
        for i in page.locator("#events-table tbody tr").evaluate_all(
            "rows => rows.map((r) => r.dataset.eventId)"
        )
    ]


def test_the_event_log_pages_back_filters_by_type_and_appends_live(live_server, signed_in):
    no_on_delay(live_server)
    with live_server.work() as session:
        switch(session, site="Substation A", tag="Q1", seed=3, scada="open")  # an alarm
        for n in range(60):
            events.publish(session, "photo.created", {"id": 1000 + n, "camera_id": 1})
        latest = events.latest_event_id(session)
    page = signed_in("operator")
    open_log(page, live_server)
    ids = shown_ids(page)
    assert len(ids) == 50 and ids == list(range(latest, latest - 50, -1))  # newest first
    page.click("#events-more")
    expect(page.locator("#events-table tbody tr")).to_have_count(latest)
    assert shown_ids(page) == list(range(latest, 0, -1))
    expect(page.locator("#events-more")).to_be_hidden()
    first = page.locator("#events-table tbody tr").last
    expect(first).to_have_attribute("data-type", "registration.updated")
    # Names and a readable line, not ids and raw JSON (issue 15 §3).
    expect(first.locator("summary")).to_contain_text(
        re.compile(r"^C1 \(Disconnector Q1\): registered \(\w+\), d_pnp \d+\.\d\d px, f = ")
    )

    # Only alarms: the one raised by the contradicting SCADA reading, found behind 60 photos.
    page.fill("input[name=types]", "alarm.*")
    page.click("#event-filters button[type=submit]")
    expect(page.locator("#events-table tbody tr")).to_have_count(1)
    row = page.locator("#events-table tbody tr").first
    expect(row).to_have_attribute("data-type", "alarm.raised")
    expect(row).to_contain_text("Alarm #1 raised: high · Disconnector Q1 · position mismatch")
    assert "types=alarm.*" in page.url.replace("%2A", "*")

    # Live: a new photo event is not an alarm; clearing the alarm is, and comes at the top.
    with live_server.work() as session:
        events.publish(session, "photo.created", {"id": 2000, "camera_id": 1})
        push(session, "Q1", "closed")
    expect(page.locator("#events-table tbody tr")).to_have_count(2)
    expect(page.locator("#events-table tbody tr").first).to_have_attribute(
        "data-type", "alarm.cleared"
    )
    page.fill("input[name=types]", "not a type!")
    page.click("#event-filters button[type=submit]")
    expect(page.locator("p.error[data-field=types]")).to_contain_text("event types")
    assert page.console_errors == []


@pytest.mark.skipif(os.environ.get("AVREG_SCREENSHOTS") != "1", reason="AVREG_SCREENSHOTS=1")
def test_screenshot_of_the_scada_report(live_server, signed_in):
    from services.demo.load import load_demo

    with live_server.work() as session:
        load_demo(
            session,
            storage=live_server.app.extensions["storage"],
            queue=live_server.app.extensions["jobs"],
            tunnel=False,
        )  # the photos' state inference runs as the unit of work commits (JOBS_URL=immediate)
    with live_server.work() as session:
        # One switch agrees with its photo, one contradicts it, one is travelling.
        push(session, "SS1.Q1", "closed")
        push(session, "SS1.Q2", "open")
        push(session, "SS1.Q3", "intermediate")
    page = signed_in("operator")
    open_report(page, live_server)
    page.wait_for_function(
        "[...document.querySelectorAll('img.thumb')].every((i) => i.complete && i.naturalWidth)"
    )
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "scada.png"))
