"""The camera page in a real browser (issue 5 §3): an operator registers a camera from clicks
on its photo. The scene has a known true camera, so where to click (the model keypoints
projected through it) and what the calibration must find (its focal length) are known."""

from __future__ import annotations

import datetime as dt
import io
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image, ImageDraw
from playwright.sync_api import expect

WIDTH, HEIGHT = 1024, 768
TRUE_F = 1.6  # focal length scale: fx = fy = 1.6 · 768 px
# A disconnector-like frame: two posts, a back row and the blade's middle (world metres, z up).
MODEL = [
    ("L-base", 0.0, 0.0, 0.0),
    ("L-top", 0.0, 0.0, 3.0),
    ("R-base", 4.0, 0.0, 0.0),
    ("R-top", 4.0, 0.0, 3.0),
    ("L-back-base", 0.0, 1.5, 0.0),
    ("L-back-top", 0.0, 1.5, 3.5),
    ("R-back-top", 4.0, 1.5, 3.5),
    ("blade-mid", 2.0, 0.7, 5.0),
]
NAMES = [m[0] for m in MODEL]


def _true_camera() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K, R_cam_from_world, t_cam_from_world of an OpenCV camera looking at the frame."""
    target = np.array([2.0, 0.75, 2.2])
    az = math.radians(-62.0)
    eye = target + np.array([13.0 * math.cos(az), 13.0 * math.sin(az), 2.5])
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    f = TRUE_F * HEIGHT
    K = np.array([[f, 0, WIDTH / 2], [0, f, HEIGHT / 2], [0, 0, 1.0]])
    return K, R, -R @ eye


def projected() -> dict[str, tuple[float, float]]:
    """Image pixels (origin at the top-left pixel corner) of every model keypoint."""
    K, R, t = _true_camera()
    X = np.array([m[1:] for m in MODEL])
    cam = X @ R.T + t
    uv = cam[:, :2] / cam[:, 2:] * K[0, 0] + K[:2, 2]
    return {n: (float(u), float(v)) for n, (u, v) in zip(NAMES, uv, strict=True)}


TRUTH = projected()


def test_the_scene_is_usable():
    pts = np.array(list(TRUTH.values()))
    assert np.all(pts > 40) and np.all(pts[:, 0] < WIDTH - 40) and np.all(pts[:, 1] < HEIGHT - 40)
    gaps = [np.linalg.norm(a - b) for i, a in enumerate(pts) for b in pts[i + 1 :]]
    assert min(gaps) > 40  # markers never overlap, so every click lands on the photo


def photo_bytes(seed: int, *, dots: bool = True) -> bytes:
    """A synthetic photo: sky, ground, the frame's members, a dot on every keypoint."""
    img = Image.new("RGB", (WIDTH, HEIGHT))
    draw = ImageDraw.Draw(img)
    for row in range(HEIGHT):
        sky = row < HEIGHT * 0.55
        shade = int(150 + 60 * row / HEIGHT) if sky else int(90 + 40 * row / HEIGHT)
        colour = (shade - 40, shade - 10, shade + 30) if sky else (shade - 20, shade, shade - 40)
        draw.line([(0, row), (WIDTH, row)], fill=colour)
    for a, b in [
        ("L-base", "L-top"),
        ("R-base", "R-top"),
        ("L-back-base", "L-back-top"),
        ("L-top", "blade-mid"),
        ("blade-mid", "R-top"),
        ("L-back-top", "R-back-top"),
        ("L-top", "L-back-top"),
        ("L-base", "R-base"),
        ("L-base", "L-back-base"),
    ]:
        draw.line([TRUTH[a], TRUTH[b]], fill=(60 + 20 * seed, 60, 70), width=5)
    if dots:
        for u, v in TRUTH.values():
            draw.ellipse([u - 4, v - 4, u + 4, v + 4], fill=(230, 230, 230))
    out = io.BytesIO()
    img.save(out, format="PNG")
    return out.getvalue()


