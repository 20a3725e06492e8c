"""The alarm console in a real browser (issue 5 §5): an alarm raised on the server travels
through the real event stream into the open page, the banner and the horn follow it, the
operator acknowledges it with a comment that lands in the journal, shelves, filters, and
teleports to the camera that sees the asset; a viewer sees but cannot act."""

from __future__ import annotations

import datetime as dt
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect
from sqlalchemy import select

from app.extensions import db
from models import Alarm, Camera, Site
from services import alarms, catalog, registration
from services.scada.ingest import ingest_batch
from tests.support.inference_rows import store_inference
from tests.support.scenes import disconnector_scene

SCREENSHOTS = Path(__file__).resolve().parents[2] / "docs" / "screenshots"


@dataclass(frozen=True)
class Switch:
    site_id: int
    asset_id: int
    camera_id: int | None  # the registered camera (teleport's target)
    tag: str


def no_on_delay(live_server: Any) -> None:
    """Mismatches alarm at once (no travel time), shelving up to an hour."""
    alarms.attach_settings(
        db.engine(live_server.app),
        alarms.AlarmSettings(on_delay_s=0.0, shelve_max_min=60.0, image_stale_s=3600.0),
    )


def switch(
    session: Any,
    *,
    site: str,
    tag: str,
    seen: str | None = "closed",
    scada: str | None = "closed",
    registered: bool = True,
    seed: int = 3,
) -> Switch:
    """A disconnector with a SCADA tag; with `registered`, an unregistered camera C0 and a
    registered camera C1 whose latest photo shows `seen`; SCADA reports `scada`."""
    site_row = session.scalar(select(Site).where(Site.name == site))
    if site_row is None:
        site_row = catalog.create_site(session, name=site, kind="substation")
    asset = catalog.create_asset(
        session, site_row.id, name=f"Disconnector {tag}", kind="disconnector", scada_tag=tag
    )
    camera_id = None
    if registered:
        scene = disconnector_scene(seed=seed, focal_scale=1.8)
        catalog.replace_model_keypoints(
            session,
            asset.id,
            [(n, *map(float, p)) for n, p in zip(scene.names, scene.points_world, strict=True)],
        )
        catalog.create_camera(
            session, asset.id, name="C0", mode="thermal", width=scene.width, height=scene.height
        )
        camera = catalog.create_camera(
            session, asset.id, name="C1", mode="color", width=scene.width, height=scene.height
        )
        catalog.replace_keypoints(
            session,
            camera.id,
            [
                (n, float(q[0]), float(q[1]))
                for n, q in zip(scene.names, scene.points_image, strict=True)
            ],
            max_keypoints=1000,
        )
        registration.calibrate_camera(
            session, camera.id, registration.CalibrationRequest(), created_by="test"
        )
        camera_id = camera.id
        if seen is not None:
            captured = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=2)
            store_inference(session, session.get(Camera, camera.id), seen, captured)
    if scada is not None:
        push(session, tag, scada)
    return Switch(site_row.id, asset.id, camera_id, tag)


def push(session: Any, tag: str, state: str, **extra: Any) -> None:
    """A SCADA reading as the push endpoint stores it; alarms are evaluated with it."""
    result = ingest_batch(session, [{"tag": tag, "state": state, **extra}], source="push")
    assert not result.problems, result.problems


def alarm_of(live_server: Any, asset_id: int) -> Alarm:
    with live_server.work() as session:
        alarm = session.scalar(
            select(Alarm).where(Alarm.asset_id == asset_id).order_by(Alarm.id.desc())
        )
        assert alarm is not None
        session.expunge(alarm)
        return alarm


def open_console(page: Any, live_server: Any, query: str = "") -> None:
    page.goto(live_server.url + "/admin/alarms" + query)
    expect(page.locator("body")).to_have_attribute("data-console", "ready")


def row(page: Any, alarm_id: int) -> Any:
    return page.locator(f"tr.alarm[data-alarm-id='{alarm_id}']")


def detail(page: Any, alarm_id: int) -> Any:
    return page.locator(f"tr.alarm-detail[data-alarm-id='{alarm_id}']")


def banner(page: Any) -> Any:
    return page.locator("#alarm-banner .count")


