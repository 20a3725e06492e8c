"""Annotations in a real browser (issue 8 §4): marks made by a click on a registered photo and
in the 3D view, drawn on every camera's photo where its registration projects them and as
pins in 3D, the list with filters, the life cycle, BCF/CSV exchange; viewers only look.

The scene (tests/support/annotation_scene.py) has known truth: a box on a ground plane seen
by camera A from ~10 m (its GLB is the site model) and by a second camera B; both are
registered from exact keypoints, so the registrations are the true cameras and where a
click must land in 3D (and where a pin must show) is known."""

from __future__ import annotations

import io
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image, ImageDraw

from tests.support.annotation_scene import BOX_CENTER, BOX_EXTENTS, MarkScene, _project, build_scene
from tests.support.scenes import look_at

SCREENSHOTS = Path(__file__).resolve().parents[2] / "docs" / "screenshots"


@dataclass(frozen=True)
class Built:
    scene: MarkScene
    site_id: int
    cam_a: int
    cam_b: int
    cam_c: int  # not registered
    b: tuple[np.ndarray, np.ndarray, np.ndarray]  # K, R, t of B


def settled_box(locator, attempts: int = 50) -> dict:
    """The element's box once it stays attached: the marks layer is redrawn when events
    arrive, so a node found a moment ago may have been replaced (bounding_box → None)."""
    for _ in range(attempts):
        locator.wait_for()
        box = locator.bounding_box()
        if box is not None:
            return box
        locator.page.wait_for_timeout(100)
    raise AssertionError(f"{locator} kept being replaced")