@dataclass
class Scene:
    camera_id: int
    asset_id: int
    photo_ids: list[int]


def build_scene(
    live_server: Any,
    *,
    photos: int = 2,
    keypoints: list[tuple[str, float, float]] | None = None,
    calibrated: bool = False,
) -> Scene:
    from services import catalog
    from services.photos.ingest import ingest_photo
    from services.registration import CalibrationRequest, calibrate_camera

    storage = live_server.app.extensions["storage"]
    with live_server.work() as session:
        site = catalog.create_site(session, name="Riverside 400 kV", kind="substation")
        asset = catalog.create_asset(
            session, site.id, name="Q12 disconnector", kind="disconnector", scada_tag="Q12"
        )
        catalog.replace_model_keypoints(session, asset.id, MODEL)
        camera = catalog.create_camera(
            session, asset.id, name="PTZ-1 preset 3", mode="color", width=WIDTH, height=HEIGHT
        )
        photo_ids = []
        start = dt.datetime(2026, 3, 1, 8, 0, tzinfo=dt.UTC)
        for i in range(photos):
            result = ingest_photo(
                session,
                storage,
                camera.id,
                photo_bytes(i),
                captured_at=start + dt.timedelta(hours=i),
                uploaded_by="test",
                max_bytes=50 * 1024 * 1024,
                max_pixels=64_000_000,
            )
            photo_ids.append(result.photo.id)
        if keypoints is not None:
            catalog.replace_keypoints(session, camera.id, keypoints, max_keypoints=1000)
        if calibrated:
            calibrate_camera(session, camera.id, CalibrationRequest(), created_by="operator")
        return Scene(camera.id, asset.id, photo_ids)


def open_camera(page: Any, live_server: Any, camera_id: int) -> None:
    page.goto(f"{live_server.url}/admin/cameras/{camera_id}")
    page.wait_for_selector("#camera-page[data-ready=true]")


def page_xy(page: Any, x: float, y: float) -> tuple[float, float]:
    """Image pixels → page coordinates, from the photo's box on screen (scrolled into view)."""
    page.locator("#camera-svg").scroll_into_view_if_needed()
    box = page.locator("#photo-bg").bounding_box()
    return box["x"] + x * box["width"] / WIDTH, box["y"] + y * box["height"] / HEIGHT


def place(page: Any, name: str, x: float, y: float, *, enter: bool = False) -> None:
    page.mouse.click(*page_xy(page, x, y))
    page.wait_for_selector("#kp-picker:not([hidden])")
    page.select_option("#kp-name", name)
    if enter:
        page.press("#kp-name", "Enter")
    else:
        page.click("#kp-add")
    page.wait_for_selector(f"#layer-keypoints g.kp[data-name='{name}']")


def api(page: Any, method: str, path: str, body: Any = None) -> dict[str, Any]:
    """The JSON API from the page, with the session cookie and the CSRF header."""
    return page.evaluate(
        """async ([method, path, body]) => {
            const token = document.querySelector('meta[name="csrf-token"]').content;
            const headers = {"X-CSRFToken": token, "Content-Type": "application/json"};
            const init = {method, headers};
            if (body !== null) init.body = JSON.stringify(body);
            const r = await fetch("/api/v1/" + path, init);
            return {status: r.status, body: await r.json()};
        }""",
        [method, path, body],
    )


def curve_vertices(page: Any) -> np.ndarray:
    d = page.get_attribute("#focal-curve", "d")
    return np.array([[float(a), float(b)] for a, b in re.findall(r"[ML]([-\d.]+) ([-\d.]+)", d)])


# ------------------------------------------------------------------------------------ tests


