"""Set-up pages in a real browser (issue 5 §2): sites, assets with model keypoints (table
and CSV), cameras; errors shown beside the field and nothing half-saved."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
from sqlalchemy import select

from models import Asset, Camera, ModelKeypoint, Site


def _create_site(page, url: str, name: str = "North yard") -> None:
    page.goto(url + "/admin/sites")
    page.fill("#site-form input[name=name]", name)
    page.select_option("#site-form select[name=kind]", "substation")
    page.fill("#site-form input[name=timezone]", "Europe/Zagreb")
    page.click("#site-form button[type=submit]")
    page.wait_for_url(re.compile(r".*/admin/sites/\d+$"))


def test_an_operator_sets_up_a_site_asset_keypoints_and_camera(live_server, signed_in, tmp_path):
    page = signed_in("operator")
    url = live_server.url
    _create_site(page, url)
    assert page.locator("h1").inner_text().startswith("North yard")

    page.fill("#asset-form input[name=name]", "Q1")
    page.fill("#asset-form input[name=kind]", "disconnector")
    page.fill("#asset-form input[name=scada_tag]", "NY/Q1.Pos")
    page.click("#asset-form button[type=submit]")
    page.wait_for_url(re.compile(r".*/admin/assets/\d+$"))

    # Three rows typed into the table.
    for i, (name, x, y, z) in enumerate([("A1", 1, 2, 3), ("A2", 4.5, 5, 6), ("A3", -7, 8, 9.25)]):
        page.click("#mkp-add-row")
        row = page.locator("#mkp-table tbody tr").nth(i)
        row.locator("input[name=name]").fill(name)
        row.locator("input[name=x]").fill(str(x))
        row.locator("input[name=y]").fill(str(y))
        row.locator("input[name=z]").fill(str(z))
    page.click("#mkp-form button[type=submit]")
    page.wait_for_selector("text=Saved 3 model keypoints.")
    assert page.locator("#mkp-table tbody tr").count() == 3

    # A CSV import replaces them (semicolons, a header, a BOM).
    csv_file = tmp_path / "points.csv"
    csv_file.write_text("\ufeffname;x;y;z\nB1;0;0;0\nB2;1;0;0\nB3;0;1;0\nB4;0;0;1\n")
    page.set_input_files("#mkp-import input[type=file]", str(csv_file))
    page.click("#mkp-import button[type=submit]")
    page.wait_for_selector("text=Saved 4 model keypoints.")

    page.fill("#camera-form input[name=name]", "C1")
    page.select_option("#camera-form select[name=mode]", "thermal")
    page.fill("#camera-form input[name=width]", "640")
    page.fill("#camera-form input[name=height]", "512")
    page.click("#camera-form button[type=submit]")
    # A saved camera sends the operator on to its page (to place keypoints); waiting for
    # that, not for network idle, is what makes the row certain to be committed.
    page.wait_for_url(re.compile(r".*/admin/cameras/[0-9]+$"))

    with live_server.work() as session:
        site = session.scalar(select(Site).where(Site.name == "North yard"))
        assert site is not None and site.timezone == "Europe/Zagreb"
        asset = session.scalar(select(Asset).where(Asset.site_id == site.id))
        assert (asset.name, asset.kind, asset.scada_tag) == ("Q1", "disconnector", "NY/Q1.Pos")
        points = session.scalars(select(ModelKeypoint).where(ModelKeypoint.asset_id == asset.id))
        assert [(p.name, p.x, p.y, p.z) for p in points] == [
            ("B1", 0, 0, 0),
            ("B2", 1, 0, 0),
            ("B3", 0, 1, 0),
            ("B4", 0, 0, 1),
        ]
        camera = session.scalar(select(Camera).where(Camera.asset_id == asset.id))
        assert (camera.name, camera.mode, camera.width, camera.height) == (
            "C1",
            "thermal",
            640,
            512,
        )
    page.goto(url + "/admin/cameras")
    assert "C1" in page.locator("#cameras-table").inner_text()
    assert page.console_errors == []


def test_bad_input_is_shown_beside_the_field_and_nothing_is_saved(live_server, signed_in, tmp_path):
    page = signed_in("operator")
    url = live_server.url
    _create_site(page, url, "Dup")
    # The same name again: 409 from the service, shown on the name field.
    page.goto(url + "/admin/sites")
    page.fill("#site-form input[name=name]", "Dup")
    page.fill("#site-form input[name=timezone]", "Mars/Olympus")
    page.click("#site-form button[type=submit]")
    page.wait_for_selector("#site-form p.error[data-field=timezone]")
    assert "time zone" in page.locator("#site-form p.error[data-field=timezone]").inner_text()
    page.fill("#site-form input[name=timezone]", "UTC")
    page.click("#site-form button[type=submit]")
    page.wait_for_selector("#site-form p.error[data-field=name]")
    assert "exists" in page.locator("#site-form p.error[data-field=name]").inner_text()

    page.goto(url + "/admin/sites")
    page.click("text=Dup")
    page.fill("#asset-form input[name=name]", "Q9")
    page.click("#asset-form button[type=submit]")
    page.wait_for_url(re.compile(r".*/admin/assets/\d+$"))
    asset_url = page.url

    # A keypoint with a non-numeric coordinate: the row is named, nothing replaced.
    page.click("#mkp-add-row")
    row = page.locator("#mkp-table tbody tr").first
    row.locator("input[name=name]").fill("K1")
    row.locator("input[name=x]").fill("1")
    row.locator("input[name=y]").fill("two")
    row.locator("input[name=z]").fill("3")
    page.click("#mkp-form button[type=submit]")
    page.wait_for_selector("p.error[data-field='row 1.y']")
    # The typed rows survive the error so the user can fix them.
    assert page.locator("#mkp-table input[name=y]").first.input_value() == "two"

    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("name,x,y,z\nK1,1,2\nK1,1,2,3\n")
    page.set_input_files("#mkp-import input[type=file]", str(bad_csv))
    page.click("#mkp-import button[type=submit]")
    page.wait_for_selector("p.error[data-field='line 1']")

    page.goto(asset_url)
    page.fill("#camera-form input[name=name]", "Cam")
    page.fill("#camera-form input[name=width]", "-5")
    page.fill("#camera-form input[name=height]", "wide")
    page.click("#camera-form button[type=submit]")
    page.wait_for_selector("#camera-form p.error[data-field=width]")
    assert page.locator("#camera-form p.error[data-field=height]").count() == 1

    with live_server.work() as session:
        assert session.scalars(select(ModelKeypoint)).all() == []
        assert session.scalars(select(Camera)).all() == []
        assert len(session.scalars(select(Site)).all()) == 1
    assert page.console_errors == []


@pytest.mark.skipif(
    os.environ.get("AVREG_SCREENSHOTS") != "1", reason="AVREG_SCREENSHOTS=1 rewrites docs/"
)
def test_screenshots_of_the_set_up_pages(live_server, signed_in):
    from services.demo.load import load_demo

    with live_server.work() as session:
        load_demo(session, tunnel=False)
        asset_id = session.scalar(select(Asset.id).order_by(Asset.id))
    page = signed_in("admin")
    out = Path(__file__).resolve().parents[2] / "docs" / "screenshots"
    out.mkdir(parents=True, exist_ok=True)
    page.goto(live_server.url + f"/admin/assets/{asset_id}")
    page.screenshot(path=str(out / "asset.png"), full_page=False)
    page.goto(live_server.url + "/admin/cameras")
    page.screenshot(path=str(out / "cameras.png"), full_page=False)