def _camera_b(s: MarkScene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    az = np.radians(15.0)
    eye = BOX_CENTER + 11.0 * np.array([np.cos(az) * np.cos(0.4), np.sin(az) * np.cos(0.4), 0.4])
    R, t = look_at(eye, np.array([0.0, 0.0, 1.2]))
    f = 1.3 * s.height
    return np.array([[f, 0, s.width / 2], [0, f, s.height / 2], [0, 0, 1.0]]), R, t


def _photo(s: MarkScene, K: np.ndarray, R: np.ndarray, t: np.ndarray, shade: int = 0) -> bytes:
    """The scene as the camera sees it: the ground square where pixel rays meet it, sky
    elsewhere, and the box's faces towards the camera drawn over."""
    yy, xx = np.mgrid[0 : s.height, 0 : s.width] + 0.5
    rays = np.stack([xx, yy, np.ones_like(xx)], axis=-1) @ np.linalg.inv(K).T @ R
    eye = -R.T @ t
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -eye[2] / rays[..., 2]
    gx, gy = eye[0] + lam * rays[..., 0], eye[1] + lam * rays[..., 1]
    ground = (lam > 0) & (np.abs(gx) < 12) & (np.abs(gy) < 12)
    img = np.empty((s.height, s.width, 3), np.uint8)
    img[:] = (150 + shade, 178, 210)
    checker = ((np.floor(gx) + np.floor(gy)) % 2 == 0)[..., None]
    img[ground] = np.where(checker, (96 + shade, 116, 84), (88 + shade, 106, 78))[ground]
    pic = Image.fromarray(img)
    draw = ImageDraw.Draw(pic)
    half = BOX_EXTENTS / 2
    colours = {0: (170, 160, 150), 1: (150, 140, 130), 2: (200, 195, 185)}
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            c = BOX_CENTER + n * half
            if n @ (eye - c) <= 0:
                continue
            a, b = [i for i in range(3) if i != axis]
            corners = []
            for da, db in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = c.copy()
                p[a] += da * half[a]
                p[b] += db * half[b]
                corners.append(p)
            uv = _project(K, R, t, np.array(corners))
            draw.polygon([tuple(p) for p in uv], fill=colours[axis], outline=(40, 40, 40))
    out = io.BytesIO()
    pic.save(out, "PNG")
    return out.getvalue()


def build(live_server: Any) -> Built:
    from services import catalog, registration
    from services.annotations import site_model
    from services.photos.ingest import ingest_photo

    s = build_scene(seed=5, noise_px=0.0)
    storage = live_server.app.extensions["storage"]
    Kb, Rb, tb = _camera_b(s)
    with live_server.work() as session:
        site = catalog.create_site(session, name="Yard West", kind="substation")
        asset = catalog.create_asset(session, site.id, name="Cabinet 3", kind="other")
        catalog.replace_model_keypoints(
            session,
            asset.id,
            [(n, *map(float, p)) for n, p in zip(s.keypoint_names, s.keypoints_world, strict=True)],
        )
        ids = []
        for name, (K, R, t) in (
            ("North mast", (s.K, s.R_cam_from_world, s.t_cam_from_world)),
            ("East mast", (Kb, Rb, tb)),
        ):
            cam = catalog.create_camera(
                session, asset.id, name=name, mode="color", width=s.width, height=s.height
            )
            px = _project(K, R, t, s.keypoints_world)
            catalog.replace_keypoints(
                session,
                cam.id,
                [(n, float(u), float(v)) for n, (u, v) in zip(s.keypoint_names, px, strict=True)],
                max_keypoints=1000,
            )
            registration.calibrate_camera(
                session, cam.id, registration.CalibrationRequest(), created_by="test"
            )
            ingest_photo(
                session,
                storage,
                cam.id,
                _photo(s, K, R, t),
                max_bytes=50_000_000,
                max_pixels=64_000_000,
            )
            ids.append(cam.id)
        cam_c = catalog.create_camera(
            session, asset.id, name="Gate", mode="color", width=s.width, height=s.height
        )
        site_model.put_model(session, storage, site.id, s.glb, filename="yard.glb", uploaded_by="t")
        return Built(s, site.id, ids[0], ids[1], cam_c.id, (Kb, Rb, tb))


def api(page: Any, method: str, path: str, body: Any = None) -> dict[str, Any]:
    return page.evaluate(
        """async ([method, path, body]) => {
            const token = document.querySelector('meta[name="csrf-token"]').content;
            const headers = {"X-CSRFToken": token, "Content-Type": "application/json"};
            const init = {method, headers};
            if (body !== null) init.body = JSON.stringify(body);
            const r = await fetch("/api/v1/" + path, init);
            const text = await r.text();
            return {status: r.status, body: text ? JSON.parse(text) : null};
        }""",
        [method, path, body],
    )


def world_of(a: dict[str, Any]) -> np.ndarray:
    return np.array([a["world"][k] for k in "xyz"])


def open_camera(page: Any, base: str, camera_id: int) -> None:
    page.goto(f"{base}/admin/cameras/{camera_id}")
    page.wait_for_selector("#camera-page[data-ready=true]")


def page_xy(page: Any, s: MarkScene, x: float, y: float) -> tuple[float, float]:
    page.locator("#camera-svg").scroll_into_view_if_needed()
    box = page.locator("#photo-bg").bounding_box()
    return box["x"] + x * box["width"] / s.width, box["y"] + y * box["height"] / s.height


def box_point(s: MarkScene, i: int = 0) -> int:
    """Index of the i-th truth point on the box, away from the image border."""
    ok = [
        k
        for k, on in enumerate(s.truth_on)
        if on == "box" and np.all((s.truth_image[k] > 60) & (s.truth_image[k] < [1220, 960]))
    ]
    return ok[i]


def mark_on_photo(page: Any, s: MarkScene, x: float, y: float, label: str, severity: str) -> None:
    if not page.locator("#mark-mode").is_checked():
        page.check("#mark-mode")
    page.mouse.click(*page_xy(page, s, x, y))
    page.wait_for_selector("#mark-form:not([hidden])")
    page.fill("#mark-label", label)
    page.select_option("#mark-severity", severity)
    page.click("#mark-save")
    page.wait_for_selector("#mark-form[hidden]", state="attached")


def wait_for_rows(page: Any, *ids: int) -> None:
    """Until the list shows exactly these annotations: the count alone can match the list of
    the previous filter while the new one is still loading."""
    page.wait_for_function(
        """(ids) => [...document.querySelectorAll(
              '#annotations-table tbody tr[data-annotation-id]')]
            .map((tr) => tr.dataset.annotationId).join(',') === ids.join(',')""",
        arg=[str(i) for i in ids],
    )


def mark_behind_the_box(page: Any, built: Built, severity: str = "low") -> dict[str, Any]:
    """A pin marked on A on the box's −y face: A sees it, B (on the far side) has it in its
    image but behind the box."""
    s = built.scene
    X = np.array([0.3, BOX_CENTER[1] - BOX_EXTENTS[1] / 2, 1.9])
    q = _project(s.K, s.R_cam_from_world, s.t_cam_from_world, X[None, :])[0]
    body = {"x": float(q[0]), "y": float(q[1]), "label": "behind", "severity": severity}
    r = api(page, "POST", f"cameras/{built.cam_a}/annotations?frame=wcs", body)
    assert r["status"] == 201 and np.linalg.norm(world_of(r["body"]) - X) < 0.01, r
    return r["body"]


# ------------------------------------------------------------------------------------ tests


def test_mark_on_a_photo_shows_on_every_camera_and_follows_its_life_cycle(live_server, signed_in):
    built = build(live_server)
    s = built.scene
    page = signed_in("operator")
    open_camera(page, live_server.url, built.cam_a)
    assert page.locator("#marks-status").inner_text().startswith("0 marks")

    # A click on a box point in mark mode: the pin lands on the model within 1 cm.
    k = box_point(s)
    q = s.truth_image[k]
    mark_on_photo(page, s, *q, "crack", "high")
    aid = int(page.get_attribute("#camera-page", "data-last-annotation"))
    a = api(page, "GET", f"annotations/{aid}?frame=wcs")["body"]
    assert a["surface"] == "mesh" and a["camera_id"] == built.cam_a
    assert np.linalg.norm(world_of(a) - s.truth_world[k]) < 0.01, (world_of(a), s.truth_world[k])
    assert abs(a["pixel"]["x"] - q[0]) < 0.05 and abs(a["pixel"]["y"] - q[1]) < 0.05
    assert a["photo_id"] is not None and a["severity"] == "high" and a["status"] == "open"

    # Drawn on the photo at the clicked pixel (image px and on screen), linking to its page.
    mark = page.locator(f"#layer-marks g.mark[data-annotation-id='{aid}']")
    mark.wait_for()
    assert abs(float(mark.get_attribute("data-x")) - q[0]) < 1.0
    assert abs(float(mark.get_attribute("data-y")) - q[1]) < 1.0
    ring = settled_box(mark.locator("circle.ring"))
    sx, sy = page_xy(page, s, *q)
    assert (
        abs(ring["x"] + ring["width"] / 2 - sx) < 1.0
        and abs(ring["y"] + ring["height"] / 2 - sy) < 1.0
    )
    assert mark.locator("text").text_content() == "crack"
    assert page.locator("#marks-status").get_attribute("data-shown") == "1"

    # On camera B's page: where B's registration (the true B) projects the pin.
    open_camera(page, live_server.url, built.cam_b)
    expected = _project(*built.b, world_of(a)[None, :])[0]
    mark_b = page.locator(f"#layer-marks g.mark[data-annotation-id='{aid}']")
    mark_b.wait_for()
    assert abs(float(mark_b.get_attribute("data-x")) - expected[0]) < 1.0
    assert abs(float(mark_b.get_attribute("data-y")) - expected[1]) < 1.0
    assert abs(expected[0] - q[0]) > 50  # a different place than on A: really reprojected
    # A pin the box hides from B: not drawn, counted; "show hidden marks" draws it faded,
    # with a dashed ring and a title that says why.
    behind = mark_behind_the_box(page, built)
    page.reload()
    page.wait_for_selector("#camera-page[data-ready=true]")
    mark_b.wait_for()
    status = page.locator("#marks-status")
    assert status.get_attribute("data-hidden") == "1" and status.get_attribute("data-shown") == "1"
    assert "1 hidden by the site model" in status.inner_text()
    hidden = page.locator(f"#layer-marks g.mark[data-annotation-id='{behind['id']}']")
    assert hidden.count() == 0
    page.check("#show-hidden-marks")
    hidden.wait_for()
    assert "occluded" in hidden.get_attribute("class")
    assert "hidden from this camera" in hidden.locator("title").text_content()
    assert hidden.locator("circle.ring").get_attribute("stroke-dasharray")
    assert float(hidden.evaluate("g => getComputedStyle(g).opacity")) < 0.6
    expected_behind = _project(*built.b, world_of(behind)[None, :])[0]
    assert abs(float(hidden.get_attribute("data-x")) - expected_behind[0]) < 1.0
    page.uncheck("#show-hidden-marks")
    page.wait_for_selector(
        f"#layer-marks g.mark[data-annotation-id='{behind['id']}']", state="detached"
    )
    assert api(page, "DELETE", f"annotations/{behind['id']}")["status"] == 204
    mark_b.locator("circle.ring").click()  # a mark links to its annotation's page
    page.wait_for_url(f"**/admin/annotations/{aid}")
    page.wait_for_selector("#annotation-page[data-ready=true]")

    # An unregistered camera: no marks, and marking is refused with the reason shown.
    open_camera(page, live_server.url, built.cam_c)
    assert "not registered" in page.inner_text("#marks-status")
    page.check("#mark-mode")
    page.mouse.click(*page_xy(page, s, 300, 300))
    page.fill("#mark-label", "rust")
    page.click("#mark-save")
    err = page.locator("#mark-form-errors p.error")
    err.wait_for()
    assert err.get_attribute("data-field") == "camera_id" and "not registered" in err.inner_text()

    # The site page leads to the list; a mark made elsewhere appears live.
    page.goto(f"{live_server.url}/admin/sites/{built.site_id}")
    page.click("#open-annotations")
    page.wait_for_selector("#annotations-page[data-ready=true]")
    rows = page.locator("#annotations-table tbody tr[data-annotation-id]")
    assert rows.count() == 1
    k2 = box_point(s, 1)
    other = api(
        page,
        "POST",
        f"cameras/{built.cam_b}/annotations?frame=wcs",
        {
            "x": float(_project(*built.b, s.truth_world[k2][None, :])[0][0]),
            "y": float(_project(*built.b, s.truth_world[k2][None, :])[0][1]),
            "label": "hot spot",
            "severity": "low",
            "assignee": "ana",
        },
    )
    assert other["status"] == 201, other
    page.wait_for_selector(f"#annotations-table tr[data-annotation-id='{other['body']['id']}']")
    assert rows.count() == 2

    # Filters: severity, camera, assignee.
    page.select_option("#filter-severity", "low")
    wait_for_rows(page, other["body"]["id"])
    page.select_option("#filter-severity", "")
    page.select_option("#filter-camera", str(built.cam_a))
    wait_for_rows(page, aid)
    page.click("#filter-clear")
    page.wait_for_selector("#ann-count[data-count='2']")

    # The detail page: the photo with the pin at the marked pixel, the world point.
    page.click(f"#annotations-table tr[data-annotation-id='{aid}'] a:text('crack')")
    page.wait_for_selector("#annotation-page[data-ready=true]")
    pin = page.locator("#ann-photo g.pin")
    assert abs(float(pin.get_attribute("data-x")) - q[0]) < 0.05
    assert abs(float(pin.get_attribute("data-y")) - q[1]) < 0.05
    shown = [float(v) for v in page.inner_text("dd[data-key=world]").rstrip(" m").split(",")]
    assert np.allclose(shown, world_of(a), atol=6e-4)
    page.select_option("#detail-frame", "gltf")
    page.wait_for_function(
        "() => document.querySelector('dd[data-key=position]').textContent.includes('gltf')"
    )
    w = world_of(a)
    posed = [float(v) for v in page.inner_text("dd[data-key=position]").split(" (")[0].split(",")]
    assert np.allclose(posed, [w[0], w[2], -w[1]], atol=6e-4)

    # Life cycle: in progress (with an assignee), then resolved with a comment.
    page.select_option("#edit-status", "in_progress")
    page.fill("#edit-assignee", "bo")
    page.click("#edit-save")
    page.wait_for_selector("#annotation-page[data-status=in_progress]")
    page.select_option("#edit-status", "resolved")
    page.click("#edit-save")
    page.wait_for_selector("#annotation-page[data-status=resolved]")
    page.fill("#comment-text", "sealed, check in spring")
    page.click("#comment-button")
    page.wait_for_selector("#comments li:has-text('sealed, check in spring')")
    # A refused transition is shown next to the field.
    api(page, "PATCH", f"annotations/{aid}", {"status": "open"})
    page.wait_for_selector("#annotation-page[data-status=open]")  # live
    page.select_option("#edit-status", "verified")
    page.click("#edit-save")
    slot = page.locator("#ann-edit p.error[data-field=status]")
    slot.wait_for()
    assert "resolved" in slot.inner_text()
    api(page, "PATCH", f"annotations/{aid}", {"status": "resolved"})
    page.wait_for_selector("#annotation-page[data-status=resolved]")

    # Attach the camera's latest photo: its pin drawn through A's registration.
    from services.photos.ingest import ingest_photo

    with live_server.work() as session:
        newer = ingest_photo(
            session,
            live_server.app.extensions["storage"],
            built.cam_a,
            _photo(s, s.K, s.R_cam_from_world, s.t_cam_from_world, shade=20),
            max_bytes=50_000_000,
            max_pixels=64_000_000,
        ).photo.id
    page.click("#attach-latest")
    attached = page.locator(f"#ann-photos figure[data-photo-id='{newer}'] g.pin")
    attached.wait_for()
    assert abs(float(attached.get_attribute("data-x")) - q[0]) < 0.01
    assert abs(float(attached.get_attribute("data-y")) - q[1]) < 0.01

    history = page.locator("#history tbody tr")
    page.wait_for_function("() => document.querySelector('#history').dataset.count === '7'")
    actions = [history.nth(i).get_attribute("data-action") for i in range(history.count())]
    assert actions == [
        "created",
        "updated",
        "updated",
        "commented",
        "updated",
        "updated",
        "photo_attached",
    ]
    text = page.inner_text("#history")
    assert "status: open → in progress" in text and "assignee: — → bo" in text
    assert "status: in progress → resolved" in text and "comment #" in text

    # Back on the list: filtered by status.
    page.goto(f"{live_server.url}/admin/sites/{built.site_id}/annotations?status=resolved")
    page.wait_for_selector("#annotations-page[data-ready=true]")
    assert page.locator("#ann-count").get_attribute("data-count") == "1"
    assert rows.first.get_attribute("data-status") == "resolved"
    page.select_option("#filter-status", "open")
    wait_for_rows(page, other["body"]["id"])
    assert page.console_errors == []


def test_pins_in_3d_and_marking_with_a_ray_from_the_view(live_server, signed_in):
    built = build(live_server)
    s = built.scene
    page = signed_in("operator")
    k = box_point(s, 2)
    q = s.truth_image[k]
    made = api(
        page,
        "POST",
        f"cameras/{built.cam_a}/annotations?frame=wcs",
        {"x": float(q[0]), "y": float(q[1]), "label": "leak", "severity": "high"},
    )["body"]
    page.goto(f"{live_server.url}/admin/sites/{built.site_id}/scene?camera={built.cam_a}")
    page.wait_for_selector("#scene-root[data-ready=true]", state="attached")
    st = page.evaluate("() => window.avregScene.settle()")
    assert st["mode"] == "camera"
    scale = st["canvas"]["width"] / s.width
    assert st["canvas"]["height"] / s.height == pytest.approx(scale, rel=0.01)
    pins = page.evaluate("() => window.avregScene.pins()")
    assert [p["id"] for p in pins] == [made["id"]]
    w = world_of(made)
    assert [pins[0]["position"][c] for c in "xyz"] == pytest.approx([w[0], w[2], -w[1]], abs=1e-5)
    # Drawn where the camera projects it: the page's projection and the canvas pixels.
    at = page.evaluate(f"() => window.avregScene.projectPin({made['id']})")
    assert abs(at["x"] - q[0] * scale) < 2 and abs(at["y"] - q[1] * scale) < 2
    rgb = _canvas(page)
    red = (rgb[..., 0] > 220) & (rgb[..., 1] < 90) & (rgb[..., 2] < 90)
    ys, xs = np.nonzero(red)
    assert len(xs) > 20
    near = np.hypot(xs + 0.5 - at["x"], ys + 0.5 - at["y"]) < 15
    assert near.sum() > 20
    cx, cy = xs[near].mean() + 0.5, ys[near].mean() + 0.5
    assert abs(cx - at["x"]) < 2 and abs(cy - at["y"]) < 2, (cx, cy, at)
    assert page.locator("#scene-pins-status").get_attribute("data-count") == "1"

    # Mark mode: a click on a known mesh point casts the view ray there: within 1 cm.
    j = box_point(s, 3)
    target = s.truth_image[j] * scale
    box = page.locator("#scene-canvas").bounding_box()
    page.click("#scene-mark-toggle")
    assert page.get_attribute("#scene-mark-toggle", "aria-pressed") == "true"
    page.mouse.click(box["x"] + target[0], box["y"] + target[1])
    page.wait_for_selector("#scene-mark-form:not([hidden])")
    page.fill("#scene-mark-label", "bolt missing")
    page.select_option("#scene-mark-severity", "critical")
    page.click("#scene-mark-save")
    page.wait_for_selector("#scene-mark-form[hidden]", state="attached")
    new_id = int(page.get_attribute("#scene-root", "data-last-annotation"))
    a = api(page, "GET", f"annotations/{new_id}?frame=wcs")["body"]
    assert a["surface"] == "mesh" and a["severity"] == "critical"
    assert np.linalg.norm(world_of(a) - s.truth_world[j]) < 0.01, (world_of(a), s.truth_world[j])
    # Its viewpoint is the view's: camera A's pose and field of view.
    vp = a["viewpoint"]
    assert np.allclose([vp["position"][c] for c in "xyz"], s.eye, atol=1e-3)
    fov = np.degrees(2 * np.arctan(s.height / 2 / s.K[1, 1]))
    assert vp["vertical_fov_deg"] == pytest.approx(fov, abs=1e-3)
    assert a["camera_id"] == built.cam_a and a["pixel"] is None
    page.wait_for_function("() => window.avregScene.pins().length === 2")

    # Above the horizon the ray meets nothing: the reason is shown, nothing is created.
    page.mouse.click(box["x"] + st["canvas"]["width"] / 2, box["y"] + 3)
    page.wait_for_selector("#scene-mark-form:not([hidden])")
    page.fill("#scene-mark-label", "sky")
    page.click("#scene-mark-save")
    err = page.locator("#scene-mark-errors p.error")
    err.wait_for()
    assert err.get_attribute("data-field") == "surface" and "Nothing was hit" in err.inner_text()
    listed = api(page, "GET", f"sites/{built.site_id}/annotations")["body"]["items"]
    assert len(listed) == 2

    # Pins are depth-tested against the site model: a pin on the box's far side from B is
    # not drawn from B; "Show pins through the model" draws it faded. From A it is on the face
    # A sees: drawn in full, not hidden by the surface it lies on.
    page.keyboard.press("Escape")
    page.keyboard.press("Escape")
    behind = mark_behind_the_box(page, built, "low")
    page.wait_for_function("() => window.avregScene.pins().length === 3")
    assert page.evaluate("() => window.avregScene.pinOcclusion()") == "hide"

    def blue_near(pin_id: int) -> int:
        at = page.evaluate(f"() => window.avregScene.projectPin({pin_id})")
        rgb = _canvas(page)
        ys, xs = np.mgrid[0 : rgb.shape[0], 0 : rgb.shape[1]]
        near = np.hypot(xs + 0.5 - at["x"], ys + 0.5 - at["y"]) < 8
        bluish = (rgb[..., 2] - rgb[..., 0] > 30) & (rgb[..., 2] > rgb[..., 1] + 15)
        return int((near & bluish).sum())

    assert blue_near(behind["id"]) > 20  # from A: on the face A sees
    page.evaluate(f"() => window.avregScene.viewFrom({built.cam_b})")
    page.evaluate("() => window.avregScene.settle()")
    assert blue_near(behind["id"]) == 0  # from B: behind the box
    page.check("#scene-pins-through")
    assert page.evaluate("() => window.avregScene.pinOcclusion()") == "fade"
    assert blue_near(behind["id"]) > 10  # drawn through the model, faded
    assert page.console_errors == []


def _canvas(page: Any) -> np.ndarray:
    import base64

    page.evaluate("() => window.avregScene.render()")
    url = page.evaluate("() => document.getElementById('scene-canvas').toDataURL('image/png')")
    raw = base64.b64decode(url.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(raw)).convert("RGB")).astype(int)


