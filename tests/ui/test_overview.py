"""The overview wall in a real browser (issue 15 §1): a photo uploaded and a SCADA reading
pushed through the API while the page is open reach the camera wall and the asset board
over the event stream (no reload); a stale or unusable photo says why; the links lead to
the camera, the 3D view and the alarm; the alarm summary and the rate chart come from the
API; the dark theme follows the system, switches, is remembered, and every visible text
passes WCAG AA contrast in both themes."""

from __future__ import annotations

import base64
import datetime as dt
import io
import json
import os
import re
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect
from sqlalchemy import select

from app.extensions import db
from models import Asset, Camera, Photo
from tests.support.inference_rows import store_inference
from tests.ui.test_alarms import no_on_delay, push, switch

SCREENSHOTS = Path(__file__).resolve().parents[2] / "docs" / "screenshots"

# WCAG 2.x contrast of every visible text node against its effective background (the first
# ancestor with an opaque background colour), in the page as rendered. Large text (≥ 24 px,
# or ≥ 18.66 px bold) needs 3:1, the rest 4.5:1. Returns the failures.
CONTRAST_JS = r"""
() => {
  const parse = (c) => {
    const m = c.match(/rgba?\(([^)]+)\)/);
    if (!m) return null;
    const p = m[1].split(/[ ,\/]+/).filter(Boolean).map(Number);
    return { r: p[0], g: p[1], b: p[2], a: p.length > 3 ? p[3] : 1 };
  };
  const lum = (c) => {
    const f = (v) => {
      v /= 255;
      return v <= 0.03928 ? v / 12.92 : Math.pow((v + 0.055) / 1.055, 2.4);
    };
    return 0.2126 * f(c.r) + 0.7152 * f(c.g) + 0.0722 * f(c.b);
  };
  const blend = (top, bottom) => ({
    r: top.r * top.a + bottom.r * (1 - top.a), g: top.g * top.a + bottom.g * (1 - top.a),
    b: top.b * top.a + bottom.b * (1 - top.a), a: 1,
  });
  const background = (el) => {
    const layers = [];
    for (let n = el; n; n = n.parentElement) {
      const c = parse(getComputedStyle(n).backgroundColor);
      if (c && c.a > 0) { layers.push(c); if (c.a >= 1) break; }
    }
    let bg = { r: 255, g: 255, b: 255, a: 1 };
    if (layers.length && layers[layers.length - 1].a >= 1) bg = layers.pop();
    while (layers.length) bg = blend(layers.pop(), bg);
    return bg;
  };
  const failures = [];
  let checked = 0;
  const walker = document.createTreeWalker(document.body, NodeFilter.SHOW_TEXT);
  const seen = new Set();
  for (let t = walker.nextNode(); t; t = walker.nextNode()) {
    if (!t.textContent.trim()) continue;
    const el = t.parentElement;
    if (!el || seen.has(el)) continue;
    seen.add(el);
    if (el.closest("svg, script, style, template, option, datalist")) continue;
    const rect = el.getBoundingClientRect();
    const style = getComputedStyle(el);
    if (!rect.width || !rect.height || style.visibility === "hidden") continue;
    if (el.closest("[hidden]")) continue;
    if (parseFloat(style.opacity) === 0) continue;
    const fg = parse(style.color);
    const bg = background(el);
    const color = fg.a < 1 ? blend(fg, bg) : fg;
    const l1 = lum(color), l2 = lum(bg);
    const ratio = (Math.max(l1, l2) + 0.05) / (Math.min(l1, l2) + 0.05);
    const size = parseFloat(style.fontSize);
    const bold = parseInt(style.fontWeight, 10) >= 700;
    const large = size >= 24 || (bold && size >= 18.66);
    const need = large ? 3 : 4.5;
    checked += 1;
    if (ratio + 1e-6 < need) {
      failures.push({ text: t.textContent.trim().slice(0, 40), ratio: Math.round(ratio * 100) / 100,
                      need, color: style.color, tag: el.tagName, cls: el.className });
    }
  }
  return { checked, failures };
}
"""


def png_b64(seed: int, width: int, height: int) -> str:
    from PIL import Image

    img = Image.new("RGB", (width, height), (40 + seed * 20 % 200, 90, 140))
    out = io.BytesIO()
    img.save(out, format="PNG")
    return base64.b64encode(out.getvalue()).decode()


def scada_token(live_server: Any) -> str:
    from services.auth import create_token

    with live_server.work() as session:
        _, secret = create_token(session, name="scada-test", role="scada")
    return secret


def push_scada(live_server: Any, token: str, tag: str, state: str) -> None:
    """A reading through the API, as a SCADA gateway sends it."""
    request = urllib.request.Request(
        live_server.url + "/api/v1/scada/states",
        data=json.dumps([{"tag": tag, "state": state}]).encode(),
        headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"},
        method="POST",
    )
    with urllib.request.urlopen(request, timeout=10) as answer:  # noqa: S310 (loopback)
        assert answer.status == 200


