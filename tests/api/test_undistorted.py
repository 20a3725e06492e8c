"""Known lens distortion end to end (issue 14 §2): a camera with OpenCV k1, k2, p1, p2 is
posed robustly from distorted keypoints, its outliers named, and the photo served
`?undistorted=true` lines up with what a pinhole Unity camera (tests/support/unity.py) sees at
the registration's pose."""

from __future__ import annotations

import io
import re

import numpy as np
import pytest
from PIL import Image

from app.extensions import db
from services.auth import create_user
from services.geometry.calibrated import project_distorted
from services.photos import serving
from tests.services.geometry.test_principal import off_centre_scene
from tests.support import unity
from tests.support.api_setup import camera_with_keypoints
from tests.support.scenes import disconnector_scene

PROBLEM = "application/problem+json"
LENS = {"k1": -0.25, "k2": 0.08, "p1": 0.001, "p2": -0.0008}
DIST = np.array([LENS["k1"], LENS["k2"], LENS["p1"], LENS["p2"], 0.0])
SIGMA_PX = 1.6  # marker blobs drawn in the photo


def blobs_png(centres: np.ndarray, width: int, height: int) -> bytes:
    """A dark photo with a Gaussian blob at each pixel position (origin at the top-left
    corner, so pixel (i, j)'s centre is (i + ½, j + ½))."""
    img = np.zeros((height, width), dtype=np.float64)
    r = int(np.ceil(4 * SIGMA_PX))
    for u, v in centres:
        i0, j0 = int(u) - r, int(v) - r
        xs = np.arange(i0, i0 + 2 * r + 1) + 0.5
        ys = np.arange(j0, j0 + 2 * r + 1) + 0.5
        g = np.exp(-((xs[None, :] - u) ** 2 + (ys[:, None] - v) ** 2) / (2 * SIGMA_PX**2))
        img[j0 : j0 + 2 * r + 1, i0 : i0 + 2 * r + 1] += 240.0 * g
    rgb = np.repeat(np.clip(img, 0, 255).round().astype(np.uint8)[:, :, None], 3, axis=2)
    out = io.BytesIO()
    Image.fromarray(rgb, mode="RGB").save(out, format="PNG")
    return out.getvalue()


def centroid(gray: np.ndarray, near: np.ndarray, half: int = 7) -> np.ndarray:
    i, j = int(near[0]), int(near[1])
    patch = gray[j - half : j + half + 1, i - half : i + half + 1].astype(float)
    patch = np.clip(patch - np.median(gray), 0, None)
    xs = np.arange(i - half, i + half + 1) + 0.5
    ys = np.arange(j - half, j + half + 1) + 0.5
    s = patch.sum()
    return np.array([(patch.sum(axis=0) * xs).sum() / s, (patch.sum(axis=1) * ys).sum() / s])


def decode(data: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(data)) as img:
        return np.asarray(img.convert("L"))


@pytest.fixture
def lens_camera(api):
    """A camera with a known lens; keypoints observed through it, 6 of 40 gross outliers."""
    s = disconnector_scene(seed=7, n=40, noise_px=0.0, focal_scale=0.9, distance=12.0)
    rng = np.random.default_rng(7)
    uv = project_distorted(s.points_world, s.K, DIST, s.R_cam_from_world, s.t_cam_from_world)
    observed = uv + rng.normal(0.0, 0.3, uv.shape)
    bad = rng.choice(40, 6, replace=False)
    observed[bad] += rng.choice([-1, 1], (6, 2)) * rng.uniform(60, 200, (6, 2))
    observed = np.clip(observed, 1, [s.width - 1, s.height - 1])
    _, _, cam = camera_with_keypoints(api, s.names, s.points_world, observed, s.width, s.height)
    K = s.K
    intr = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], **LENS}
    r = api.patch(f"/cameras/{cam['id']}", json={"intrinsics": intr})
    assert r.status_code == 200, r.get_json()
    assert r.get_json()["intrinsics"]["k1"] == pytest.approx(LENS["k1"])
    return s, uv, cam, sorted(s.names[i] for i in bad)