def test_operator_registers_a_camera_from_clicks_on_its_photo(live_server, signed_in):
    scene = build_scene(live_server, photos=2)
    page = signed_in("operator")
    open_camera(page, live_server, scene.camera_id)

    # The newest photo is shown, from the latest-photo endpoint, with its capture time.
    image = page.locator("#photo-image")
    assert image.get_attribute("visibility") == "visible"
    assert image.get_attribute("data-photo-id") == str(scene.photo_ids[-1])
    assert "/photos/latest" in image.get_attribute("href")
    assert "latest" in page.inner_text("#photo-time") and "2 of 2" in page.inner_text("#photo-time")
    assert page.locator("#kp-count").inner_text() == "0 of 8 model keypoints placed"

    # Five keypoints where they are; the picker offers the unplaced names in model order.
    clicked: dict[str, tuple[float, float]] = {}
    for name in NAMES[:5]:
        page.mouse.click(*page_xy(page, *TRUTH[name]))
        page.wait_for_selector("#kp-picker:not([hidden])")
        assert page.locator("#kp-name").input_value() == name  # the first unplaced one
        page.click("#kp-add")
        clicked[name] = TRUTH[name]
    assert page.locator("#layer-keypoints g.kp").count() == 5

    # One placed 30 px off, then dragged onto the right spot.
    name = NAMES[5]
    u, v = TRUTH[name]
    place(page, name, u + 30.0, v - 22.0)
    page.mouse.move(*page_xy(page, u + 30.0, v - 22.0))
    page.mouse.down()
    page.mouse.move(*page_xy(page, u + 10.0, v - 8.0), steps=4)
    page.mouse.move(*page_xy(page, u, v), steps=4)
    page.mouse.up()
    clicked[name] = (u, v)
    marker = page.locator(f"#layer-keypoints g.kp[data-name='{name}']")
    assert abs(float(marker.get_attribute("data-x")) - u) < 0.05
    assert abs(float(marker.get_attribute("data-y")) - v) < 0.05

    # One given the wrong name is deleted (it is selected once added) and placed again.
    place(page, NAMES[7], *TRUTH[NAMES[6]], enter=True)
    page.keyboard.press("Delete")
    assert page.locator(f"g.kp[data-name='{NAMES[7]}']").count() == 0
    for name in NAMES[6:]:
        place(page, name, *TRUTH[name], enter=True)
        clicked[name] = TRUTH[name]
    assert "unsaved" in page.inner_text("#kp-status")

    page.click("#kp-save")
    page.wait_for_selector("#kp-status[data-saved='8']")
    stored = api(page, "GET", f"cameras/{scene.camera_id}/keypoints")["body"]["items"]
    assert {p["name"] for p in stored} == set(NAMES)
    for p in stored:  # the stored pixels are the clicked ones (display scale undone exactly)
        cx, cy = clicked[p["name"]]
        assert abs(p["x"] - cx) < 0.05 and abs(p["y"] - cy) < 0.05, p
        assert p["xn"] == pytest.approx(p["x"] / WIDTH)

    # Calibrate (auto): f within 1 % of the truth, d_pnp small, the result drawn.
    page.click("#calibrate-button")
    page.wait_for_selector("#calibrate-form[data-state=done]")
    f = float(page.get_attribute("dd[data-key=focal_length_scale]", "data-value"))
    d_pnp = float(page.get_attribute("dd[data-key=d_pnp]", "data-value"))
    fx = float(page.get_attribute("dd[data-key=fx]", "data-value"))
    assert abs(f / TRUE_F - 1) < 0.01, f
    assert fx == pytest.approx(f * HEIGHT) and d_pnp < 0.5
    for key in ("ex_pct", "ey_pct", "elapsed_ms"):
        assert float(page.get_attribute(f"dd[data-key={key}]", "data-value")) >= 0
    assert page.get_attribute("dd[data-key=n_keypoints]", "data-value") == "8"
    assert page.inner_text("dd[data-key=rejected_keypoints]") == "none"
    assert page.locator("#layer-residuals g.residual").count() == 8
    assert int(page.get_attribute("#residual-legend", "data-magnification")) >= 1
    assert "×" in page.inner_text("#residual-legend")
    assert page.locator("#camera-status .badge.ok").count() == 1

    # The d_pnp(f) curve over the search range, the chosen f marked where the curve is lowest.
    page.wait_for_selector("#focal-chosen")
    plot = page.locator("#focal-plot")
    assert (plot.get_attribute("data-f-min"), plot.get_attribute("data-f-max")) == ("0.4", "4")
    assert float(page.get_attribute("#focal-chosen", "data-f")) == pytest.approx(f)
    assert f"f = {f:.3f}" in page.text_content("#focal-chosen")
    vertices = curve_vertices(page)
    assert len(vertices) == 120
    lowest = vertices[np.argmax(vertices[:, 1])]  # SVG y grows downwards
    step = vertices[1, 0] - vertices[0, 0]
    assert abs(lowest[0] - float(page.get_attribute("#focal-chosen", "data-x"))) <= 1.5 * step

    # The history lists the run; the database holds it as the camera's current registration.
    rows = page.locator("#registrations tr[data-registration-id]")
    assert rows.count() == 1
    assert (
        "operator" in rows.first.inner_text() and rows.first.get_attribute("data-method") == "auto"
    )
    from models import Camera

    with live_server.work() as session:
        camera = session.get(Camera, scene.camera_id)
        reg = camera.current_registration
        assert reg is not None and reg.created_by == "operator" and reg.n_keypoints == 8
        assert reg.focal_length_scale == pytest.approx(f)
    assert page.console_errors == []


