"""360° tours over the API (issue 16 §2): a tour from registered rig captures (a job stitches
each into a panorama), stations along the chainage with neighbours and poses in every frame,
the panorama levels, and "mark anomaly" from a panorama pixel pinned on the fitted tunnel."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from app.extensions import db
from services.geometry import panorama as P
from services.inspection.rig_render import cast_rays
from tests.support.rig_captures import registered_captures
from tests.support.tours import exact_fit

STATIONS = (80.0, 82.0, 81.0)  # listed out of order: the tour sorts them by chainage
WIDTH = 256


def make_scene(api, app, stations):
    rig, captures, renders = registered_captures(api, stations=stations, width=128, height=96)
    site_id = api.get(f"/rigs/{rig['id']}").get_json()["site_id"]
    with app.app_context(), db.unit_of_work() as session:
        exact_fit(session, site_id, renders[0].truth)
    return {"site_id": site_id, "rig": rig, "captures": captures, "renders": renders}


@pytest.fixture
def scene(api, app):
    """Three stations of a registered rig with their photos, and the exact lining fit."""
    return make_scene(api, app, STATIONS)


def fetch(api, path):
    """GET a file response and close it (send_file keeps the file open until closed)."""
    r = api.get(path, role="viewer")
    r.get_data()
    r.close()
    return r


def _tour(api, scene, **body):
    ids = [c["id"] for c in scene["captures"]]
    r = api.post(
        f"/sites/{scene['site_id']}/tours",
        json={"capture_ids": ids, "width": WIDTH, **body},
        role="operator",
    )
    assert r.status_code == 202, r.get_json()
    out = r.get_json()
    assert out["tour"]["status"] == "queued" and out["tour"]["stations"] == []
    # the job ran once the request committed (JOBS_URL=immediate)
    out["tour"] = api.get(r.headers["Location"] + "?frame=wcs").get_json()
    return out


TILE = 112  # not a divisor of the width: the last column is narrower


def test_a_tour_orders_its_stations_along_the_chainage(api, scene):
    accepted = _tour(api, scene, name="Outflow walk", tile_size=TILE)
    tour_id = accepted["tour"]["id"]
    assert accepted["job"]["kind"] == "tour.build"
    tour = api.get(f"/tours/{tour_id}?frame=wcs", role="viewer").get_json()
    assert tour["status"] == "done" and tour["name"] == "Outflow walk"
    st = tour["stations"]
    assert [s["index"] for s in st] == [0, 1, 2]
    chain = [s["chainage_m"] for s in st]
    assert chain == sorted(chain)
    # the fit's axis point is the first render's station (80 m): chainages 0, 1, 2 m, within
    # the rig's seeded offset along the tunnel
    assert np.allclose(np.diff(chain), 1.0, atol=0.05)
    by_capture = {c["id"]: s for c, s in zip(scene["captures"], STATIONS, strict=True)}
    assert [by_capture[s["capture_id"]] for s in st] == pytest.approx([80.0, 81.0, 82.0])
    assert st[0]["neighbours"] == {"previous": None, "next": 1}
    assert st[1]["neighbours"] == {"previous": 0, "next": 2}
    assert st[2]["neighbours"] == {"previous": 1, "next": None}
    for s, c in zip(st, [80.0, 81.0, 82.0], strict=True):
        render = scene["renders"][STATIONS.index(c)]
        assert np.allclose([s["position"][k] for k in "xyz"], render.truth["rig_centre"], atol=1e-4)
        assert s["surface"] == "cylinder" and s["coverage"] > 0.5
        assert [lv["width"] for lv in s["levels"]] == [WIDTH]
        assert s["seams"]["n_seam_pairs"] > 0
        assert len(s["photometry"]["gains"]) == 7
    listed = api.get(f"/sites/{scene['site_id']}/tours", role="viewer").get_json()
    assert [t["id"] for t in listed["items"]] == [tour_id]
    assert listed["items"][0]["n_stations"] == 3
    # one scene (rendering and registering captures is the slow part) for these too
    check_the_panorama_jpeg(api, tour)
    check_the_tiles(api, tour)
    check_unity_frame(api, tour)
    check_bad_panorama_and_mark_requests(api, tour)


def check_the_panorama_jpeg(api, tour):
    r = fetch(api, f"/tours/{tour['id']}/stations/1/panorama.jpg?level=0")
    assert r.status_code == 200 and r.mimetype == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(r.data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (WIDTH // 2, WIDTH, 3)
    # the middle row (the rig's horizon) is lining, the tunnel's far ends are not seen
    assert img[WIDTH // 4].mean() > 40


def _jpeg(r):
    return cv2.imdecode(np.frombuffer(r.data, np.uint8), cv2.IMREAD_COLOR).astype(np.float64)


def check_the_tiles(api, tour):
    """Level 0 also comes as tiles (issue 16 §2 "full size and tiles"): laid side by side
    they are the full panorama, up to JPEG's re-encoding."""
    level = tour["stations"][1]["levels"][0]
    t = level["tiles"]
    assert t["size"] == TILE and t["rows"] == 2 and t["cols"] == 3  # 256×128 in 112 px
    full = _jpeg(fetch(api, level["url"]))
    mosaic = np.zeros_like(full)
    for row in range(t["rows"]):
        for col in range(t["cols"]):
            r = fetch(api, t["url_template"].format(row=row, col=col))
            assert r.status_code == 200 and r.mimetype == "image/jpeg"
            tile = _jpeg(r)
            h = min(TILE, full.shape[0] - row * TILE)
            w = min(TILE, full.shape[1] - col * TILE)
            assert tile.shape == (h, w, 3)
            mosaic[row * TILE : row * TILE + h, col * TILE : col * TILE + w] = tile
    assert np.abs(mosaic - full).mean() < 2.0  # 0..255
    base = f"/tours/{tour['id']}/stations/1/tiles"
    for path, field in ((f"{base}/0/2/0.jpg", "row"), (f"{base}/0/0/3.jpg", "col"),
                        (f"{base}/4/0/0.jpg", "level")):  # fmt: skip
        r = api.get(path, role="viewer")
        assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == field, path
    assert api.get(f"{base}/0/0/0.jpg", role=None).status_code == 401
    assert api.get(f"/tours/{tour['id']}/stations/9/tiles/0/0/0.jpg").status_code == 404


