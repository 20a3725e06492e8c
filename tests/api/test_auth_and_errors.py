"""Bearer tokens with roles, and one error shape (RFC 9457) for everything."""

from __future__ import annotations

PROBLEM = "application/problem+json"


def test_no_or_wrong_token_is_401_problem(api):
    r = api.get("/sites", role=None)
    assert r.status_code == 401 and r.mimetype == PROBLEM
    assert r.headers["WWW-Authenticate"].startswith("Bearer")
    assert r.get_json()["status"] == 401 and "token" in r.get_json()["detail"]
    r = api.get("/sites", role=None, headers={"Authorization": "Bearer avr_not-a-token"})
    assert r.status_code == 401
    r = api.get("/sites", role=None, headers={"Authorization": "Basic Zm9vOmJhcg=="})
    assert r.status_code == 401


def test_roles_are_cumulative(api):
    body = {"name": "S", "kind": "substation"}
    assert api.post("/sites", json=body, role="viewer").status_code == 403
    assert api.post("/sites", json=body, role="uploader").status_code == 403
    assert api.post("/sites", json=body, role="scada").status_code == 403
    r = api.post("/sites", json=body, role="operator")
    assert r.status_code == 201
    assert api.get("/sites", role="viewer").status_code == 200
    assert api.get("/sites", role="operator").status_code == 200
    assert api.get("/sites", role="admin").status_code == 200
    r = api.get("/sites", role="uploader")
    assert r.status_code == 403 and r.mimetype == PROBLEM


def test_tokens_are_managed_by_admins_and_stored_hashed(api, app):
    assert api.get("/tokens", role="operator").status_code == 403
    r = api.post("/tokens", json={"name": "vr-headset-1", "role": "viewer"})
    assert r.status_code == 201
    created = r.get_json()
    clear = created["token"]
    assert created["prefix"] == clear[:10]
    ok = api.get("/sites", role=None, headers={"Authorization": f"Bearer {clear}"})
    assert ok.status_code == 200
    listed = api.get("/tokens").get_json()["items"]
    assert all("token" not in t for t in listed)
    from sqlalchemy import select

    from app.extensions import db
    from models import ApiToken

    with app.app_context():
        hashes = db.session.scalars(select(ApiToken.token_hash)).all()
    assert clear not in hashes and all(len(h) == 64 for h in hashes)
    assert api.delete(f"/tokens/{created['id']}").status_code == 200
    r = api.get("/sites", role=None, headers={"Authorization": f"Bearer {clear}"})
    assert r.status_code == 401
    r = api.post("/tokens", json={"name": "x", "role": "god"})
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "role"


def test_404_405_415_400_413_are_problems(api, app):
    r = api.get("/nowhere")
    assert r.status_code == 404 and r.mimetype == PROBLEM
    r = api.request("DELETE", "/sites")
    assert r.status_code == 405 and r.mimetype == PROBLEM and "GET" in r.headers["Allow"]
    r = api.post("/sites", data="name=x", content_type="application/x-www-form-urlencoded")
    assert r.status_code == 415 and r.mimetype == PROBLEM
    r = api.post("/sites", data="{not json", content_type="application/json")
    assert r.status_code == 400 and r.mimetype == PROBLEM and "JSON" in r.get_json()["detail"]
    app.config["JSON_MAX_BYTES"] = 1000  # JSON routes; multipart ones: MAX_CONTENT_LENGTH
    r = api.post("/sites", data='{"name": "' + "x" * 5000 + '"}', content_type="application/json")
    assert r.status_code == 413 and r.mimetype == PROBLEM
    r = api.post("/sites", json=[1, 2, 3])
    assert r.status_code == 422 and r.mimetype == PROBLEM


def test_empty_body_names_the_missing_fields(api):
    r = api.post("/sites")
    assert r.status_code == 422
    assert {e["field"] for e in r.get_json()["errors"]} == {"name", "kind"}


def test_health_needs_no_token(api):
    for path in ("/health", "/api/v1/health"):
        r = api.get(path, role=None)
        assert r.status_code == 200 and r.get_json()["status"] == "ok"
        assert r.get_json()["database"] == "ok"
    assert api.get("/api/v1/openapi.json", role=None).status_code == 200


def test_a_failed_request_writes_nothing(api):
    """One transaction per request: the asset is flushed before the conflict, then rolled back."""
    site = api.post("/sites", json={"name": "S", "kind": "substation"}).get_json()
    api.post(f"/sites/{site['id']}/assets", json={"name": "Q1", "kind": "d", "scada_tag": "T"})
    r = api.post(f"/sites/{site['id']}/assets", json={"name": "Q2", "kind": "d", "scada_tag": "T"})
    assert r.status_code == 409
    names = [a["name"] for a in api.get(f"/sites/{site['id']}/assets").get_json()["items"]]
    assert names == ["Q1"]


def test_bearer_answers_do_not_vary_on_cookie(api):
    """Sign-in support must not mark machine answers `Vary: Cookie` (shared caches)."""
    r = api.get("/sites", role="viewer")
    assert r.status_code == 200
    assert "Cookie" not in r.headers.get("Vary", "")