def test_an_alarm_arrives_live_sounds_and_is_acknowledged_with_a_comment(live_server, signed_in):
    no_on_delay(live_server)
    with live_server.work() as session:
        q1 = switch(session, site="Substation A", tag="Q1")
    page = signed_in("operator")
    open_console(page, live_server)
    expect(banner(page)).to_have_text("0")
    expect(page.locator("body")).to_have_attribute("data-horn", "silent")
    assert page.locator("tr.alarm").count() == 0
    page.evaluate("window.__sameDocument = true")

    # SCADA says open, the photo shows closed: the service raises the alarm and publishes it;
    # the page hears of it only through the event stream.
    with live_server.work() as session:
        push(session, "Q1", "open")
    alarm = alarm_of(live_server, q1.asset_id)
    tr = row(page, alarm.id)
    expect(tr).to_be_visible()
    expect(tr).to_contain_text("Disconnector Q1")
    expect(tr).to_contain_text("position mismatch")
    expect(tr).to_contain_text("SCADA reports open, the photo shows closed")
    expect(tr.locator("td.states")).to_contain_text("unacknowledged")
    expect(tr.locator(".badge.prio")).to_have_text("high")
    expect(banner(page)).to_have_text("1")
    expect(page.locator("#alarm-banner")).to_have_class(re.compile(r"\bhot\b"))
    expect(page.locator("body")).to_have_attribute("data-horn", "sounding")
    expect(page.locator("body")).to_have_attribute("data-horn-beeps", re.compile(r"^[1-9]"))
    # Paper 001's alarm dialog pops up with it.
    dialog = page.locator(f".alarm-dialog[data-alarm-id='{alarm.id}']")
    expect(dialog).to_contain_text("Disconnector Q1")
    expect(dialog.locator("button", has_text="Teleport")).to_be_visible()

    # The journal, then acknowledge with a comment.
    tr.locator("[data-action=toggle]").click()
    journal = detail(page, alarm.id).locator("table.journal tbody tr")
    expect(journal).to_have_count(1)
    expect(journal.first).to_contain_text("raised")
    expect(journal.first).to_contain_text("system")
    actions = detail(page, alarm.id).locator("form.alarm-actions")
    expect(actions.locator("[data-action=confirm]")).to_be_hidden()  # needs the ack first
    actions.locator("textarea[name=comment]").fill("crew on the way")
    actions.locator("[data-action=acknowledge]").click()
    entry = detail(page, alarm.id).locator("table.journal tbody tr[data-action=acknowledged]")
    expect(entry).to_contain_text("operator")
    expect(entry).to_contain_text("crew on the way")
    expect(tr.locator("td.states")).to_contain_text("acknowledged")
    expect(tr.locator("td.states")).not_to_contain_text("unacknowledged")
    expect(banner(page)).to_have_text("0")
    expect(page.locator("body")).to_have_attribute("data-horn", "silent")
    expect(dialog).to_have_count(0)
    expect(actions.locator("[data-action=acknowledge]")).to_be_hidden()
    assert page.evaluate("window.__sameDocument") is True  # no reload on the way
    stored = alarm_of(live_server, q1.asset_id)
    assert stored.acknowledged and stored.acknowledged_by == "operator"

    # Confirm is offered now, and the SCADA side agreeing again clears the alarm live.
    actions.locator("[data-action=confirm]").click()
    expect(detail(page, alarm.id).locator("tr[data-action=confirmed]")).to_contain_text("operator")
    with live_server.work() as session:
        push(session, "Q1", "closed")
    expect(tr.locator("td.states")).to_contain_text("cleared")
    expect(detail(page, alarm.id).locator("tr[data-action=cleared]")).to_have_count(1)
    assert page.console_errors == []


def test_mute_is_remembered_and_shelving_silences_until_unshelved(live_server, signed_in):
    no_on_delay(live_server)
    with live_server.work() as session:
        q1 = switch(session, site="Substation A", tag="Q1")
    page = signed_in("operator")
    open_console(page, live_server)
    page.click("#horn-mute")
    expect(page.locator("#horn-mute")).to_have_attribute("aria-pressed", "true")
    with live_server.work() as session:
        push(session, "Q1", "open")
    alarm = alarm_of(live_server, q1.asset_id)
    expect(row(page, alarm.id)).to_be_visible()
    expect(banner(page)).to_have_text("1")
    expect(page.locator("body")).to_have_attribute("data-horn", "muted")
    page.reload()  # the choice stays with this browser
    expect(page.locator("body")).to_have_attribute("data-console", "ready")
    expect(page.locator("body")).to_have_attribute("data-horn", "muted")
    page.click("#horn-mute")
    expect(page.locator("body")).to_have_attribute("data-horn", "sounding")

    row(page, alarm.id).locator("[data-action=toggle]").click()
    actions = detail(page, alarm.id).locator("form.alarm-actions")
    actions.locator("input[name=minutes]").fill("61")
    actions.locator("[data-action=shelve]").click()
    error = actions.locator("p.error[data-field=minutes]")
    expect(error).to_contain_text("at most 60")
    actions.locator("input[name=minutes]").fill("15")
    actions.locator("textarea[name=comment]").fill("maintenance on Q1")
    actions.locator("[data-action=shelve]").click()
    expect(error).to_be_hidden()
    expect(row(page, alarm.id).locator("td.states")).to_contain_text("shelved until")
    shelved = detail(page, alarm.id).locator("tr[data-action=shelved]")
    expect(shelved).to_contain_text("maintenance on Q1")
    expect(banner(page)).to_have_text("0")  # a shelved alarm waits for no one
    expect(page.locator("body")).to_have_attribute("data-horn", "silent")
    stored = alarm_of(live_server, q1.asset_id)
    assert stored.shelved_until is not None and not stored.acknowledged
    # Shelved alarms are a filter of their own.
    page.select_option("select[name=state]", "shelved")
    # the table is re-read: the row on screen until then is the one about to be replaced
    expect(page.locator("#alarms-table")).to_have_attribute("aria-busy", "false")
    expect(row(page, alarm.id)).to_be_visible()
    assert "state=shelved" in page.url
    row(page, alarm.id).locator("[data-action=toggle]").click()
    detail(page, alarm.id).locator("[data-action=unshelve]").click()
    expect(banner(page)).to_have_text("1")
    expect(page.locator("body")).to_have_attribute("data-horn", "sounding")
    assert page.console_errors == []