def test_distorted_camera_is_posed_robustly_and_lines_up_undistorted(api, lens_camera):
    s, uv, cam, outliers = lens_camera
    r = api.post(f"/cameras/{cam['id']}/calibrate", json={}, role="operator")
    assert r.status_code == 201, r.get_json()
    reg = r.get_json()
    assert reg["method"] == "fixed"
    assert sorted(reg["rejected_keypoints"]) == outliers
    assert reg["intrinsics"]["k1"] == pytest.approx(LENS["k1"])
    # Residuals are in the photo's own (distorted) pixels: at the keypoint noise level.
    kept = [x for x in reg["residuals"] if not x["rejected"]]
    assert np.median([np.hypot(x["dx"], x["dy"]) for x in kept]) < 0.6
    assert reg["d_pnp"] < 0.8

    # The photo: marker blobs where the lens put 12 of the model points.
    pick = np.arange(0, 40, 3)
    photo = api.post(
        f"/cameras/{cam['id']}/photos",
        data={"file": (io.BytesIO(blobs_png(uv[pick], s.width, s.height)), "p.png")},
        content_type="multipart/form-data",
        role="uploader",
    )
    assert photo.status_code == 201, photo.get_json()
    pid = photo.get_json()["id"]

    und = api.get(f"/photos/{pid}?undistorted=true", role="viewer")
    assert und.status_code == 200 and und.mimetype == "image/png"
    assert und.headers["ETag"].strip('"') != photo.get_json()["sha256"]
    assert und.headers["Cache-Control"] == "private, no-cache"
    latest = api.get(f"/cameras/{cam['id']}/photos/latest?undistorted=true", role="viewer")
    assert latest.status_code == 200 and latest.headers["ETag"] == und.headers["ETag"]
    assert latest.data == und.data
    raw = decode(api.get(f"/photos/{pid}", role="viewer").data)
    flat = decode(und.data)
    assert flat.shape == raw.shape == (s.height, s.width)

    # What Unity draws: SetPositionAndRotation + fieldOfView, WorldToScreenPoint.
    c = api.get(f"/cameras/{cam['id']}/registration?frame=unity", role="viewer").get_json()
    c = c["camera"]
    S = np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0]])
    screen = unity.world_to_screen(
        unity.unity_from_world(s.points_world[pick], S, np.zeros(3)),
        c["position"],
        c["rotation"],
        c["vertical_fov_deg"],
        s.width,
        s.height,
    )
    px = unity.to_image_pixels(screen, s.height)
    in_flat = np.array([centroid(flat, p) for p in px])
    assert np.max(np.linalg.norm(in_flat - px, axis=1)) < 0.35
    # The distorted photo does not line up: the lens moved the markers by pixels.
    moved = np.linalg.norm(uv[pick] - px, axis=1)
    assert np.max(moved) > 4.0

    # d_av at the teleport pose (eqs. 19–21): the overlay is the undistorted photo, so its
    # keypoints sit where the pinhole camera projects the model, up to the residuals.
    viewer = {
        "position": c["position"],
        "rotation": c["rotation"],
        "vertical_fov_deg": c["vertical_fov_deg"],
        "viewport": {"width": s.width, "height": s.height},
    }
    q = api.post(f"/cameras/{cam['id']}/registration/quality", json={"viewer": viewer})
    assert q.status_code == 200, q.get_json()
    assert abs(q.get_json()["d_av"] - reg["d_pnp"]) < 0.3

    # Revalidation and the kept copy: a 304, and a second request does not recompute.
    etag = und.headers["ETag"]
    again = api.get(
        f"/photos/{pid}?undistorted=true", role="viewer", headers={"If-None-Match": etag}
    )
    assert again.status_code == 304

    def fail(*_a, **_k):
        raise AssertionError("recomputed")

    mp = pytest.MonkeyPatch()
    mp.setattr(serving, "undistort_image", fail)
    try:  # the kept copy is found in storage by its derived key
        second = api.get(f"/photos/{pid}?undistorted=true", role="viewer")
    finally:
        mp.undo()
    assert second.status_code == 200 and second.data == und.data
    assert second.headers["ETag"] == etag