UPLOAD_JS = """
async ({ camera, b64 }) => {
  const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
  const form = new FormData();
  form.append("file", new Blob([bytes], { type: "image/png" }), "wall.png");
  const photo = await window.avreg.api("POST", `cameras/${camera}/photos`, form);
  return photo.id;
}
"""


def wall_data(live_server: Any) -> Any:
    """Two sites: a registered switch whose photo agrees with SCADA, and a camera whose
    latest photo is stale and unusable."""
    no_on_delay(live_server)
    with live_server.work() as session:
        q1 = switch(session, site="Substation A", tag="Q1", seen="closed", scada="closed")
        q2 = switch(session, site="Substation B", tag="Q2", seen="closed", scada="closed", seed=5)
        camera = session.get(Camera, q2.camera_id)
        old = dt.datetime.now(dt.UTC) - dt.timedelta(hours=3)
        store_inference(session, camera, None, old, usable=False)
        # The photo rows behind the inferences get bytes, as an upload would have stored.
        storage = live_server.app.extensions["storage"]
        for i, photo in enumerate(session.scalars(select(Photo))):
            storage.put(photo.storage_key, base64.b64decode(png_b64(i, photo.width, photo.height)))
    return q1, q2


def open_overview(page: Any, live_server: Any) -> None:
    page.goto(live_server.url + "/admin/")
    expect(page.locator("body")).to_have_attribute("data-overview", "ready")