def check_unity_frame(api, tour):
    """The sphere is Unity's Skybox/Panoramic as it is, for the default mapping."""
    out = api.get(f"/tours/{tour['id']}?frame=unity", role="viewer").get_json()
    assert out["frame"] == "unity" and out["axis_mapping"]
    s = out["stations"][0]
    wcs = s["world"]["position"]
    assert s["position"]["x"] == pytest.approx(wcs["x"], abs=1e-9)
    assert s["position"]["y"] == pytest.approx(wcs["z"], abs=1e-9)  # unity = (x, z, y)
    assert s["position"]["z"] == pytest.approx(wcs["y"], abs=1e-9)
    q = s["sphere"]["rotation"]
    assert abs(q["w"]) == pytest.approx(1.0, abs=1e-9)
    assert s["sphere"]["skybox_rotation_deg"] == pytest.approx(0.0, abs=1e-9)
    # Unity's Skybox/Panoramic lookup, written from Unity's shader, not from our code:
    # u = 0.5 − atan2(dir.z, dir.x)/2π, v (from the top) = acos(dir.y)/π
    rng = np.random.default_rng(0)
    for _ in range(20):
        d_w = rng.normal(size=3)
        d_w /= np.linalg.norm(d_w)
        d_u = np.array([d_w[0], d_w[2], d_w[1]])
        u = (0.5 - math.atan2(d_u[2], d_u[0]) / (2 * math.pi)) % 1.0
        v = math.acos(d_u[1]) / math.pi
        back = P.directions_from_pixels([u * WIDTH], [v * WIDTH / 2], WIDTH, WIDTH // 2)[0]
        assert np.allclose(back, d_w, atol=1e-9)


def test_a_marked_pin_reprojects_onto_its_source_photo_within_1_px(api, app):
    """Issue 16 §2: panorama pixel → ray from the station → fitted cylinder → annotation; the
    pin seen through the source camera's true pose is where the panorama took that pixel."""
    scene = make_scene(api, app, (81.0,))
    tour = _tour(api, scene)["tour"]
    st = tour["stations"][0]
    render = next(
        r for c, r in zip(scene["captures"], scene["renders"], strict=True)
        if c["id"] == st["capture_id"]
    )  # fmt: skip
    rng = np.random.default_rng(3)
    axis = np.asarray(render.truth["axis_direction"])
    photos = api.get(f"/rig-captures/{st['capture_id']}", role="viewer").get_json()["photos"]
    photo_ids = {p["camera_index"]: p["id"] for p in photos}
    marked = 0
    for _ in range(40):
        u, v = float(rng.uniform(0, WIDTH)), float(rng.uniform(0, WIDTH / 2))
        d = P.directions_from_pixels([u], [v], WIDTH, WIDTH // 2)[0]
        if abs(d @ axis) > 0.4:  # towards the tunnel's ends: no camera of the ring there
            continue
        r = api.post(
            f"/tours/{tour['id']}/stations/0/annotations?frame=wcs",
            json={"label": "spall?", "severity": "high", "u": u, "v": v},
            role="operator",
        )
        assert r.status_code == 201, r.get_json()
        a = r.get_json()
        assert a["surface"] == "cylinder"
        detail = a["surface_detail"]
        assert detail["tour_id"] == tour["id"] and detail["station"] == 0
        src = detail["source"]
        i = src["camera_index"]
        R, t = render.cam_from_world(i)
        X = np.array([a["world"][k] for k in "xyz"])
        xc = R @ X + t
        p = render.K[i] @ xc
        true_px = p[:2] / p[2]
        q = np.array([src["pixel"]["x"], src["pixel"]["y"]])
        assert np.linalg.norm(true_px - q) < 1.0
        w, h = render.sizes[i]
        assert 0 <= q[0] <= w and 0 <= q[1] <= h
        # and the true lining seen through that photo pixel is the pin (within 1 cm)
        ray = R.T @ np.linalg.solve(render.K[i], [q[0], q[1], 1.0])
        o = -R.T @ t
        lam = cast_rays(render.tunnel, render.station, o, ray[None, :])[0]
        assert np.linalg.norm(o + lam * ray - X) < 0.01
        assert src["photo_url"].endswith(f"/rig-captures/{st['capture_id']}/photos/{i}")
        # the pin's photo is that capture photo (persisted: read back), the one that sees the
        # pin best: of the cameras it lies in front of and inside, the least off-axis
        assert a["rig_photo_id"] == photo_ids[i] == src["rig_photo_id"]
        seeing = {}
        for j in range(len(render.images)):
            Rj, tj = render.cam_from_world(j)
            xj = Rj @ X + tj
            pj = render.K[j] @ xj
            wj, hj = render.sizes[j]
            if xj[2] > 0 and 0 <= pj[0] / pj[2] <= wj and 0 <= pj[1] / pj[2] <= hj:
                seeing[j] = math.atan2(math.hypot(xj[0], xj[1]), xj[2])
        assert i == min(seeing, key=seeing.get)
        assert src["off_axis_deg"] == pytest.approx(math.degrees(seeing[i]), abs=0.1)
        back = api.get(f"/annotations/{a['id']}?frame=wcs", role="viewer").get_json()
        assert back["rig_photo_id"] == photo_ids[i] and back["photo_id"] is None
        views = [p for p in back["photos"] if p.get("rig_photo_id") == photo_ids[i]]
        assert len(views) == 1 and views[0]["url"] == src["photo_url"]
        assert np.linalg.norm(true_px - [views[0]["pixel"]["x"], views[0]["pixel"]["y"]]) < 1.0
        marked += 1
    assert marked >= 6
    pins = api.get(f"/sites/{scene['site_id']}/annotations?frame=wcs", role="viewer").get_json()
    assert len(pins["items"]) == marked


def test_without_a_fit_the_panorama_is_cast_on_a_sphere(api):
    rig, captures, _ = registered_captures(api, stations=(80.0,), width=96, height=80)
    site_id = api.get(f"/rigs/{rig['id']}").get_json()["site_id"]
    r = api.post(
        f"/sites/{site_id}/tours",
        json={"capture_ids": [captures[0]["id"]], "width": 128, "sphere_radius_m": 4.0},
        role="operator",
    )
    assert r.status_code == 202, r.get_json()
    tour = api.get(r.headers["Location"]).get_json()
    s = tour["stations"][0]
    assert s["surface"] == "sphere" and s["surface_detail"] == {"sphere_radius_m": 4.0}
    assert s["chainage_m"] == pytest.approx(0.0, abs=1e-9)
    # no cylinder and no model: a mark has nothing to land on
    r = api.post(
        f"/tours/{tour['id']}/stations/0/annotations",
        json={"label": "x", "u": 64, "v": 32},
        role="operator",
    )
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "surface"


# ---- bad input ------------------------------------------------------------------------------


@pytest.fixture
def bare_site(api):
    return api.post("/sites", json={"name": "Empty", "kind": "tunnel"}).get_json()


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"capture_ids": []}, "capture_ids"),
        ({"capture_ids": [2**31 - 1]}, "capture_ids.0"),
        ({"capture_ids": [0]}, "capture_ids.0"),
        ({"capture_ids": [1, 1]}, "capture_ids"),
        ({"capture_ids": [1], "width": 1001}, "width"),
        ({"capture_ids": [1], "width": 8}, "width"),
        ({"capture_ids": [1], "method": "best"}, "method"),
        ({"capture_ids": [1], "sphere_radius_m": -1}, "sphere_radius_m"),
        ({"capture_ids": [1], "colour": "red"}, "colour"),
        ({"capture_ids": [1], "tile_size": 100}, "tile_size"),  # not a multiple of 16
        ({"capture_ids": [1], "tile_size": 32}, "tile_size"),
        ({"capture_ids": "1"}, "capture_ids"),
    ],
)
def test_bad_tour_requests_name_the_field(api, bare_site, body, field):
    r = api.post(f"/sites/{bare_site['id']}/tours", json=body, role="operator")
    assert r.status_code == 422, r.get_json()
    assert r.mimetype == "application/problem+json"
    assert field in [e["field"] for e in r.get_json()["errors"]]