def test_bcf_and_csv_exports_and_import_from_the_list(live_server, signed_in, tmp_path):
    built = build(live_server)
    s = built.scene
    page = signed_in("operator")
    for i, sev in enumerate(("medium", "critical")):
        q = s.truth_image[box_point(s, i)]
        r = api(
            page,
            "POST",
            f"cameras/{built.cam_a}/annotations",
            {"x": float(q[0]), "y": float(q[1]), "label": f"defect {i}", "severity": sev},
        )
        assert r["status"] == 201
    page.goto(f"{live_server.url}/admin/sites/{built.site_id}/annotations")
    page.wait_for_selector("#annotations-page[data-ready=true]")

    with page.expect_download() as info:
        page.click("#export-bcf")
    path = tmp_path / "site.bcfzip"
    info.value.save_as(path)
    names = zipfile.ZipFile(path).namelist()
    assert "bcf.version" in names and sum(n.endswith("markup.bcf") for n in names) == 2

    # CSV in a chosen frame (and the filters apply).
    page.select_option("#export-frame", "gltf")
    page.select_option("#filter-severity", "critical")
    page.wait_for_selector("#ann-count[data-count='1']")
    href = page.get_attribute("#export-csv", "href")
    assert "frame=gltf" in href and "severity=critical" in href
    with page.expect_download() as info:
        page.click("#export-csv")
    text = Path(info.value.path()).read_text()
    lines = text.strip().splitlines()
    assert len(lines) == 2 and "gltf" in lines[1] and "defect 1" in lines[1]

    # The exported BCF imported back: nothing changes.
    page.set_input_files("#import-file", str(path))
    page.click("#import-button")
    page.wait_for_selector("#bcf-import[data-state=done]")
    assert page.get_attribute("dd[data-key=unchanged]", "data-count") == "2"
    assert page.get_attribute("dd[data-key=created]", "data-count") == "0"
    # A broken file is refused next to the field.
    bad = tmp_path / "bad.bcfzip"
    bad.write_bytes(b"not a zip")
    page.set_input_files("#import-file", str(bad))
    page.click("#import-button")
    page.wait_for_selector("#bcf-import[data-state=failed]")
    assert page.locator("#bcf-import p.error[data-field=file]").is_visible()
    assert page.console_errors == []