def test_a_new_operator_registers_a_camera_on_a_fresh_install(live_server, signed_in):
    """The issue's check: sign in to an empty install and register a camera by clicks alone."""
    page = signed_in("operator")
    page.goto(live_server.url + "/admin/sites")
    page.fill("#site-form input[name=name]", "Riverside 400 kV")
    page.click("#site-form button[type=submit]")
    page.wait_for_url(re.compile(r".*/admin/sites/\d+$"))
    page.fill("#asset-form input[name=name]", "Q12 disconnector")
    page.click("#asset-form button[type=submit]")
    page.wait_for_url(re.compile(r".*/admin/assets/\d+$"))
    csv = "name,x,y,z\n" + "".join(f"{n},{x},{y},{z}\n" for n, x, y, z in MODEL)
    page.set_input_files(
        "#mkp-import input[type=file]",
        {"name": "keypoints.csv", "mimeType": "text/csv", "buffer": csv.encode()},
    )
    page.click("#mkp-import button[type=submit]")
    page.wait_for_url(re.compile(r".*saved=8"))
    page.fill("#camera-form input[name=name]", "PTZ-1 preset 3")
    page.fill("#camera-form input[name=width]", str(WIDTH))
    page.fill("#camera-form input[name=height]", str(HEIGHT))
    page.click("#camera-form button[type=submit]")
    page.wait_for_url(re.compile(r".*/admin/cameras/\d+$"))  # straight to the camera page
    page.wait_for_selector("#camera-page[data-ready=true]")
    assert "No photo yet" in page.inner_text("#photo-time")

    # A photo of the wrong size is refused, next to the upload; the right one is shown.
    small = io.BytesIO()
    Image.new("RGB", (64, 48)).save(small, format="PNG")
    page.set_input_files(
        "#photo-file", {"name": "small.png", "mimeType": "image/png", "buffer": small.getvalue()}
    )
    page.wait_for_selector("#photo-upload-errors p.error[data-field=file]")
    assert "1024×768" in page.inner_text("#photo-upload-errors")
    page.set_input_files(
        "#photo-file", {"name": "ptz.png", "mimeType": "image/png", "buffer": photo_bytes(0)}
    )
    page.wait_for_selector("#photo-image[visibility=visible][data-photo-id]")
    assert page.locator("#photo-upload-errors p.error").count() == 0

    for name in NAMES[:6]:
        place(page, name, *TRUTH[name], enter=True)
    page.click("#calibrate-button")  # saves the six points first
    page.wait_for_selector("#calibrate-form[data-state=done]")
    f = float(page.get_attribute("dd[data-key=focal_length_scale]", "data-value"))
    assert abs(f / TRUE_F - 1) < 0.01, f
    assert float(page.get_attribute("dd[data-key=d_pnp]", "data-value")) < 0.5
    assert page.get_attribute("#kp-status", "data-saved") == "6"
    assert page.locator("#registrations tr[data-registration-id]").count() == 1
    assert page.console_errors == []