def test_captures_of_another_site_or_without_photos_are_refused(api, bare_site):
    rig, captures, _ = registered_captures(api, stations=(80.0,), width=64, height=48,
                                           photos=False)  # fmt: skip
    cid = captures[0]["id"]
    r = api.post(f"/sites/{bare_site['id']}/tours", json={"capture_ids": [cid]}, role="operator")
    assert r.status_code == 422 and "not a capture of site" in r.get_json()["detail"]
    site_id = api.get(f"/rigs/{rig['id']}").get_json()["site_id"]
    r = api.post(f"/sites/{site_id}/tours", json={"capture_ids": [cid]}, role="operator")
    assert r.status_code == 422
    assert r.get_json()["errors"][0]["field"] == "capture_ids.0"
    assert "no photo" in r.get_json()["detail"]
    assert api.get(f"/sites/{site_id}/tours").get_json()["items"] == []  # nothing half-made


def test_tours_need_a_token_and_the_operator_role(api, bare_site):
    path = f"/sites/{bare_site['id']}/tours"
    assert api.post(path, json={"capture_ids": [1]}, role=None).status_code == 401
    assert api.post(path, json={"capture_ids": [1]}, role="viewer").status_code == 403
    assert api.get(path, role=None).status_code == 401
    assert api.get("/sites/999999/tours").status_code == 404
    assert api.get("/tours/999999").status_code == 404
    assert api.get("/tours/999999/stations/0/panorama.jpg").status_code == 404