def test_a_viewer_sees_marks_but_cannot_mark_or_edit(live_server, signed_in):
    built = build(live_server)
    s = built.scene
    q = s.truth_image[box_point(s)]
    op = signed_in("operator")
    made = api(
        op,
        "POST",
        f"cameras/{built.cam_a}/annotations",
        {"x": float(q[0]), "y": float(q[1]), "label": "crack"},
    )["body"]
    page = signed_in("viewer")
    open_camera(page, live_server.url, built.cam_a)
    page.wait_for_selector(f"#layer-marks g.mark[data-annotation-id='{made['id']}']")
    assert page.locator("#mark-mode").count() == 0 and page.locator("#mark-form").count() == 0
    r = api(page, "POST", f"cameras/{built.cam_a}/annotations", {"x": 10, "y": 10, "label": "x"})
    assert r["status"] == 403
    page.goto(f"{live_server.url}/admin/sites/{built.site_id}/scene")
    page.wait_for_selector("#scene-root[data-ready=true]", state="attached")
    assert page.locator("#scene-mark-toggle").count() == 0
    assert len(page.evaluate("() => window.avregScene.pins()")) == 1
    page.goto(f"{live_server.url}/admin/sites/{built.site_id}/annotations")
    page.wait_for_selector("#annotations-page[data-ready=true]")
    assert page.locator("#bcf-import").count() == 0 and page.locator("#export-bcf").count() == 1
    page.goto(f"{live_server.url}/admin/annotations/{made['id']}")
    page.wait_for_selector("#annotation-page[data-ready=true]")
    assert page.locator("#ann-edit").count() == 0 and page.locator("#comment-form").count() == 0
    assert page.locator("#ann-photo g.pin").count() == 1
    r = api(page, "PATCH", f"annotations/{made['id']}", {"status": "resolved"})
    assert r["status"] == 403
    assert page.console_errors == []


