"""Issue 12 §4, §11, §15: sign-in sessions end server-side, sign-in survives Redis being down,
and the admin pages send security headers. Each test on SQLite and PostgreSQL."""

from __future__ import annotations

import logging
import re
from typing import Any

import pytest
import sqlalchemy as sa
from flask.testing import FlaskClient

from app.extensions import db
from models import RateLimitCounter, UserSession
from services.auth import create_user
from tests.support.inspection_pages import inspection_ids

PASSWORD = "correct horse battery"
BROWSER = "Mozilla/5.0 (X11; Linux x86_64) Chrome/131.0 Safari/537.36"
COOKIE = "avreg_session"


def _users(app: Any, **roles: str) -> None:
    with app.app_context(), db.unit_of_work() as session:
        for username, role in roles.items():
            create_user(session, username=username, password=PASSWORD, role=role)


def _browser(app: Any, user_agent: str = BROWSER) -> FlaskClient:
    client = app.test_client()
    client.environ_base["HTTP_USER_AGENT"] = user_agent
    return client


def _page_csrf(client: FlaskClient, path: str = "/admin/login") -> str:
    page = client.get(path).get_data(as_text=True)
    match = re.search(r'<meta name="csrf-token" content="([^"]+)"', page)
    assert match, page[:500]
    return match.group(1)


def _sign_in(client: FlaskClient, username: str, password: str = PASSWORD) -> Any:
    form = {"csrf_token": _page_csrf(client), "username": username, "password": password}
    return client.post("/admin/login", data=form)


def _signed_in(app: Any, username: str, user_agent: str = BROWSER) -> tuple[FlaskClient, str]:
    """A browser signed in as `username`, and the CSRF token its pages carry."""
    client = _browser(app, user_agent)
    assert _sign_in(client, username).status_code == 302
    return client, _page_csrf(client, "/admin/")


def _replay(app: Any, cookie: str, user_agent: str = BROWSER) -> FlaskClient:
    """Another client holding a saved copy of the session cookie (as an attacker would)."""
    client = _browser(app, user_agent)
    client.set_cookie(COOKIE, cookie)
    return client


def _new_admin_token(client: FlaskClient, csrf: str) -> int:
    """What the issue's reproducer did: mint an admin token with the session cookie."""
    r = client.post(
        "/api/v1/tokens", json={"name": "minted", "role": "admin"}, headers={"X-CSRFToken": csrf}
    )
    return r.status_code


def _session_open(client: FlaskClient) -> bool:
    """Does the API take this client's session? (Any role may list sites.)"""
    r = client.get("/api/v1/sites")
    assert r.status_code in (200, 401), r.status_code
    return r.status_code == 200


def test_a_saved_cookie_is_dead_after_sign_out(app):
    _users(app, root="admin")
    client, csrf = _signed_in(app, "root")
    saved = client.get_cookie(COOKIE).value
    # Before sign-out the saved copy works, CSRF token and all: the test can tell.
    copy = _replay(app, saved)
    assert _session_open(copy)
    assert _new_admin_token(copy, csrf) == 201

    assert client.post("/admin/logout", data={"csrf_token": csrf}).status_code == 302
    copy = _replay(app, saved)
    assert copy.get("/api/v1/tokens").status_code == 401
    assert _new_admin_token(copy, csrf) == 401
    page = copy.get("/admin/")
    assert page.status_code == 302 and "/admin/login" in page.headers["Location"]
    with app.app_context():
        row = db.session.scalars(sa.select(UserSession)).one()
        assert row.revoked_at is not None and row.end_reason == "signed out"


def test_signing_in_over_a_live_session_ends_that_session(app):
    _users(app, ana="operator", bo="operator")
    client, _ = _signed_in(app, "ana")
    saved = client.get_cookie(COOKIE).value
    assert _sign_in(client, "bo").status_code == 302
    assert _session_open(client)  # as bo now
    assert not _session_open(_replay(app, saved))


