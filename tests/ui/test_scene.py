"""The 3D view (issue 5 §4) in a real browser: the view from a camera puts the photo's
keypoints on the model's (checked on the canvas pixels), moving away raises d_av, and above the
camera's threshold the photo gives way to a camera icon."""

from __future__ import annotations

import base64
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import expect
from scipy import ndimage

from tests.support.scenes import look_at

WIDTH, HEIGHT = 960, 720
FOCAL_SCALE = 1.5
DOT_RADIUS = 4.0
BACKGROUND = (38, 44, 52)
GREEN = (0, 255, 0)
SCREENSHOTS = Path(__file__).resolve().parents[2] / "docs" / "screenshots"


@dataclass(frozen=True)
class Built:
    site_id: int
    camera_id: int
    names: list[str]
    pixels: np.ndarray  # (n, 2) the keypoints in the photo, px
    eye: np.ndarray  # (3,) the camera centre, world metres
    centre: np.ndarray  # (3,) the centre of the model keypoints, world metres
    K: np.ndarray
    R: np.ndarray  # cam_from_world
    t: np.ndarray


def _model_points() -> tuple[list[str], np.ndarray]:
    """A switch-like object, a few metres across, in world metres (z up), depth spread ±1.5 m."""
    rng = np.random.default_rng(4)
    pts = np.array([3.0, -2.0, 2.5]) + rng.uniform([-3, -1.5, -2], [3, 1.5, 2], size=(40, 3))
    return [f"K{i + 1}" for i in range(len(pts))], pts


def _spread(pixels: np.ndarray, min_px: float) -> np.ndarray:
    """Indices of points at least `min_px` apart in the image (greedy), so markers stay apart."""
    kept: list[int] = []
    for i, p in enumerate(pixels):
        if all(np.linalg.norm(p - pixels[j]) >= min_px for j in kept):
            kept.append(i)
    return np.array(kept)


def _photo(pixels: np.ndarray) -> bytes:
    """A dark photo with a bright green disc at each keypoint pixel (pixel centres at i + ½)."""
    img = np.empty((HEIGHT, WIDTH, 3), np.uint8)
    img[:] = BACKGROUND
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH] + 0.5
    for u, v in pixels:
        img[(xx - u) ** 2 + (yy - v) ** 2 <= DOT_RADIUS**2] = GREEN
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, "PNG")
    return buf.getvalue()


def build_scene(live_server: Any, intrinsics: dict[str, float] | None = None) -> Built:
    """Site, asset with model keypoints, a camera registered from keypoints projected through a
    known pose, and its photo, through the services on the live server's database. With
    `intrinsics` ({fx, fy, cx, cy}) the camera has known intrinsics; otherwise f is found."""
    from services import catalog, registration
    from services.photos.ingest import ingest_photo

    names, world = _model_points()
    centre = world.mean(axis=0)
    eye = centre + np.array([9.0, -8.0, 3.5])
    R, t = look_at(eye, centre)
    f = FOCAL_SCALE * HEIGHT
    i = intrinsics or {"fx": f, "fy": f, "cx": WIDTH / 2, "cy": HEIGHT / 2}
    cam = world @ R.T + t
    pixels = cam[:, :2] / cam[:, 2:] * [i["fx"], i["fy"]] + [i["cx"], i["cy"]]
    keep = _spread(pixels, 45.0)[:14]
    names, world, pixels = [names[i] for i in keep], world[keep], pixels[keep]
    assert len(names) >= 10
    assert ((pixels > 20) & (pixels < [WIDTH - 20, HEIGHT - 20])).all()
    with live_server.work() as session:
        site = catalog.create_site(session, name="Yard", kind="substation")
        asset = catalog.create_asset(session, site.id, name="Q1", kind="disconnector")
        catalog.replace_model_keypoints(
            session, asset.id, [(n, *map(float, p)) for n, p in zip(names, world, strict=True)]
        )
        camera = catalog.create_camera(
            session,
            asset.id,
            name="C1",
            mode="color",
            width=WIDTH,
            height=HEIGHT,
            intrinsics=intrinsics,
        )
        catalog.replace_keypoints(
            session,
            camera.id,
            [(n, float(u), float(v)) for n, (u, v) in zip(names, pixels, strict=True)],
            max_keypoints=1000,
        )
        registration.calibrate_camera(
            session, camera.id, registration.CalibrationRequest(), created_by="test"
        )
        ingest_photo(
            session,
            live_server.app.extensions["storage"],
            camera.id,
            _photo(pixels),
            max_bytes=50_000_000,
            max_pixels=64_000_000,
        )
        # A second, unregistered camera: listed, but it has nothing to view from.
        catalog.create_camera(session, asset.id, name="C2", mode="thermal", width=320, height=240)
        Kt = np.array([[i["fx"], 0, i["cx"]], [0, i["fy"], i["cy"]], [0, 0, 1]])
        return Built(site.id, camera.id, names, pixels, eye, centre, Kt, R, t)


