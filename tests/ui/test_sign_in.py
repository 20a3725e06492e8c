"""Sign-in, CSRF and roles in a real browser (issue 5 §1, §6)."""

from __future__ import annotations

import re
from typing import Any

from tests.ui.conftest import PASSWORD


def test_sign_in_lands_on_the_overview_and_sets_a_hardened_cookie(live_server, new_page):
    page = new_page()
    page.goto(live_server.url + "/admin/cameras")
    assert "/admin/login" in page.url  # the page asked for is kept in ?next=
    page.fill("input[name=username]", "operator")
    page.fill("input[name=password]", PASSWORD)
    page.click("button[type=submit]")
    page.wait_for_url(re.compile(r".*/admin/cameras$"))
    assert page.locator("header .who").inner_text().startswith("operator")
    cookie = next(c for c in page.context.cookies() if c["name"] == "avreg_session")
    assert cookie["httpOnly"] and cookie["secure"] and cookie["sameSite"] == "Lax"
    assert page.console_errors == []


def test_wrong_password_is_refused_without_saying_which_part_was_wrong(live_server, new_page):
    page = new_page()
    page.goto(live_server.url + "/admin/login")
    page.fill("input[name=username]", "operator")
    page.fill("input[name=password]", "not the password")
    response_status: list[int] = []
    page.on(
        "response",
        lambda r: response_status.append(r.status) if r.request.method == "POST" else None,
    )
    page.click("button[type=submit]")
    page.wait_for_selector("p.error[data-field=password]")
    assert (
        page.locator("p.error[data-field=password]").inner_text() == "Wrong username or password."
    )
    assert response_status == [401]
    page.goto(live_server.url + "/admin/")
    assert "/admin/login" in page.url


def test_a_form_without_its_csrf_token_is_refused(live_server, signed_in):
    page = signed_in("operator")
    page.goto(live_server.url + "/admin/sites")
    # A form posted from the page but stripped of its token, as a forged request would be.
    status = page.evaluate(
        """async () => {
            const body = new URLSearchParams({name: "Forged", kind: "substation"});
            const r = await fetch("/admin/sites", {method: "POST", body});
            return r.status;
        }"""
    )
    assert status == 400
    page.goto(live_server.url + "/admin/sites")
    assert page.locator("#sites-table").inner_text().count("Forged") == 0


def test_the_api_called_with_the_session_needs_the_csrf_header(live_server, signed_in):
    page = signed_in("operator")
    page.goto(live_server.url + "/admin/sites")
    result = page.evaluate(
        """async () => {
            const json = {"Content-Type": "application/json"};
            const body = JSON.stringify({name: "From the page", kind: "tunnel"});
            const bare = await fetch("/api/v1/sites", {method: "POST", headers: json, body});
            const token = document.querySelector('meta[name="csrf-token"]').content;
            const ok = await fetch("/api/v1/sites", {method: "POST", body,
                headers: Object.assign({"X-CSRFToken": token}, json)});
            const list = await (await fetch("/api/v1/sites")).json();
            return {bare: bare.status, bareType: bare.headers.get("content-type"),
                    ok: ok.status, names: list.items.map((s) => s.name)};
        }"""
    )
    assert result["bare"] == 403 and result["bareType"] == "application/problem+json"
    assert result["ok"] == 201
    assert result["names"] == ["From the page"]


def test_a_viewer_sees_no_forms_and_cannot_post(live_server, signed_in):
    page = signed_in("viewer")
    page.goto(live_server.url + "/admin/sites")
    assert page.locator("#site-form").count() == 0
    status = page.evaluate(
        """async () => {
            const token = document.querySelector('meta[name="csrf-token"]').content;
            const body = new URLSearchParams({name: "Nope", kind: "substation", csrf_token: token});
            const page = await fetch("/admin/sites", {method: "POST", body});
            const api = await fetch("/api/v1/sites", {method: "POST",
                headers: {"Content-Type": "application/json", "X-CSRFToken": token},
                body: JSON.stringify({name: "Nope", kind: "substation"})});
            return [page.status, api.status];
        }"""
    )
    assert status == [403, 403]


def test_sign_out_ends_the_session(live_server, signed_in):
    page = signed_in("admin")
    page.click("header button:has-text('Sign out')")
    page.wait_for_url(re.compile(r".*/admin/login$"))
    page.goto(live_server.url + "/admin/")
    assert "/admin/login" in page.url
    status = page.evaluate("async () => (await fetch('/api/v1/sites')).status")
    assert status == 401


def test_a_new_password_ends_older_sessions(live_server, signed_in):
    from services.auth import update_user

    page = signed_in("operator")
    with live_server.work() as session:
        update_user(session, "operator", password="another long password")
    page.goto(live_server.url + "/admin/")
    assert "/admin/login" in page.url


def test_sign_in_is_rate_limited(tmp_path, new_page, fresh_install):
    from tests.support.templates import copy_sqlite
    from tests.ui.conftest import _ui_app, serve

    copy_sqlite(fresh_install, tmp_path / "ui.sqlite3")  # migrated, with the three users
    app = _ui_app(tmp_path, LOGIN_RATE_LIMIT="3 per minute")
    server, thread, url = serve(app)
    try:
        page = new_page()
        statuses: list[Any] = []
        for _ in range(4):
            page.goto(url + "/admin/login")
            page.fill("input[name=username]", "operator")
            page.fill("input[name=password]", "wrong password")
            with page.expect_response(lambda r: r.request.method == "POST") as answer:
                page.click("button[type=submit]")
            statuses.append(answer.value.status)
        assert statuses == [401, 401, 401, 429]
        # Even the right password waits out the limit.
        page.goto(url + "/admin/login")
        page.fill("input[name=username]", "operator")
        page.fill("input[name=password]", PASSWORD)
        with page.expect_response(lambda r: r.request.method == "POST") as answer:
            page.click("button[type=submit]")
        assert answer.value.status == 429
        assert "Too many" in page.content()
    finally:
        server.shutdown()
        thread.join(timeout=5)


def test_next_may_not_leave_the_site(live_server, new_page):
    page = new_page()
    page.goto(live_server.url + "/admin/login?next=https://evil.example/")
    page.fill("input[name=username]", "operator")
    page.fill("input[name=password]", PASSWORD)
    page.click("button[type=submit]")
    page.wait_for_url(live_server.url + "/admin/")