def test_the_wall_follows_photos_scada_and_alarms_live(live_server, signed_in):
    q1, q2 = wall_data(live_server)
    token = scada_token(live_server)
    page = signed_in("operator")
    open_overview(page, live_server)
    page.evaluate("window.__sameDocument = true")

    card1 = page.locator(f".ov-cam[data-camera-id='{q1.camera_id}']")
    card2 = page.locator(f".ov-cam[data-camera-id='{q2.camera_id}']")
    expect(card1).to_contain_text("C1")
    expect(card1.locator(".ov-dpnp")).to_have_text(re.compile(r"^d_pnp \d+\.\d\d px$"))
    expect(card1.locator(".badge.state")).to_have_text("closed")
    expect(card1).not_to_have_class(re.compile(r"\bstale\b"))
    # The stale, unusable photo is marked and says why.
    expect(card2).to_have_class(re.compile(r"\bstale\b"))
    expect(card2).to_have_class(re.compile(r"\bunusable\b"))
    expect(card2.locator(".ov-problem")).to_contain_text("stale: no photo for 180 min")
    expect(card2.locator(".ov-problem")).to_contain_text("unusable: too dark")
    # The unregistered camera C0 of each switch says so.
    expect(page.locator(".ov-cam", has_text="C0").first).to_contain_text("not registered")

    # A photo uploaded through the API lands on the wall by itself.
    with live_server.app.app_context():
        camera = db.session.get(Camera, q1.camera_id)
        width, height = camera.width, camera.height
    new_id = page.evaluate(UPLOAD_JS, {"camera": q1.camera_id, "b64": png_b64(1, width, height)})
    expect(card1).to_have_attribute("data-photo-id", str(new_id))
    img = card1.locator("img")
    expect(img).to_have_attribute("src", f"/api/v1/photos/{new_id}?max_side=320")
    expect(card1.locator(".ov-age")).to_have_text(re.compile(r"^\d+ s old$"))
    loaded = "(img) => img.complete && img.naturalWidth > 0"
    page.wait_for_function(loaded, arg=img.element_handle())

    # SCADA disagrees (pushed through the API): mismatch on the board, an alarm beside it,
    # counted in the summary; all without a reload.
    row = page.locator(f".ov-board-table tr[data-asset-id='{q1.asset_id}']")
    expect(row.locator(".ov-agree")).to_have_text("agree")
    push_scada(live_server, token, "Q1", "open")
    expect(row.locator(".ov-scada")).to_contain_text("open")
    expect(row.locator(".ov-agree")).to_have_text("MISMATCH")
    expect(row.locator(".ov-alarm .badge.prio")).to_have_text("high")
    expect(row.locator(".ov-alarm")).to_contain_text("position mismatch")
    high = page.locator(
        "#ov-alarm-table tr[data-priority=high] td[data-state=active_unacknowledged]"
    )
    expect(high).to_have_text("1")
    expect(page.locator("#ov-spark-rate polyline")).to_have_count(1)
    assert page.evaluate("window.__sameDocument") is True
    # Times carry the zone; UTC ISO on hover.
    when = row.locator(".ov-change time")
    expect(when).to_have_text(re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC$"))
    assert re.match(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?Z$", when.get_attribute("title"))
    # Health from the server's own facts.
    expect(page.locator("#ov-h-database")).to_contain_text("ok")
    expect(page.locator("#ov-h-storage")).to_contain_text("ok")
    expect(page.locator("#ov-h-scada")).to_contain_text("push")
    expect(page.locator("#ov-h-events")).to_contain_text("connected")

    # One click each: the alarm, the 3D view, the camera.
    alarm_link = row.locator(".ov-alarm a")
    href = alarm_link.get_attribute("href")
    alarm_id = int(href.rsplit("#alarm-", 1)[1])
    alarm_link.click()
    page.wait_for_url(re.compile(r"/admin/alarms\?"))
    expect(page.locator(f"tr.alarm[data-alarm-id='{alarm_id}']")).to_have_class(
        re.compile(r"\bfocus\b")
    )
    page.go_back()
    expect(page.locator("body")).to_have_attribute("data-overview", "ready")
    row.locator("a[data-go=scene]").click()
    page.wait_for_url(re.compile(rf"/admin/sites/{q1.site_id}/scene\?camera={q1.camera_id}$"))
    page.go_back()
    expect(page.locator("body")).to_have_attribute("data-overview", "ready")
    card1.locator("a.ov-thumb").click()
    page.wait_for_url(re.compile(rf"/admin/cameras/{q1.camera_id}$"))
    assert page.console_errors == []


def test_the_dark_theme_is_switchable_remembered_and_readable(live_server, new_page):
    from tests.ui.conftest import sign_in

    wall_data(live_server)
    with live_server.work() as session:
        push(session, "Q1", "open")  # an alarm on the board and in the summary
    # The system asks for dark: the page follows it.
    page = new_page(color_scheme="dark")
    sign_in(page, live_server.url, "operator")
    open_overview(page, live_server)
    html = page.locator("html")
    expect(html).to_have_attribute("data-theme", "dark")
    report = page.evaluate(CONTRAST_JS)
    assert report["checked"] > 40, report
    assert report["failures"] == [], report["failures"]
    bg = page.evaluate("getComputedStyle(document.body).backgroundColor")
    assert bg == "rgb(13, 17, 23)"

    # Switched to light, remembered across pages and reloads.
    page.click("#theme-toggle")
    expect(html).to_have_attribute("data-theme", "light")
    expect(page.locator("#theme-toggle")).to_have_attribute("aria-pressed", "false")
    page.reload()
    expect(page.locator("body")).to_have_attribute("data-overview", "ready")
    expect(html).to_have_attribute("data-theme", "light")
    report = page.evaluate(CONTRAST_JS)
    assert report["failures"] == [], report["failures"]
    page.click("#theme-toggle")
    expect(html).to_have_attribute("data-theme", "dark")
    for path in ("/admin/alarms", "/admin/events", "/admin/sites"):
        page.goto(live_server.url + path)
        expect(html).to_have_attribute("data-theme", "dark")
        page.wait_for_timeout(300)
        report = page.evaluate(CONTRAST_JS)
        assert report["failures"] == [], (path, report["failures"])
    assert page.console_errors == []


def test_favicon_and_no_foreign_requests(live_server, signed_in):
    wall_data(live_server)
    page = signed_in("viewer")
    hosts: list[str] = []
    statuses: dict[str, int] = {}
    page.on("request", lambda r: hosts.append(r.url.split("/")[2]))
    page.on("response", lambda r: statuses.__setitem__(r.url, r.status))
    open_overview(page, live_server)
    expect(page.locator("link[rel=icon]")).to_have_attribute("href", "/favicon.ico")
    answer = page.evaluate(
        "fetch('/favicon.ico').then(async (r) => [r.status, r.headers.get('content-type')])"
    )
    assert answer[0] == 200 and answer[1].startswith("image/svg+xml")
    own = live_server.url.split("/")[2]
    assert set(hosts) == {own}, hosts
    assert not [u for u, s in statuses.items() if s >= 400], statuses
    assert page.console_errors == []


@pytest.mark.skipif(os.environ.get("AVREG_SCREENSHOTS") != "1", reason="AVREG_SCREENSHOTS=1")
def test_screenshot_of_the_overview(live_server, new_page):
    """The demo substation (paper 001's T1–T3, C1–C5) in Paris time, one switch's SCADA
    reading contradicting its photo (an alarm), in both themes at 1920×1080."""
    from services.demo.load import load_demo
    from tests.ui.conftest import sign_in

    no_on_delay(live_server)
    with live_server.work() as session:
        load_demo(
            session,
            storage=live_server.app.extensions["storage"],
            tunnel=False,
            timezone="Europe/Paris",
        )
        tags = sorted(session.scalars(select(Asset.scada_tag).where(Asset.scada_tag.is_not(None))))
        for tag in tags:
            push(session, tag, "closed")
        push(session, tags[0], "open")
    for scheme in ("light", "dark"):
        page = new_page(color_scheme=scheme, viewport={"width": 1920, "height": 1080})
        sign_in(page, live_server.url, "operator")
        open_overview(page, live_server)
        page.wait_for_function(
            "() => [...document.querySelectorAll('#ov-wall img')].every((i) => i.complete)"
        )
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        name = "overview.png" if scheme == "light" else "overview-dark.png"
        page.screenshot(path=str(SCREENSHOTS / name))
    assert page.console_errors == []
