"""Browser tests (issue 5 §6): the real app served on loopback by a threaded WSGI server
over a migrated SQLite database, driven by Playwright through Debian's Chromium
(`/usr/bin/chromium`, installed by `make test`; Playwright never downloads a browser)."""

from __future__ import annotations

import os
import shutil
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from werkzeug.serving import make_server

from app import create_app
from app.extensions import db
from tests.support.templates import copy_sqlite

CHROMIUM = os.environ.get("AVREG_CHROMIUM", "/usr/bin/chromium")
# Flags as this machine needs them: no sandbox as root, no background traffic on a closed
# network, and WebGL through SwiftShader (no GPU here).
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--autoplay-policy=no-user-gesture-required",
]
PASSWORD = "correct horse battery"
USERS = {"admin": "admin", "operator": "operator", "viewer": "viewer"}


def _chromium_or_skip() -> str:
    path = shutil.which(CHROMIUM) or (CHROMIUM if Path(CHROMIUM).is_file() else None)
    if path is None:
        reason = f"no Chromium at {CHROMIUM} (`make test` installs Debian's chromium)"
        if os.environ.get("CI") == "true":
            pytest.fail(reason)
        pytest.skip(reason)
    return path


@dataclass
class LiveServer:
    app: Any
    url: str

    @contextmanager
    def work(self) -> Iterator[Any]:
        """A unit of work on the live server's database (to arrange data); commits."""
        with self.app.app_context(), db.unit_of_work() as session:
            yield session


def _migrated_app(tmp: Path, **extra: Any) -> Any:
    from alembic import command

    from app.cli import alembic_config

    command.upgrade(alembic_config(f"sqlite:///{tmp / 'ui.sqlite3'}"), "head")
    return _ui_app(tmp, **extra)


def _ui_app(tmp: Path, **extra: Any) -> Any:
    """The browser tests' app over `tmp`/ui.sqlite3 (already migrated)."""
    url = f"sqlite:///{tmp / 'ui.sqlite3'}"
    return create_app(
        {
            "ENV": "testing",
            "SECRET_KEY": "ui-test-secret",
            "DATABASE_URL": url,
            "INSTANCE_PATH": str(tmp / "instance"),
            "JSON_LOGS": False,
            "LOG_LEVEL": "WARNING",
            "JOBS_URL": "immediate",
            "AUTH_CACHE_TTL_S": 0,
            "EVENTS_KEEPALIVE_S": 2.0,
            "LOGIN_RATE_LIMIT": "1000 per minute",
            **extra,
        }
    )


def _static_read_whole(app: Any) -> Any:
    """werkzeug's development server skips closing a response when the browser resets the
    connection while the server drains it (its `finally` reads the socket before it closes
    the body), so a static file the browser stopped waiting for stays open and its
    ResourceWarning fails a test at random. Static files are small: read them whole here, so
    nothing is left open whatever the browser does — every file answer (`send_file`'s
    FileWrapper: /static/… and /favicon.ico, which a browser often drops). (gunicorn, the
    product's server, closes every body.)"""
    from werkzeug.wsgi import FileWrapper

    def wrapped(environ: dict[str, Any], start_response: Any) -> Any:
        body = app(environ, start_response)
        if not (
            isinstance(body, FileWrapper) or environ.get("PATH_INFO", "").startswith("/static/")
        ):
            return body
        try:
            return [b"".join(body)]
        finally:
            if hasattr(body, "close"):
                body.close()

    return wrapped


def serve(app: Any) -> tuple[Any, threading.Thread, str]:
    server = make_server("127.0.0.1", 0, _static_read_whole(app), threaded=True)
    thread = threading.Thread(target=server.serve_forever, name="ui-live-server", daemon=True)
    thread.start()
    return server, thread, f"http://127.0.0.1:{server.server_port}"


def create_users(app: Any) -> None:
    from services.auth import create_user

    with app.app_context(), db.unit_of_work() as session:
        for username, role in USERS.items():
            create_user(session, username=username, password=PASSWORD, role=role)


@pytest.fixture(scope="session")
def fresh_install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A migrated database with the three users, made once per session (per xdist worker):
    each `live_server` starts from a copy of it instead of migrating and hashing again."""
    tmp = tmp_path_factory.mktemp("ui-fresh-install")
    app = _migrated_app(tmp)
    try:
        create_users(app)
    finally:
        db.dispose(app)
    return tmp / "ui.sqlite3"


@pytest.fixture
def live_server(tmp_path: Path, fresh_install: Path) -> Iterator[LiveServer]:
    """A fresh install: migrated database, three users (admin, operator, viewer), no data."""
    copy_sqlite(fresh_install, tmp_path / "ui.sqlite3")
    app = _ui_app(tmp_path)
    server, thread, url = serve(app)
    try:
        yield LiveServer(app=app, url=url)
    finally:
        server.shutdown()
        thread.join(timeout=5)
        db.dispose(app)


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    path = _chromium_or_skip()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
        try:
            yield chromium
        finally:
            chromium.close()


@pytest.fixture
def new_page(browser: Any) -> Iterator[Callable[..., Any]]:
    """new_page(viewport=...) → a page in a context of its own (own cookies)."""
    contexts: list[Any] = []

    def make(**kwargs: Any) -> Any:
        kwargs.setdefault("viewport", {"width": 1400, "height": 900})
        context = browser.new_context(**kwargs)
        context.set_default_timeout(15_000)
        contexts.append(context)
        page = context.new_page()
        page.console_errors = []  # type: ignore[attr-defined]
        page.on("pageerror", lambda exc: page.console_errors.append(str(exc)))  # type: ignore[attr-defined]
        return page

    yield make
    for context in contexts:
        context.close()


def sign_in(page: Any, base_url: str, username: str, password: str = PASSWORD) -> None:
    page.goto(base_url + "/admin/login")
    page.fill("input[name=username]", username)
    page.fill("input[name=password]", password)
    page.click("button[type=submit]")
    page.wait_for_url(base_url + "/admin/")


@pytest.fixture
def signed_in(live_server: LiveServer, new_page: Callable[..., Any]) -> Callable[[str], Any]:
    """signed_in("operator") → a page signed in as that user on the live server."""

    def make(username: str = "operator") -> Any:
        page = new_page()
        sign_in(page, live_server.url, username)
        return page

    return make


@pytest.fixture
def patient_expect() -> Iterator[None]:
    """A loaded CI machine can take more than expect's 5 s to answer a poll; 15 s for the
    modules that ask for it (as the pages' own action timeout), and back to the default after."""
    from playwright.sync_api import expect

    expect.set_options(timeout=15_000)
    yield
    expect.set_options(timeout=5_000)


@pytest.fixture
def page_as(server: Any, new_page: Callable[..., Any]) -> Iterator[Callable[..., Any]]:
    """Signed-in pages on the module's own `server`; after the test, none of them asked
    another host for anything."""
    elsewhere: list[str] = []

    def make(username: str = "operator") -> Any:
        page = new_page()
        page.on(
            "request", lambda r: None if r.url.startswith(server.url) else elsewhere.append(r.url)
        )
        sign_in(page, server.url, username)
        return page

    yield make
    assert elsewhere == []