@pytest.mark.skipif(os.environ.get("AVREG_SCREENSHOTS") != "1", reason="AVREG_SCREENSHOTS=1")
def test_screenshot(live_server, signed_in):
    built = build(live_server)
    s = built.scene
    page = signed_in("operator")
    ids = []
    for i, (label, sev) in enumerate(
        (("crack", "high"), ("corrosion", "medium"), ("loose bolt", "low"))
    ):
        q = s.truth_image[box_point(s, i)]
        ids.append(
            api(
                page,
                "POST",
                f"cameras/{built.cam_a}/annotations",
                {
                    "x": float(q[0]),
                    "y": float(q[1]),
                    "label": label,
                    "severity": sev,
                    "note": "seen on the morning round",
                },
            )["body"]["id"]
        )
    api(page, "PATCH", f"annotations/{ids[0]}", {"status": "in_progress", "assignee": "ana"})
    api(
        page,
        "POST",
        f"annotations/{ids[0]}/comments",
        {"text": "Ladder needed; booked for Tuesday."},
    )
    page.set_viewport_size({"width": 1400, "height": 900})
    page.goto(f"{live_server.url}/admin/annotations/{ids[0]}")
    page.wait_for_selector("#annotation-page[data-ready=true]")
    page.wait_for_function(
        "() => [...document.querySelectorAll('#ann-photo image')].every(i => i.getBBox().width > 0)"
    )
    page.wait_for_timeout(300)  # the photo decoded
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    out = SCREENSHOTS / "annotations.png"
    page.screenshot(path=str(out))
    assert out.stat().st_size > 10_000
    page.goto(f"{live_server.url}/admin/sites/{built.site_id}/annotations")
    page.wait_for_selector("#annotations-page[data-ready=true]")
    page.screenshot(path=str(SCREENSHOTS / "annotations-list.png"))
