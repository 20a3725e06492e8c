"""IEC 104 links per site (issue 18 §2): create, read, replace, delete; every bad field a
problem+json 4xx naming it; the gateway's view of the enabled links."""

from __future__ import annotations

import pytest

PROBLEM = "application/problem+json"


@pytest.fixture
def site(api):
    site = api.post("/sites", json={"name": "Sub", "kind": "substation"}).get_json()
    for tag in ("Q1", "Q2"):
        r = api.post(
            f"/sites/{site['id']}/assets",
            json={"name": tag, "kind": "disconnector", "scada_tag": tag},
        )
        assert r.status_code == 201, r.get_json()
    return site


def link_body(**over):
    body = {
        "host": "127.0.0.1",
        "port": 2404,
        "points": [
            {"common_address": 47, "ioa": 100, "tag": "Q1"},
            {"common_address": 47, "ioa": 101, "tag": "Q2"},
        ],
    }
    body.update(over)
    return body


def fields(response):
    assert response.mimetype == PROBLEM, response.get_data(as_text=True)
    return {e["field"] for e in response.get_json().get("errors", [])}


def test_create_read_replace_delete(api, site, app):
    path = f"/sites/{site['id']}/scada/iec104-links"
    r = api.post(path, json=link_body())
    assert r.status_code == 201, r.get_json()
    link = r.get_json()
    assert link["site_id"] == site["id"] and link["enabled"] is True
    assert link["points"] == link_body()["points"]
    listed = api.get(path, role="operator").get_json()["items"]
    assert [x["id"] for x in listed] == [link["id"]]
    one = api.get(f"/scada/iec104-links/{link['id']}", role="operator")
    assert one.status_code == 200 and one.get_json()["port"] == 2404

    r = api.put(
        f"/scada/iec104-links/{link['id']}",
        json=link_body(
            host="RTU-1.example", port=2405, enabled=False, points=[link_body()["points"][0]]
        ),
    )
    assert r.status_code == 200, r.get_json()
    assert r.get_json()["host"] == "rtu-1.example" and len(r.get_json()["points"]) == 1

    from app.extensions import db
    from services.scada.links import enabled_links

    with app.app_context():
        assert enabled_links(db.session) == []  # disabled: the gateway skips it
        api.put(f"/scada/iec104-links/{link['id']}", json=link_body())
        ((host, port, points),) = enabled_links(db.session)
        assert (host, port) == ("127.0.0.1", 2404)
        assert [(p.common_address, p.ioa, p.tag) for p in points] == [
            (47, 100, "Q1"),
            (47, 101, "Q2"),
        ]
        assert enabled_links(db.session, [site["id"] + 1]) == []

    assert api.delete(f"/scada/iec104-links/{link['id']}").status_code == 204
    assert api.get(f"/scada/iec104-links/{link['id']}").status_code == 404
    assert api.get(path).get_json()["items"] == []


BAD_FIELDS = [
    ({"port": 0}, "port"),
    ({"port": 65536}, "port"),
    ({"host": "bad host!"}, "host"),
    ({"host": ""}, "host"),
    ({"host": "::1"}, "host"),
    ({"host": "a..b"}, "host"),
    ({"points": []}, "points"),
    ({"points": [{"common_address": 0, "ioa": 1, "tag": "Q1"}]}, "points.0.common_address"),
    ({"points": [{"common_address": 65535, "ioa": 1, "tag": "Q1"}]}, "points.0.common_address"),
    ({"points": [{"common_address": 1, "ioa": 16777216, "tag": "Q1"}]}, "points.0.ioa"),
    ({"points": [{"common_address": 1, "ioa": -1, "tag": "Q1"}]}, "points.0.ioa"),
    ({"points": [{"common_address": 1, "ioa": 1, "tag": "Q1", "extra": 1}]}, "points.0.extra"),
    ({"enabled": "maybe"}, "enabled"),
    ({"colour": "red"}, "colour"),
]


def test_bad_fields_are_named(api, site):
    path = f"/sites/{site['id']}/scada/iec104-links"
    for over, field in BAD_FIELDS:
        r = api.post(path, json=link_body(**over))
        assert r.status_code == 422, (over, r.get_json())
        assert any(f == field or f.startswith(field) for f in fields(r)), (fields(r), field)
    assert api.get(path).get_json()["items"] == []