def check_bad_panorama_and_mark_requests(api, tour):
    base = f"/tours/{tour['id']}/stations"
    assert api.get(f"{base}/7/panorama.jpg").status_code == 404
    r = api.get(f"{base}/0/panorama.jpg?level=3")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "level"
    assert api.get(f"{base}/0/panorama.jpg?level=x").status_code == 422
    bad = [
        ({"label": "x", "u": -1, "v": 10}, "u"),
        ({"label": "x", "u": 10, "v": WIDTH}, "v"),
        ({"label": "", "u": 10, "v": 10}, "label"),
        ({"label": "x", "u": 10, "v": 10, "surface": "overlay"}, "surface"),
        ({"label": "x", "u": 10, "v": 10, "level": 2}, "level"),
        ({"label": "x", "u": "a", "v": 10}, "u"),
        ({"label": "x", "v": 10}, "u"),
        ({"label": "x", "u": 10, "v": 10, "severity": "dire"}, "severity"),
    ]
    for body, field in bad:
        r = api.post(f"{base}/0/annotations", json=body, role="operator")
        assert r.status_code == 422, (body, r.get_json())
        assert field in [e["field"] for e in r.get_json()["errors"]], (body, r.get_json())
    assert api.post(f"{base}/0/annotations", json={"label": "x", "u": 1, "v": 1},
                    role="viewer").status_code == 403  # fmt: skip
    assert api.post(f"{base}/9/annotations", json={"label": "x", "u": 1, "v": 1},
                    role="operator").status_code == 404  # fmt: skip
    assert api.get(f"/sites/{tour['site_id']}/annotations").get_json()["items"] == []
