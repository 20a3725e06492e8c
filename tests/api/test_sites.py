"""Sites, assets and model keypoints through the API."""

from __future__ import annotations

PROBLEM = "application/problem+json"


def make_site(api, name="Substation A", **extra):
    r = api.post("/sites", json={"name": name, "kind": "substation", **extra}, role="operator")
    assert r.status_code == 201, r.get_json()
    return r.get_json()


def test_create_get_list_site(api):
    site = make_site(api, description="north yard", timezone="America/Sao_Paulo")
    assert site["axis_mapping"] == "unity = (x, z, y) + (0, 0, 0)"
    got = api.get(f"/sites/{site['id']}", role="viewer").get_json()
    assert got["name"] == "Substation A" and got["timezone"] == "America/Sao_Paulo"
    listed = api.get("/sites", role="viewer").get_json()
    assert [s["id"] for s in listed["items"]] == [site["id"]] and listed["next_cursor"] is None


def test_site_pagination_walks_every_item_once(api):
    ids = [make_site(api, name=f"S{i}")["id"] for i in range(7)]
    seen, cursor = [], None
    while True:
        q = "/sites?limit=3" + (f"&cursor={cursor}" if cursor else "")
        page = api.get(q, role="viewer").get_json()
        seen += [s["id"] for s in page["items"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen == ids


def test_bad_cursor_is_422_naming_cursor(api):
    r = api.get("/sites?cursor=%%%garbage", role="viewer")
    assert r.status_code == 422 and r.mimetype == PROBLEM
    assert r.get_json()["errors"][0]["field"] == "query.cursor"


def test_duplicate_site_name_is_409(api):
    make_site(api)
    r = api.post("/sites", json={"name": "Substation A", "kind": "substation"}, role="operator")
    assert r.status_code == 409 and r.mimetype == PROBLEM
    assert r.get_json()["errors"][0]["field"] == "name"


def test_site_validation_names_fields(api):
    r = api.post("/sites", json={"name": "", "kind": "castle", "timezone": "Mars/Olympus"})
    assert r.status_code == 422 and r.mimetype == PROBLEM
    fields = {e["field"] for e in r.get_json()["errors"]}
    assert {"name", "kind", "timezone"} <= fields
    r = api.post("/sites", json={"name": "x", "kind": "substation", "colour": "red"})
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "colour"


def test_axis_mapping_override_and_refusal(api):
    flip_x = {"matrix": [[-1, 0, 0], [0, 0, 1], [0, -1, 0]], "offset": [1, 2, 3]}
    # det = -1·(0·0 − 1·(−1)) = −1: a reflection, accepted
    site = make_site(api, axis_mapping=flip_x)
    assert site["axis_mapping_matrix"]["matrix"] == flip_x["matrix"]
    assert site["axis_mapping_matrix"]["offset"] == [1, 2, 3]
    rotation = {"matrix": [[1, 0, 0], [0, 0, -1], [0, 1, 0]]}  # det +1: not a handedness flip
    r = api.post("/sites", json={"name": "B", "kind": "substation", "axis_mapping": rotation})
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "axis_mapping"
    r = api.patch(
        f"/sites/{site['id']}", json={"axis_mapping": {"matrix": [[2, 0, 0], [0, 0, 1], [0, 1, 0]]}}
    )
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "axis_mapping"
    r = api.patch(f"/sites/{site['id']}", json={"axis_mapping": None})
    assert r.status_code == 200 and r.get_json()["axis_mapping"].startswith("unity = (x, z, y)")


def test_assets_and_model_keypoints(api):
    site = make_site(api)
    r = api.post(
        f"/sites/{site['id']}/assets",
        json={"name": "Q1", "kind": "disconnector", "scada_tag": "SS1.Q1"},
    )
    assert r.status_code == 201
    asset = r.get_json()
    pts = [{"name": f"A{i}", "x": i, "y": 2.0 * i, "z": 0.5} for i in range(1, 13)]
    r = api.put(f"/assets/{asset['id']}/model-keypoints", json=pts)
    assert r.status_code == 200 and len(r.get_json()["items"]) == 12
    # PUT replaces the set
    r = api.put(f"/assets/{asset['id']}/model-keypoints", json=pts[:4])
    got = api.get(f"/assets/{asset['id']}/model-keypoints", role="viewer").get_json()["items"]
    assert [p["name"] for p in got] == ["A1", "A2", "A3", "A4"]
    assert api.get(f"/assets/{asset['id']}", role="viewer").get_json()["n_model_keypoints"] == 4
    listed = api.get(f"/sites/{site['id']}/assets", role="viewer").get_json()
    assert [a["name"] for a in listed["items"]] == ["Q1"]


def test_model_keypoint_bad_input_keeps_the_old_set(api):
    site = make_site(api)
    asset = api.post(
        f"/sites/{site['id']}/assets", json={"name": "Q1", "kind": "disconnector"}
    ).get_json()
    good = [{"name": "A1", "x": 0, "y": 0, "z": 0}]
    api.put(f"/assets/{asset['id']}/model-keypoints", json=good)
    dup = [{"name": "A1", "x": 0, "y": 0, "z": 0}, {"name": "A1", "x": 1, "y": 0, "z": 0}]
    r = api.put(f"/assets/{asset['id']}/model-keypoints", json=dup)
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "1.name"
    r = api.put(
        f"/assets/{asset['id']}/model-keypoints",
        data='[{"name": "A2", "x": NaN, "y": 0, "z": 0}]',
        content_type="application/json",
    )
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"].startswith("0.x")
    r = api.put(f"/assets/{asset['id']}/model-keypoints", json={"name": "A1"})
    assert r.status_code == 422
    got = api.get(f"/assets/{asset['id']}/model-keypoints").get_json()["items"]
    assert [p["name"] for p in got] == ["A1"]


def test_unknown_site_and_asset_are_404(api):
    r = api.get("/sites/999", role="viewer")
    assert r.status_code == 404 and r.mimetype == PROBLEM and r.get_json()["status"] == 404
    assert api.post("/sites/999/assets", json={"name": "x", "kind": "k"}).status_code == 404
    assert api.put("/assets/999/model-keypoints", json=[]).status_code == 404


def test_duplicate_asset_name_and_scada_tag_are_409(api):
    site = make_site(api)
    api.post(f"/sites/{site['id']}/assets", json={"name": "Q1", "kind": "d", "scada_tag": "T1"})
    r = api.post(f"/sites/{site['id']}/assets", json={"name": "Q1", "kind": "d"})
    assert r.status_code == 409 and r.get_json()["errors"][0]["field"] == "name"
    r = api.post(f"/sites/{site['id']}/assets", json={"name": "Q2", "kind": "d", "scada_tag": "T1"})
    assert r.status_code == 409 and r.get_json()["errors"][0]["field"] == "scada_tag"