def test_domain_checks_name_the_point(api, site):
    path = f"/sites/{site['id']}/scada/iec104-links"
    unknown = link_body(points=[{"common_address": 1, "ioa": 1, "tag": "NOPE"}])
    r = api.post(path, json=unknown)
    assert r.status_code == 422 and fields(r) == {"points[0].tag"}
    twice = link_body(
        points=[
            {"common_address": 1, "ioa": 1, "tag": "Q1"},
            {"common_address": 1, "ioa": 1, "tag": "Q2"},
        ]
    )
    r = api.post(path, json=twice)
    assert r.status_code == 422 and fields(r) == {"points[1].ioa"}
    same_tag = link_body(
        points=[
            {"common_address": 1, "ioa": 1, "tag": "Q1"},
            {"common_address": 2, "ioa": 1, "tag": "Q1"},
        ]
    )
    r = api.post(path, json=same_tag)
    assert r.status_code == 422 and fields(r) == {"points[1].tag"}
    # A tag of another site is not this site's.
    other = api.post("/sites", json={"name": "Other", "kind": "substation"}).get_json()
    api.post(
        f"/sites/{other['id']}/assets",
        json={"name": "X", "kind": "disconnector", "scada_tag": "X9"},
    )
    r = api.post(path, json=link_body(points=[{"common_address": 1, "ioa": 1, "tag": "X9"}]))
    assert r.status_code == 422 and fields(r) == {"points[0].tag"}
    # One link per host and port, whichever site.
    assert api.post(path, json=link_body()).status_code == 201
    r = api.post(
        f"/sites/{other['id']}/scada/iec104-links",
        json=link_body(points=[{"common_address": 1, "ioa": 1, "tag": "X9"}]),
    )
    assert r.status_code == 409 and fields(r) == {"port"}
    assert api.get(f"/sites/{other['id']}/scada/iec104-links").get_json()["items"] == []


def test_missing_things_and_roles(api, site):
    assert api.post("/sites/999999/scada/iec104-links", json=link_body()).status_code == 404
    assert api.get("/sites/999999/scada/iec104-links").status_code == 404
    assert api.put("/scada/iec104-links/999999", json=link_body()).status_code == 404
    assert api.delete("/scada/iec104-links/999999").status_code == 404
    # an id no 32-bit column can hold is simply not found (schemathesis found a driver overflow)
    huge = 21042012294030001153507328
    for method in (api.get, api.delete):
        assert method(f"/scada/iec104-links/{huge}").status_code == 404
    assert api.put(f"/scada/iec104-links/{huge}", json=link_body()).status_code == 404
    path = f"/sites/{site['id']}/scada/iec104-links"
    assert api.post(path, json=link_body(), role="operator").status_code == 403
    assert api.get(path, role="viewer").status_code == 403
    assert api.get(path, role=None).status_code == 401
    assert api.post(path, data="{", content_type="application/json").status_code == 400


def test_the_site_page_lists_the_links(app, api, site):
    import re

    from app.extensions import db
    from services.auth import create_user

    api.post(f"/sites/{site['id']}/scada/iec104-links", json=link_body(enabled=False))
    with app.app_context(), db.unit_of_work() as session:
        create_user(session, username="ana", password="correct horse battery", role="viewer")
    client = app.test_client()
    client.environ_base["HTTP_USER_AGENT"] = "Mozilla/5.0 (X11; Linux x86_64) Chrome/131.0"
    page = client.get("/admin/login").get_data(as_text=True)
    csrf = re.search(r'<meta name="csrf-token" content="([^"]+)"', page).group(1)
    form = {"csrf_token": csrf, "username": "ana", "password": "correct horse battery"}
    assert client.post("/admin/login", data=form).status_code == 302
    html = client.get(f"/admin/sites/{site['id']}").get_data(as_text=True)
    table = html[html.index('id="iec104-links"') :]
    assert "127.0.0.1:2404" in table and "<td>no</td>" in table
    assert "47 / 100 → Q1" in table and "47 / 101 → Q2" in table