def test_filters_narrow_the_list_and_live_alarms_respect_them(live_server, signed_in):
    no_on_delay(live_server)
    with live_server.work() as session:
        q1 = switch(session, site="Substation A", tag="Q1", scada="open")  # high, site A
        q7 = switch(session, site="Substation B", tag="Q7", registered=False, scada=None)
        push(session, "Q7", "closed", quality="bad")  # scada_quality_bad: medium, site B
    a1, a7 = alarm_of(live_server, q1.asset_id), alarm_of(live_server, q7.asset_id)
    assert (a1.priority, a7.priority) == ("high", "medium")
    page = signed_in("operator")
    open_console(page, live_server)
    expect(page.locator("tr.alarm")).to_have_count(2)
    expect(page.locator("tr.alarm").first).to_have_attribute("data-alarm-id", str(a7.id))

    page.check("input[name=priority][value=medium]")
    expect(page.locator("tr.alarm")).to_have_count(1)
    expect(row(page, a7.id)).to_be_visible()
    page.uncheck("input[name=priority][value=medium]")
    page.select_option("select[name=site_id]", label="Substation A")
    expect(page.locator("tr.alarm")).to_have_count(1)
    expect(row(page, a1.id)).to_be_visible()
    assert f"site_id={q1.site_id}" in page.url
    page.reload()  # the filters are in the address
    expect(page.locator("body")).to_have_attribute("data-console", "ready")
    expect(page.locator("select[name=site_id]")).to_have_value(str(q1.site_id))
    expect(page.locator("tr.alarm")).to_have_count(1)

    # A new alarm on the other site arrives but is filtered out of the table.
    with live_server.work() as session:
        q8 = switch(session, site="Substation B", tag="Q8", registered=False, scada=None)
        push(session, "Q8", "bad")
    a8 = alarm_of(live_server, q8.asset_id)
    expect(page.locator(f".alarm-dialog[data-alarm-id='{a8.id}']")).to_be_visible()
    expect(banner(page)).to_have_text("3")
    assert row(page, a8.id).count() == 0

    page.click("#alarm-filters-reset")
    expect(page.locator("tr.alarm")).to_have_count(3)
    page.select_option("select[name=state]", "acknowledged")
    expect(page.locator("#alarms-empty")).to_be_visible()
    expect(page.locator("tr.alarm")).to_have_count(0)
    page.select_option("select[name=state]", "all")
    expect(page.locator("tr.alarm")).to_have_count(3)
    # A time window ending before the alarms were raised (in the browser's time zone).
    page.fill("input[name=until]", "2020-01-01T00:00:00")
    page.locator("input[name=until]").dispatch_event("change")
    expect(page.locator("tr.alarm")).to_have_count(0)
    page.fill("input[name=since]", "2021-01-01T00:00:00")
    page.locator("input[name=since]").dispatch_event("change")
    expect(page.locator("p.error[data-field=until]")).to_contain_text("until must not be before")
    page.fill("input[name=until]", "")
    page.locator("input[name=until]").dispatch_event("change")
    expect(page.locator("tr.alarm")).to_have_count(3)
    assert page.console_errors == []