def test_a_new_password_ends_the_users_sessions(app, runner):
    _users(app, ana="operator", bo="operator")
    ana, _ = _signed_in(app, "ana")
    bo, _ = _signed_in(app, "bo")
    new = "a new long password"
    done = runner.invoke(args=["users", "set-password", "--username", "ana", "--password", new])
    assert done.exit_code == 0, done.output
    assert not _session_open(ana)
    assert _session_open(bo)  # nobody else's
    assert _sign_in(_browser(app), "ana").status_code == 401  # the old password is gone
    assert _sign_in(_browser(app), "ana", new).status_code == 302


def test_a_new_role_ends_the_users_sessions(app, runner):
    _users(app, ana="admin")
    ana, csrf = _signed_in(app, "ana")
    assert _new_admin_token(ana, csrf) == 201
    args = ["users", "create", "--username", "ana", "--password", PASSWORD, "--role", "viewer"]
    done = runner.invoke(args=[*args, "--update-existing"])
    assert done.exit_code == 0, done.output
    # The demoted person's open page cannot go on with the admin role it was opened with.
    assert _new_admin_token(ana, csrf) == 401
    viewer, csrf = _signed_in(app, "ana")
    assert _new_admin_token(viewer, csrf) == 403


def test_an_admin_ends_a_users_sessions_from_the_api_and_the_cli(app, api, runner):
    _users(app, ana="operator")
    first, _ = _signed_in(app, "ana")
    second, _ = _signed_in(app, "ana", user_agent="Firefox/133.0")
    listed = api.get("/users/ana/sessions").get_json()["items"]
    assert [s["user_agent"] for s in listed] == ["Firefox/133.0", BROWSER]
    assert all(s["active"] and s["end_reason"] is None for s in listed)
    assert api.get("/users/ana/sessions", role="operator").status_code == 403
    assert api.post("/users/ana/end-sessions", role="operator").status_code == 403
    assert _session_open(first) and _session_open(second)

    r = api.post("/users/ana/end-sessions")
    assert r.status_code == 200 and r.get_json() == {"username": "ana", "ended": 2}
    assert not _session_open(first) and not _session_open(second)
    assert api.get("/users/ana/sessions").get_json()["items"] == []
    ended = api.get("/users/ana/sessions?include_ended=true").get_json()["items"]
    assert [s["end_reason"] for s in ended] == ["ended by an admin"] * 2
    assert not any(s["active"] for s in ended)

    third, _ = _signed_in(app, "ana")
    done = runner.invoke(args=["users", "end-sessions", "--username", "ana"])
    assert done.exit_code == 0 and "1 session(s) ended" in done.output, done.output
    assert not _session_open(third)

    missing = api.post("/users/nobody/end-sessions")
    assert missing.status_code == 404
    assert missing.get_json()["errors"][0]["field"] == "username"
    done = runner.invoke(args=["users", "end-sessions", "--username", "nobody"])
    assert done.exit_code != 0 and "no user 'nobody'" in done.output


def test_a_changed_user_agent_ends_a_permanent_session_for_good(app, caplog):
    _users(app, ana="operator")
    client, _ = _signed_in(app, "ana")
    cookie = client.get_cookie(COOKIE)
    assert cookie.expires is not None  # a permanent session, the case "strong" missed
    saved = cookie.value
    assert _session_open(_replay(app, saved))
    assert not _session_open(_replay(app, saved, user_agent="curl/8.5.0"))
    # Revoked, not merely refused: the right User-Agent does not bring it back.
    assert not _session_open(_replay(app, saved))
    assert not _session_open(client)
    with app.app_context():
        row = db.session.scalars(sa.select(UserSession)).one()
        assert row.end_reason == "user agent changed"
    assert any(
        r.getMessage() == "session ended: user agent changed" and r.user == "ana"
        for r in caplog.records
    )


@pytest.fixture
def redis_down(monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest) -> Any:
    """The app with REDIS_URL pointing at a closed loopback port (from the environment, the
    way a deployment sets it), a sign-in limit of 3 per minute."""
    monkeypatch.setenv("REDIS_URL", "redis://127.0.0.1:1/0")
    monkeypatch.setenv("AVREG_LOGIN_RATE_LIMIT", "3 per minute")
    return request.getfixturevalue("app")