def open_scene(page: Any, url: str) -> dict[str, Any]:
    page.goto(url)
    page.wait_for_selector("#scene-root[data-ready=true]", state="attached")
    return page.evaluate("() => window.avregScene.settle()")


def canvas_pixels(page: Any) -> np.ndarray:
    data_url = page.evaluate("() => document.getElementById('scene-canvas').toDataURL('image/png')")
    raw = base64.b64decode(data_url.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(raw)).convert("RGB")).astype(int)


def blobs(mask: np.ndarray, min_pixels: int = 8) -> np.ndarray:
    """Centroids (n, 2) of the mask's connected parts, pixel-corner coordinates (x, y)."""
    labels, n = ndimage.label(mask)
    out = []
    for i in range(1, n + 1):
        ys, xs = np.nonzero(labels == i)
        if len(xs) >= min_pixels:
            out.append((xs.mean() + 0.5, ys.mean() + 0.5))
    return np.array(out).reshape(-1, 2)


def green(img: np.ndarray) -> np.ndarray:
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (g > 150) & (r < 110) & (b < 110)


def magenta(img: np.ndarray) -> np.ndarray:
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (r > 150) & (b > 150) & (g < 110)


def nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each row of a, the distance to the nearest row of b."""
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2).min(axis=1)


def orbit(page: Any, degrees: float) -> dict[str, Any]:
    """Turn the viewer about the orbit target (the camera's up axis) through the controls."""
    return page.evaluate(
        """async (degrees) => {
            const s = window.avregScene, c = s.camera, ctl = s.controls;
            const offset = c.position.clone().sub(ctl.target);
            offset.applyAxisAngle(c.up, degrees * Math.PI / 180);
            c.position.copy(ctl.target).add(offset);
            ctl.update();
            return s.settle();
        }""",
        degrees,
    )


@pytest.mark.parametrize(
    "intrinsics",
    [
        None,  # f found by the registration, principal point at the centre
        # Known intrinsics, off-centre principal point and fx ≠ fy: a view offset and an aspect
        # other than the canvas's in three.js.
        {"fx": 1120.0, "fy": 1060.0, "cx": 530.0, "cy": 330.0},
    ],
    ids=["found-f", "known-off-centre"],
)
def test_view_from_a_camera_puts_the_photo_on_the_model(live_server, signed_in, intrinsics):
    built = build_scene(live_server, intrinsics)
    page = signed_in("viewer")
    st = open_scene(
        page, f"{live_server.url}/admin/sites/{built.site_id}/scene?camera={built.camera_id}"
    )
    assert st["selected"] == built.camera_id and st["mode"] == "camera"
    # Letterboxed to the photo: the canvas is the photo, scaled.
    cw, ch = st["canvas"]["width"], st["canvas"]["height"]
    assert abs(cw / ch - WIDTH / HEIGHT) < 2 / ch
    scale = cw / WIDTH

    reg = page.evaluate(
        f"() => window.avreg.api('GET', 'cameras/{built.camera_id}/registration?frame=gltf')"
    )
    observed = np.array([[r["x"], r["y"]] for r in reg["residuals"]])
    reprojected = observed + np.array([[r["dx"], r["dy"]] for r in reg["residuals"]])
    assert reg["d_pnp"] < 0.01

    img = canvas_pixels(page)
    photo_dots = blobs(green(img))
    model_marks = blobs(magenta(img))
    assert len(photo_dots) == len(built.names) and len(model_marks) == len(built.names)
    # The photo's dots and the model's keypoints coincide on screen …
    assert nearest(photo_dots, model_marks).max() < 2.0
    # … where the registration says: its keypoints (photo) and reprojections (model), scaled.
    assert nearest(photo_dots, observed * scale).max() < 2.0
    assert nearest(model_marks, reprojected * scale).max() < 2.0
    # The page's own projection of the model keypoints is what was drawn.
    drawn = np.array(
        [
            [p["x"], p["y"]]
            for p in page.evaluate(f"() => avregScene.project({built.camera_id}, 'model')")
        ]
    )
    assert nearest(drawn, model_marks).max() < 1.0

    # d_av at the registration's pose: the PnP residual only, and the server agrees (from the
    # camera centre both point sets lie on the same rays, whatever the intrinsics).
    assert st["dav"] < 0.5 and abs(st["serverDav"] - st["dav"]) < 0.05
    assert st["overlayVisible"] and not st["iconVisible"]
    assert page.locator("#scene-hud").get_attribute("data-overlay") == "shown"
    assert page.locator("#scene-hud .scene-hud-state").inner_text() == "photo shown"
    assert page.locator("#scene-cameras li.on").inner_text().startswith("C1")
    assert page.locator("#scene-cameras li", has_text="C2").locator("button").is_disabled()
    assert page.console_errors == []


def test_moving_away_raises_d_av_and_hides_the_photo_above_the_threshold(live_server, signed_in):
    built = build_scene(live_server)
    page = signed_in("viewer")
    start = open_scene(
        page, f"{live_server.url}/admin/sites/{built.site_id}/scene?camera={built.camera_id}"
    )
    near = orbit(page, 2.0)
    assert start["dav"] < near["dav"] < near["threshold"]
    assert near["overlayVisible"] and not near["iconVisible"]
    assert abs(near["serverDav"] - near["dav"]) < 0.01 * near["dav"] + 0.05
    assert near["serverVisible"] is True
    assert len(blobs(green(canvas_pixels(page)))) > 0

    far = orbit(page, 35.0)
    assert far["dav"] > far["threshold"] == 50.0 and far["dav"] > near["dav"]
    assert abs(far["serverDav"] - far["dav"]) < 0.01 * far["dav"]
    assert far["serverVisible"] is False
    assert not far["overlayVisible"] and far["iconVisible"]
    hud = page.locator("#scene-hud")
    assert hud.get_attribute("data-overlay") == "hidden"
    assert "photo hidden" in hud.inner_text()
    assert float(hud.locator(".scene-hud-dav").inner_text()) == pytest.approx(far["dav"], abs=0.01)
    # The photo is no longer drawn (no green left on the canvas); the model keypoints still are.
    img = canvas_pixels(page)
    assert green(img).sum() == 0 and len(blobs(magenta(img))) > 0

    # "Show photos at any d_av" brings it back at the same pose.
    page.check("#scene-always-photos")
    again = page.evaluate("() => window.avregScene.settle()")
    assert again["overlayVisible"] and green(canvas_pixels(page)).sum() > 0

    # And "View from this camera" goes back to the pose: d_av drops to the residual again.
    page.uncheck("#scene-always-photos")
    page.click("#scene-cameras li:has-text('C1') button")
    back = page.evaluate("() => window.avregScene.settle()")
    assert back["dav"] < 0.5 and back["overlayVisible"]
    assert page.console_errors == []


def test_overview_lists_cameras_and_teleports_from_the_list(live_server, signed_in):
    built = build_scene(live_server)
    page = signed_in("viewer")
    st = open_scene(page, f"{live_server.url}/admin/sites/{built.site_id}/scene")
    assert st["selected"] is None and st["mode"] == "free"
    assert page.locator("#scene-cameras li").count() == 2
    assert f"{len(built.names)} model keypoints · 1 of 2 cameras registered" in page.inner_text(
        "#scene-status"
    )
    # The site page links here.
    page.goto(f"{live_server.url}/admin/sites/{built.site_id}")
    page.click("text=Open the 3D view")
    page.wait_for_selector("#scene-root[data-ready=true]", state="attached")
    page.click("#scene-cameras li:has-text('C1') button")
    st = page.evaluate("() => window.avregScene.settle()")
    assert st["selected"] == built.camera_id and st["dav"] < 0.5
    assert page.url.endswith(f"/scene?camera={built.camera_id}")  # a link to this view
    assert green(canvas_pixels(page)).sum() > 0

    # A new photo arrives (photo.created on the event stream): the overlay shows it.
    from services.photos.ingest import ingest_photo

    with live_server.work() as session:
        photo = ingest_photo(
            session,
            live_server.app.extensions["storage"],
            built.camera_id,
            _photo(np.empty((0, 2))),  # no dots
            max_bytes=50_000_000,
            max_pixels=64_000_000,
        ).photo.id
    page.wait_for_function(
        "([c, p]) => avregScene.cameras.get(c).photoId === p", arg=[built.camera_id, photo]
    )
    page.evaluate("() => window.avregScene.settle()")
    assert green(canvas_pixels(page)).sum() == 0
    assert page.console_errors == []


def test_the_site_model_is_drawn_in_the_registration_frame(live_server, signed_in):
    """A red box in the site's GLB (glTF frame: (x, z, −y) of the world) between the camera and
    the keypoints shows where the registration projects the box's centre."""
    import trimesh

    from services.annotations.site_model import put_model

    built = build_scene(live_server)
    # On the ray of a pixel away from every keypoint marker, half way to the keypoints.
    pixel = np.array([170.0, 560.0])
    assert nearest(pixel[None], built.pixels).min() > 60
    ray = built.R.T @ np.linalg.solve(built.K, [*pixel, 1.0])
    depth = 0.5 * float((built.R @ built.centre + built.t)[2])
    box_world = built.eye + depth * ray
    G = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    box = trimesh.creation.box(extents=(0.25, 0.25, 0.25))
    box.apply_translation(G @ box_world)
    box.visual.face_colors = [255, 0, 0, 255]
    glb = trimesh.Scene(box).export(file_type="glb")
    with live_server.work() as session:
        put_model(
            session,
            live_server.app.extensions["storage"],
            built.site_id,
            glb,
            filename="box.glb",
            uploaded_by="test",
        )
    page = signed_in("viewer")
    st = open_scene(
        page, f"{live_server.url}/admin/sites/{built.site_id}/scene?camera={built.camera_id}"
    )
    assert page.evaluate("() => !!avregScene.scene.getObjectByName('site-model')")
    # Seen from the camera the model is its outline over a faint fill, so the photo shows
    # through (issue 15 §3): the box's edges, centred where the registration projects it.
    expect(page.locator("#scene-root")).to_have_attribute("data-model-look", "outline")
    img = canvas_pixels(page)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    assert len(blobs((r > 50) & (g < 25) & (b < 25), min_pixels=30)) == 0  # no solid red box
    edges = (r < 60) & (g > 200) & (b > 150) & (b < 240)  # the outline's aquamarine
    ys, xs = np.nonzero(edges)
    assert len(xs) > 30
    centre = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
    assert np.linalg.norm(centre - pixel * st["canvas"]["width"] / WIDTH) < 3.0

    # A new calibration (registration.updated on the event stream) is picked up in place: the
    # view stays with the camera, on the new registration and its wider overlay.
    from services import registration

    with live_server.work() as session:
        reg = registration.calibrate_camera(
            session,
            built.camera_id,
            registration.CalibrationRequest(overlay_width=20.0),
            created_by="test",
        ).id
    page.wait_for_function(
        "([c, r]) => avregScene.ready && avregScene.cameras.get(c)?.reg?.id === r",
        arg=[built.camera_id, reg],
    )
    st = page.evaluate("() => window.avregScene.settle()")
    assert st["selected"] == built.camera_id and st["mode"] == "camera" and st["dav"] < 0.5
    width = page.evaluate(f"() => avregScene.cameras.get({built.camera_id}).overlay.scale.x")
    assert width == pytest.approx(20.0)
    width = page.evaluate(f"() => avregScene.cameras.get({built.camera_id}).overlay.scale.x")
    assert width == pytest.approx(20.0)
    assert page.console_errors == []
    assert page.console_errors == []


def test_a_camera_of_another_site_is_not_found(live_server, signed_in):
    built = build_scene(live_server)
    from services import catalog

    with live_server.work() as session:
        other = catalog.create_site(session, name="Elsewhere", kind="tunnel").id
    page = signed_in("viewer")
    for query in (f"{other}/scene?camera={built.camera_id}", f"{built.site_id}/scene?camera=x"):
        response = page.goto(f"{live_server.url}/admin/sites/{query}")
        assert response.status == 404
    assert page.goto(f"{live_server.url}/admin/sites/999999/scene").status == 404


@pytest.mark.skipif(os.environ.get("AVREG_SCREENSHOTS") != "1", reason="AVREG_SCREENSHOTS=1")
def test_screenshot(live_server, signed_in):
    from services.demo.load import load_demo

    with live_server.work() as session:
        load_demo(session, storage=live_server.app.extensions["storage"], tunnel=False)
        from sqlalchemy import select

        from models import Camera, Site

        site = session.scalar(select(Site))
        camera = session.scalars(select(Camera).order_by(Camera.id)).first()
        site_id, camera_id = site.id, camera.id
    page = signed_in("operator")
    open_scene(page, f"{live_server.url}/admin/sites/{site_id}/scene?camera={camera_id}")
    orbit(page, 1.0)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "scene.png"))
    page.check("#scene-always-photos")
    page.click("#scene-overview")
    page.evaluate("() => window.avregScene.settle()")
    page.screenshot(path=str(SCREENSHOTS / "scene-overview.png"))
    assert page.console_errors == []