def test_a_viewer_sees_alarms_but_cannot_act(live_server, signed_in):
    no_on_delay(live_server)
    with live_server.work() as session:
        q1 = switch(session, site="Substation A", tag="Q1", scada="open")
    alarm = alarm_of(live_server, q1.asset_id)
    page = signed_in("viewer")
    open_console(page, live_server)
    tr = row(page, alarm.id)
    expect(tr).to_be_visible()
    expect(tr.locator("[data-action=teleport]")).to_be_visible()
    assert tr.locator("[data-action=quick-ack]").count() == 0
    tr.locator("[data-action=toggle]").click()
    expect(detail(page, alarm.id).locator("table.journal tbody tr")).to_have_count(1)
    assert detail(page, alarm.id).locator("form.alarm-actions").count() == 0
    expect(page.locator("body")).to_have_attribute("data-horn", "sounding")
    status = page.evaluate(
        """async (id) => {
            const token = document.querySelector('meta[name="csrf-token"]').content;
            const r = await fetch(`/api/v1/alarms/${id}/acknowledge`, {method: "POST",
                headers: {"Content-Type": "application/json", "X-CSRFToken": token},
                body: JSON.stringify({comment: "not mine to ack"})});
            return r.status;
        }""",
        alarm.id,
    )
    assert status == 403
    assert not alarm_of(live_server, q1.asset_id).acknowledged
    assert page.console_errors == []


def test_teleport_opens_the_3d_view_at_the_camera_that_sees_the_asset(live_server, signed_in):
    no_on_delay(live_server)
    with live_server.work() as session:
        switch(session, site="Substation A", tag="Q1", seed=4)
        q2 = switch(session, site="Substation A", tag="Q2", scada="open", seed=5)
        q7 = switch(session, site="Substation A", tag="Q7", registered=False, scada="bad")
    alarm, orphan = alarm_of(live_server, q2.asset_id), alarm_of(live_server, q7.asset_id)
    page = signed_in("operator")
    open_console(page, live_server)
    # No registered camera sees Q7: the page says so and stays.
    row(page, orphan.id).locator("[data-action=teleport]").click()
    expect(page.locator("#toast")).to_contain_text("no camera with a registration")
    assert page.console_errors == []
    row(page, alarm.id).locator("[data-action=teleport]").click()
    # C1, the registered one of Q2's two cameras (C0 has no registration).
    expected = f"{live_server.url}/admin/sites/{q2.site_id}/scene?camera={q2.camera_id}"
    page.wait_for_url(expected)
    assert page.url == expected


@pytest.mark.skipif(os.environ.get("AVREG_SCREENSHOTS") != "1", reason="AVREG_SCREENSHOTS=1")
def test_screenshot_of_the_console(live_server, signed_in):
    no_on_delay(live_server)
    with live_server.work() as session:
        switch(session, site="Substation A", tag="Q1", seed=3, scada="open")
        q2 = switch(session, site="Substation A", tag="Q2", seed=4)
        switch(session, site="Substation B", tag="Q7", registered=False, scada=None)
        push(session, "Q7", "closed", quality="bad")
    page = signed_in("operator")
    open_console(page, live_server)
    with live_server.work() as session:
        push(session, "Q2", "open")
    alarm = alarm_of(live_server, q2.asset_id)
    expect(row(page, alarm.id)).to_be_visible()
    first = page.locator("tr.alarm").last
    first.locator("[data-action=toggle]").click()
    first_id = first.get_attribute("data-alarm-id")
    actions = detail(page, int(first_id or 0)).locator("form.alarm-actions")
    actions.locator("textarea[name=comment]").fill("crew on the way")
    actions.locator("[data-action=acknowledge]").click()
    expect(detail(page, int(first_id or 0)).locator("tr[data-action=acknowledged]")).to_be_visible()
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "alarms.png"))


def test_alarm_toasts_are_grouped_and_keep_the_table_visible(live_server, signed_in):
    """Issue 15 §3: four alarms at once show the two newest as dialogs and one line for the
    rest, and the table is not under them."""
    no_on_delay(live_server)
    with live_server.work() as session:
        for i in range(4):
            switch(session, site="Substation A", tag=f"G{i}", registered=False, scada=None)
    page = signed_in("operator")
    open_console(page, live_server)
    with live_server.work() as session:
        for i in range(4):
            push(session, f"G{i}", "bad")
    expect(page.locator("tr.alarm")).to_have_count(4)
    expect(page.locator(".alarm-dialog:visible")).to_have_count(2)
    more = page.locator(".alarm-dialog-more")
    expect(more).to_contain_text("+2 more alarms waiting")
    table = page.locator("#alarms-table").bounding_box()
    dialogs = page.locator("#alarm-dialogs").bounding_box()
    assert table["x"] + table["width"] <= dialogs["x"] + 1.0, (table, dialogs)
    # Dismissing one shows the next; "Dismiss all" clears them, the alarms stay.
    page.locator(".alarm-dialog:visible [data-action=dialog-dismiss]").first.click()
    expect(page.locator(".alarm-dialog:visible")).to_have_count(2)
    expect(more).to_contain_text("+1 more alarm waiting")
    more.locator("[data-action=dialog-dismiss-all]").click()
    expect(page.locator(".alarm-dialog")).to_have_count(0)
    expect(page.locator(".alarm-dialog-more")).to_have_count(0)
    expect(page.locator("tr.alarm")).to_have_count(4)
    assert page.console_errors == []