def test_sign_in_works_with_redis_down_counting_in_the_database(redis_down, caplog):
    app = redis_down
    _users(app, ana="operator")
    client = app.test_client()
    # Redis has not been asked yet: nothing is known to be degraded.
    assert client.get("/health").get_json().get("rate_limit", "ok") == "ok"
    with caplog.at_level(logging.WARNING, logger="services.ratelimit"):
        assert _sign_in(client, "ana", "wrong password").status_code == 401
    assert any("Redis does not answer" in r.getMessage() for r in caplog.records)
    assert _sign_in(client, "ana").status_code == 302  # signed in, no 500
    assert _session_open(client)
    health = client.get("/health")
    degraded = "degraded: redis unreachable, counting in the database"
    assert health.status_code == 200
    assert health.get_json()["status"] == "ok" and health.get_json()["rate_limit"] == degraded
    # The limit still holds, counted in the database: the third attempt in the minute is the
    # last one allowed.
    other = app.test_client()
    assert [_sign_in(other, "ana", "wrong password").status_code for _ in range(2)] == [401, 429]
    with app.app_context():
        counts = db.session.scalars(sa.select(RateLimitCounter.count)).all()
        assert counts and max(counts) >= 3
    assert app.config["RATELIMIT_STORAGE_URI"] == "avreg+redis://127.0.0.1:1/0"


HEADERS = ("Content-Security-Policy", "X-Content-Type-Options", "X-Frame-Options")


def _admin_pages(app: Any, api: Any) -> list[str]:
    """Every GET page of the admin UI, its ids filled in with real rows."""
    site = api.post("/sites", json={"name": "Yard", "kind": "substation"}).get_json()
    asset = api.post(f"/sites/{site['id']}/assets", json={"name": "Q1", "kind": "disconnector"})
    asset = asset.get_json()
    camera = api.post(
        f"/assets/{asset['id']}/cameras",
        json={"name": "C1", "mode": "color", "width": 640, "height": 480},
    ).get_json()
    mark = {"frame": "wcs", "position": {"x": 1, "y": 2, "z": 3}, "label": "oil"}
    annotation = api.post(f"/sites/{site['id']}/annotations", json=mark, role="operator")
    assert annotation.status_code == 201, annotation.get_json()
    ids = {
        "site_id": site["id"],
        "asset_id": asset["id"],
        "camera_id": camera["id"],
        "annotation_id": annotation.get_json()["id"],
    }
    with app.app_context():
        ids |= inspection_ids(db.session, app.extensions["storage"], site["id"])
        db.session.commit()
    pages = []
    for rule in app.url_map.iter_rules():
        if rule.endpoint.startswith("admin.") and "GET" in (rule.methods or ()):
            pages.append(rule.build({a: ids[a] for a in rule.arguments})[1])
    return sorted(pages)


def test_every_admin_page_sends_the_security_headers(app, api):
    _users(app, root="admin")
    pages = _admin_pages(app, api)
    assert {"/admin/", "/admin/login", "/admin/sites", "/admin/cameras"} <= set(pages)
    client, _ = _signed_in(app, "root")
    html = 0
    for path in pages:
        r = client.get(path)
        assert r.status_code == 200, path
        assert r.headers["X-Content-Type-Options"] == "nosniff", path
        assert r.headers["X-Frame-Options"] == "DENY", path
        assert r.headers["Referrer-Policy"] == "same-origin", path
        if r.mimetype == "text/html":
            html += 1
            csp = r.headers["Content-Security-Policy"]
            assert "frame-ancestors 'none'" in csp and "script-src 'self'" in csp, path
            assert "unsafe-inline" not in csp and "unsafe-eval" not in csp, path
            body = r.get_data(as_text=True)
            # What the policy would refuse: inline handlers, style attributes, inline scripts
            # other than data blocks and the nonce'd import map.
            assert not re.search(r"\son[a-z]+=", body), path
            assert " style=" not in body, path
            for tag in re.findall(r"<script\b[^>]*>", body):
                assert "src=" in tag or 'type="application/json"' in tag or "nonce=" in tag, tag
    assert html >= 12
    # The sign-in page and an error page, signed out, too.
    anonymous = _browser(app)
    for path, status in (("/admin/login", 200), ("/admin/no-such-page", 404)):
        r = anonymous.get(path)
        assert r.status_code == status
        assert "frame-ancestors 'none'" in r.headers["Content-Security-Policy"]
        assert r.headers["X-Frame-Options"] == "DENY"