def test_a_viewer_sees_the_registration_but_cannot_edit_or_calibrate(live_server, signed_in):
    kps = [(n, *TRUTH[n]) for n in NAMES]
    scene = build_scene(live_server, photos=1, keypoints=kps, calibrated=True)
    page = signed_in("viewer")
    open_camera(page, live_server, scene.camera_id)
    for hidden in ("#calibrate-form", "#kp-save", "#kp-picker", "[data-remove]"):
        assert page.locator(hidden).count() == 0, hidden
    assert page.locator("#layer-keypoints g.kp").count() == 8
    page.wait_for_selector("#focal-chosen")
    f = float(page.get_attribute("dd[data-key=focal_length_scale]", "data-value"))
    assert abs(f / TRUE_F - 1) < 0.01
    assert page.locator("#registrations tr[data-registration-id]").count() == 1

    # A click or a drag on the photo changes nothing.
    page.mouse.click(*page_xy(page, 500, 500))
    x, y = TRUTH["L-top"]
    page.mouse.move(*page_xy(page, x, y))
    page.mouse.down()
    page.mouse.move(*page_xy(page, x + 40, y + 40), steps=5)
    page.mouse.up()
    assert page.get_attribute("g.kp[data-name='L-top']", "data-x") == str(x)
    assert page.locator("#layer-keypoints g.kp").count() == 8

    # And the API refuses the viewer whatever the page shows.
    assert api(page, "POST", f"cameras/{scene.camera_id}/calibrate", {})["status"] == 403
    assert api(page, "PUT", f"cameras/{scene.camera_id}/keypoints", [])["status"] == 403

    # An operator calibrates elsewhere: the open page follows (events), history and result.
    from services.registration import CalibrationRequest, calibrate_camera

    with live_server.work() as session:
        request = CalibrationRequest(method="ternary")
        new = calibrate_camera(session, scene.camera_id, request, created_by="operator").id
    page.wait_for_selector(f"#calibration-result[data-registration-id='{new}']")
    assert page.locator("#registrations tr[data-registration-id]").count() == 2
    assert "ternary" in page.inner_text("#result-title")
    assert page.console_errors == []


def test_too_few_keypoints_and_a_bad_range_are_shown_next_to_the_form(live_server, signed_in):
    # Two good keypoints and one left over from an older model (its name no longer exists).
    kps = [(n, *TRUTH[n]) for n in NAMES[:2]] + [("old-insulator", 300.0, 200.0)]
    scene = build_scene(live_server, photos=0, keypoints=kps)
    page = signed_in("operator")
    open_camera(page, live_server, scene.camera_id)

    # No photo: a neutral canvas of the camera's size, on which keypoints can still be placed.
    assert page.locator("#photo-image").get_attribute("visibility") == "hidden"
    assert "No photo yet" in page.inner_text("#photo-time")
    assert f"{WIDTH}×{HEIGHT}" in page.inner_text("#photo-time")
    assert "not in model" in page.inner_text("#keypoints-table tr[data-name='old-insulator']")
    place(page, NAMES[2], *TRUTH[NAMES[2]])

    # Calibrate saves the unsaved point first, then the API's 422 names what is missing.
    page.click("#calibrate-button")
    error = page.locator("#calibrate-errors p.error[data-field=keypoints]")
    error.wait_for()
    assert "at least 4 keypoints" in error.inner_text() and "old-insulator" in error.inner_text()
    assert page.get_attribute("#kp-status", "data-saved") == "4"
    assert page.locator("#calibration-result").is_hidden()

    # A range the wrong way round: the message sits under f_min.
    for name in NAMES[3:6]:
        place(page, name, *TRUTH[name])
    page.fill("#calibrate-f-min", "3")
    page.fill("#calibrate-f-max", "1")
    page.click("#calibrate-button")
    slot = page.locator("#calibrate-form p.error[data-field=f_min]")
    slot.wait_for()
    assert "f_min" in slot.inner_text() or "smaller" in slot.inner_text()
    assert page.locator("#calibrate-errors p.error[data-field=keypoints]").count() == 0
    assert api(page, "GET", f"cameras/{scene.camera_id}/registrations")["body"]["items"] == []
    assert page.console_errors == []