def test_undistorted_bad_input_and_no_lens(api, lens_camera):
    s, uv, cam, _ = lens_camera
    data = blobs_png(uv[:3], s.width, s.height)
    pid = api.post(
        f"/cameras/{cam['id']}/photos",
        data={"file": (io.BytesIO(data), "p.png")},
        content_type="multipart/form-data",
        role="uploader",
    ).get_json()["id"]
    r = api.get(f"/photos/{pid}?undistorted=true&max_side=64", role="viewer")
    assert r.status_code == 422 and r.mimetype == PROBLEM
    assert r.get_json()["errors"][0]["field"] == "query.max_side"
    r = api.get(f"/photos/{pid}?undistorted=maybe", role="viewer")
    assert r.status_code == 422 and r.mimetype == PROBLEM
    # Without distortion the undistorted photo is the photo itself.
    K = s.K
    plain = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    assert api.patch(f"/cameras/{cam['id']}", json={"intrinsics": plain}).status_code == 200
    same = api.get(f"/photos/{pid}?undistorted=true", role="viewer")
    assert same.status_code == 200 and same.data == data


def test_distortion_fields_are_validated(api, lens_camera):
    _, _, cam, _ = lens_camera
    cases = [({"k1": 3.0}, "k1"), ({"p1": 0.5}, "p1"), ({"k3": -11}, "k3"), ({"k2": "x"}, "k2")]
    for lens, field in cases:
        intr = {"fx": 900.0, "fy": 900.0, "cx": 640.0, "cy": 512.0, **lens}
        r = api.patch(f"/cameras/{cam['id']}", json={"intrinsics": intr})
        assert r.status_code == 422 and r.mimetype == PROBLEM
        assert any(e["field"].endswith(f"intrinsics.{field}") for e in r.get_json()["errors"])
    assert api.get(f"/cameras/{cam['id']}").get_json()["intrinsics"]["k1"] == LENS["k1"]


def test_principal_point_and_k1_estimated_through_the_api(api):
    X, uv, K, R, _ = off_centre_scene(5, n=300, k1=-0.08, focal_scale=0.8)
    names = [f"P{i}" for i in range(len(X))]
    _, _, cam = camera_with_keypoints(api, names, X, uv, 1280, 1024)
    r = api.post(f"/cameras/{cam['id']}/calibrate", json={"estimate_k1": True})
    assert r.status_code == 201, r.get_json()
    reg = r.get_json()
    est = reg["intrinsics_estimation"]
    assert est["principal_point_estimated"] is True, est
    assert set(est["sigma"]) == {"f_px", "cx_px", "cy_px", "k1"}
    intr = reg["intrinsics"]
    assert abs(intr["cx"] - K[0, 2]) < 4 * est["sigma"]["cx_px"] + 0.2
    assert abs(intr["cy"] - K[1, 2]) < 4 * est["sigma"]["cy_px"] + 0.2
    assert abs(intr["k1"] + 0.08) < 4 * est["sigma"]["k1"] + 1e-3
    # Unity's physical camera takes the principal point as a lens shift (DESIGN §4).
    shift = reg["camera"]["lens_shift"]
    assert shift["x"] == pytest.approx(-(intr["cx"] - 640) / 1280)
    assert shift["y"] == pytest.approx((intr["cy"] - 512) / 1024)
    centred = api.post(
        f"/cameras/{cam['id']}/calibrate", json={"principal_point": "centred"}
    ).get_json()
    assert centred["intrinsics_estimation"] is None and centred["intrinsics"]["cx"] == 640
    bad = api.post(f"/cameras/{cam['id']}/calibrate", json={"principal_point": "left"})
    assert bad.status_code == 422 and bad.mimetype == PROBLEM
    assert any("principal_point" in e["field"] for e in bad.get_json()["errors"])


def test_camera_page_shows_the_lens(app, client, lens_camera):
    _, _, cam, _ = lens_camera
    with app.app_context(), db.unit_of_work() as session:
        create_user(session, username="op", password="correct horse battery", role="operator")
    page = client.get("/admin/login").get_data(as_text=True)
    token = re.search(r'name="csrf_token" type="hidden" value="([^"]+)"', page).group(1)
    form = {"csrf_token": token, "username": "op", "password": "correct horse battery"}
    assert client.post("/admin/login", data=form).status_code in (302, 303)
    html = client.get(f"/admin/cameras/{cam['id']}").get_data(as_text=True)
    assert "Lens distortion k1 = -0.25, k2 = 0.08, p1 = 0.001, p2 = -0.0008" in html
    assert "?undistorted=true" in html