def test_photo_history_slider_and_a_photo_arriving_live(live_server, signed_in):
    scene = build_scene(live_server, photos=3)
    page = signed_in("viewer")
    open_camera(page, live_server, scene.camera_id)
    slider = page.locator("#photo-slider")
    assert slider.is_visible() and slider.get_attribute("max") == "2"
    slider.fill("0")
    image = page.locator("#photo-image")
    assert image.get_attribute("data-photo-id") == str(scene.photo_ids[0])
    assert image.get_attribute("href").endswith(f"/api/v1/photos/{scene.photo_ids[0]}")
    assert "older" in page.inner_text("#photo-time") and "1 of 3" in page.inner_text("#photo-time")
    assert page.get_attribute("#photo-time", "data-captured-at").startswith("2026-03-01T08:00:00")
    href = image.get_attribute("href")
    assert page.evaluate("(url) => fetch(url).then((r) => r.status)", href) == 200
    page.click("#photo-latest")
    assert image.get_attribute("data-photo-id") == str(scene.photo_ids[-1])

    # A new photo (a camera server's upload) shows up by itself: the page follows the events.
    from services.photos.ingest import ingest_photo

    with live_server.work() as session:
        new = ingest_photo(
            session,
            live_server.app.extensions["storage"],
            scene.camera_id,
            photo_bytes(7, dots=False),
            captured_at=dt.datetime(2026, 3, 2, 9, 30, tzinfo=dt.UTC),
            max_bytes=50 * 1024 * 1024,
            max_pixels=64_000_000,
        ).photo.id
    page.wait_for_selector(f"#photo-image[data-photo-id='{new}']")
    # Not the latest-photo URL again, which the browser would not fetch anew.
    assert image.get_attribute("href").endswith(f"/api/v1/photos/{new}")
    assert slider.get_attribute("max") == "3" and "4 of 4" in page.inner_text("#photo-time")
    assert page.console_errors == []


@pytest.mark.skipif(os.environ.get("AVREG_SCREENSHOTS") != "1", reason="AVREG_SCREENSHOTS=1")
def test_screenshot(live_server, signed_in):
    kps = [(n, *TRUTH[n]) for n in NAMES]
    kps[3] = (kps[3][0], kps[3][1] + 1.5, kps[3][2] - 1.0)  # a visible residual or two
    scene = build_scene(live_server, photos=3, keypoints=kps, calibrated=True)
    page = signed_in("operator")
    page.set_viewport_size({"width": 1400, "height": 900})
    open_camera(page, live_server, scene.camera_id)
    page.wait_for_selector("#focal-chosen")
    out = Path(__file__).resolve().parents[2] / "docs" / "screenshots" / "camera.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(out))
    assert out.stat().st_size > 10_000
    # The calibration's half: the residual legend, the d_pnp(f) curve and the history.
    page.evaluate(
        "() => window.scrollBy(0, document.getElementById('residual-legend')"
        ".getBoundingClientRect().top - 20)"
    )
    page.screenshot(path=str(out.with_name("camera-calibration.png")))


def test_keypoints_placed_and_moved_with_the_keyboard(live_server, signed_in):
    """Issue 15 §3: focus the photo, arrows move the crosshair, Enter opens the picker and
    places the point there; ] selects it and arrows nudge it; saved through the API."""
    scene = build_scene(live_server, photos=1)
    page = signed_in("operator")
    open_camera(page, live_server, scene.camera_id)
    page.focus("#camera-svg")
    for _ in range(3):
        page.keyboard.press("Alt+ArrowRight")
    page.keyboard.press("Alt+ArrowUp")
    expect(page.locator("#camera-svg")).to_have_attribute(
        "data-cursor", f"{WIDTH / 2 + 3:g},{HEIGHT / 2 - 1:g}"
    )
    expect(page.locator("#camera-svg .kb-cursor")).to_have_count(1)
    page.keyboard.press("Enter")
    page.wait_for_selector("#kp-picker:not([hidden])")
    page.select_option("#kp-name", NAMES[0])
    page.press("#kp-name", "Enter")
    g = page.locator(f"#layer-keypoints g.kp[data-name='{NAMES[0]}']")
    expect(g).to_have_attribute("data-x", f"{WIDTH / 2 + 3:g}")
    expect(g).to_have_attribute("data-y", f"{HEIGHT / 2 - 1:g}")
    # Back on the photo: select it with ] and nudge it 10 × 0.5 % of the long side down.
    page.keyboard.press("]")
    expect(g).to_have_class(re.compile(r"\bselected\b"))
    page.keyboard.press("Shift+ArrowDown")
    expect(g).to_have_attribute("data-y", f"{HEIGHT / 2 - 1 + 0.05 * WIDTH:g}")
    page.click("#kp-save")
    expect(page.locator("#kp-status")).to_contain_text("saved 1 keypoints")
    stored = api(page, "GET", f"cameras/{scene.camera_id}/keypoints")["body"]["items"]
    (point,) = [p for p in stored if p["name"] == NAMES[0]]
    assert abs(point["x"] - (WIDTH / 2 + 3)) < 1e-6
    assert abs(point["y"] - (HEIGHT / 2 - 1 + 0.05 * WIDTH)) < 1e-6
    assert page.console_errors == []


def test_keypoint_labels_do_not_overlap(live_server, signed_in):
    """Issue 15 §3 ("CC6" over "BB6"): labels of crowded points move apart or hide."""
    crowd = [(n, 500.0 + 6 * i, 400.0 + 3 * (i % 2)) for i, n in enumerate(NAMES[:6])]
    scene = build_scene(live_server, photos=1, keypoints=crowd)
    page = signed_in("viewer")
    open_camera(page, live_server, scene.camera_id)
    boxes = page.evaluate(
        """() => [...document.querySelectorAll('#layer-keypoints g.kp')].map((g) => {
            const t = g.querySelector('text');
            const r = t && t.getBoundingClientRect();
            return { name: g.dataset.name, hidden: g.classList.contains('label-hidden'),
                     box: r ? [r.left, r.top, r.right, r.bottom] : null };
        })"""
    )
    assert len(boxes) == 6
    shown = [b for b in boxes if b["box"]]
    assert len(shown) >= 3, boxes  # most labels find a spot
    assert all(b["hidden"] for b in boxes if not b["box"])
    for i, a in enumerate(shown):
        for b in shown[i + 1 :]:
            (ax0, ay0, ax1, ay1), (bx0, by0, bx1, by1) = a["box"], b["box"]
            overlap_x = min(ax1, bx1) - max(ax0, bx0)
            overlap_y = min(ay1, by1) - max(ay0, by0)
            assert overlap_x <= 1.0 or overlap_y <= 1.0, (a, b)
    assert page.console_errors == []
