"""Test fixtures: the app from the factory with a test config, a client, CLI runner and
tokens per role. API tests run on SQLite and, when it answers, on the real PostgreSQL."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from flask.testing import FlaskClient

from app import create_app
from app.extensions import db
from models import Base

PG_ADMIN_URL = os.environ.get(
    "AVREG_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
)
ROLES = ("viewer", "operator", "admin", "uploader", "scada")


# The parallel part's longest modules (seconds of setup+call+teardown, summed per module,
# measured with --durations on the 2-core machine; bench/RESULTS.md "Test suite"), run first
# so that no long test starts last and leaves one worker running alone at the end (the xdist
# tail). A module moves as a whole: its module-scoped fixtures are still made once.
LONG_MODULES_FIRST = (
    "tests/services/test_demo_feed.py",
    "tests/test_cli.py",
    "tests/ui/test_inspection_pages.py",
    "tests/hardening/test_strict_json.py",
    "tests/ui/test_annotations.py",
    "tests/ui/test_scene.py",
    "tests/api/test_openapi.py",
    "tests/ui/test_security_headers.py",
    "tests/ui/test_camera_page.py",
    "tests/test_demo_cli.py",
    "tests/ui/test_tour_viewer.py",
    "tests/hardening/test_sessions.py",
    "tests/ui/test_alarms.py",
    "tests/services/localization/test_edges.py",
    "tests/ui/test_sign_in.py",
    "tests/ui/test_overview.py",
    "tests/ui/test_reports.py",
    "tests/services/photos/test_storage.py",
    "tests/api/test_tours.py",
    "tests/services/inference/test_geometry_and_generator.py",
    "tests/ui/test_api_docs.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The modules of LONG_MODULES_FIRST first, in that order; the rest as collected (a
    stable sort: the order within a module never changes). Every xdist worker collects the
    same order, as xdist requires."""
    rank = {name: i for i, name in enumerate(LONG_MODULES_FIRST)}
    root = config.rootpath

    def key(item: pytest.Item) -> int:
        try:
            module = item.path.relative_to(root).as_posix()
        except ValueError:
            return len(rank)
        return rank.get(module, len(rank))

    items.sort(key=key)


def _pg_available() -> str | None:
    try:
        engine = sa.create_engine(PG_ADMIN_URL, connect_args={"connect_timeout": 2})
        with engine.connect() as conn:
            conn.execute(sa.text("SELECT 1"))
        engine.dispose()
        return None
    except Exception as exc:  # noqa: BLE001  (any failure means: no server to test against)
        return f"PostgreSQL at {PG_ADMIN_URL} does not answer ({type(exc).__name__})"


@contextmanager
def _temporary_pg_database() -> Iterator[str]:
    reason = _pg_available()
    if reason:
        if os.environ.get("CI") == "true" and os.environ.get("AVREG_REQUIRE_PG", "1") == "1":
            pytest.fail(reason + " (CI has one; set AVREG_REQUIRE_PG=0 to skip)")
        pytest.skip(reason)
    name = f"avreg_test_{uuid.uuid4().hex[:10]}"
    admin = sa.create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    url = PG_ADMIN_URL.rsplit("/", 1)[0] + "/" + name
    try:
        yield url
    finally:
        with admin.connect() as conn:
            conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture(scope="session")
def pg_database() -> Iterator[str]:
    """A fresh PostgreSQL database for this test session, dropped at the end."""
    with _temporary_pg_database() as url:
        yield url


@pytest.fixture
def fresh_pg_database() -> Iterator[str]:
    """An empty PostgreSQL database of its own, for tests that migrate up and down."""
    with _temporary_pg_database() as url:
        yield url


@pytest.fixture(scope="session")
def pg_migrated(pg_database: str) -> str:
    """The PostgreSQL database migrated once per session with the real migrations."""
    from alembic import command

    from app.cli import alembic_config

    command.upgrade(alembic_config(pg_database), "head")
    return pg_database


def _make_app(tmp_path: Path, url: str, **extra: Any) -> Any:
    return create_app(
        {
            "ENV": "testing",
            "SECRET_KEY": "test-secret-key-not-for-production",
            "TESTING": True,
            "DATABASE_URL": url,
            "INSTANCE_PATH": str(tmp_path / "instance"),
            "JSON_LOGS": False,
            "LOG_LEVEL": "WARNING",
            # Bound streams and long-polls so generated requests (schemathesis) finish fast.
            "EVENTS_STREAM_MAX_S": 0.5,
            "EVENTS_WAIT_MAX_S": 0.2,
            "AUTH_CACHE_TTL_S": 0,
            "JOBS_URL": "immediate",  # revocation tests need every request checked
            # immediate jobs run in the request: generated selftests must not sleep long
            "JOB_SELFTEST_MAX_SLEEP_S": 0.5,
            **extra,
        }
    )


@pytest.fixture(params=["sqlite", "postgresql"])
def backend(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
def app(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Any]:
    kind = request.getfixturevalue("backend") if "backend" in request.fixturenames else "sqlite"
    if kind == "postgresql":
        url = request.getfixturevalue("pg_migrated")
    else:
        url = f"sqlite:///{tmp_path / 'test.sqlite3'}"
    application = _make_app(tmp_path, url)
    engine = db.engine(application)
    if kind == "sqlite":
        Base.metadata.create_all(engine)  # tests only; the product migrates
    try:
        yield application
    finally:
        if kind == "postgresql":
            names = ", ".join(f'"{t.name}"' for t in Base.metadata.sorted_tables)
            with engine.begin() as conn:
                conn.execute(sa.text(f"TRUNCATE {names} RESTART IDENTITY CASCADE"))
        db.dispose(application)


@pytest.fixture(scope="session")
def demo_templates(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """demo_templates(tunnel=False, timezone=..., now=...) → a folder with the demo loaded
    by those arguments, built once per session (tests/support/templates.py)."""
    from tests.support.templates import build_template

    built: dict[tuple[tuple[str, Any], ...], Path] = {}

    def template(**load_kwargs: Any) -> Path:
        key = tuple(sorted(load_kwargs.items()))
        if key not in built:
            root = tmp_path_factory.mktemp("demo-template")
            built[key] = build_template(root, _make_app, **load_kwargs)
        return built[key]

    return template


@pytest.fixture
def demo_app(tmp_path: Path, demo_templates: Any) -> Iterator[Any]:
    """demo_app(**load_kwargs) → an app (the `app` fixture's config, SQLite) over a copy of
    the demo loaded with those arguments; disposed after the test."""
    from tests.support.templates import copy_template, sqlite_url

    made: list[Any] = []

    def make(**load_kwargs: Any) -> Any:
        dest = copy_template(demo_templates(**load_kwargs), tmp_path / f"demo-{len(made)}")
        made.append(_make_app(dest, sqlite_url(dest)))
        return made[-1]

    yield make
    for application in made:
        db.dispose(application)


@pytest.fixture
def client(app: Any) -> FlaskClient:
    return app.test_client()


@pytest.fixture
def runner(app: Any) -> Any:
    return app.test_cli_runner()


@pytest.fixture
def tokens(app: Any) -> dict[str, str]:
    from services.auth import create_token

    out = {}
    with app.app_context(), db.unit_of_work() as session:
        for role in ROLES:
            _, clear = create_token(session, name=f"test-{role}", role=role)
            out[role] = clear
    return out


class Api:
    """A thin JSON client: `api.post("/sites", json=..., role="operator")`."""

    def __init__(self, client: FlaskClient, tokens: dict[str, str]) -> None:
        self.client = client
        self.tokens = tokens

    def request(self, method: str, path: str, *, role: str | None = "admin", **kw: Any) -> Any:
        headers = dict(kw.pop("headers", {}) or {})
        if role is not None:
            headers["Authorization"] = f"Bearer {self.tokens[role]}"
        url = path if path.startswith("/api/") or path == "/health" else "/api/v1" + path
        return self.client.open(url, method=method, headers=headers, **kw)

    def get(self, path: str, **kw: Any) -> Any:
        return self.request("GET", path, **kw)

    def post(self, path: str, **kw: Any) -> Any:
        return self.request("POST", path, **kw)

    def put(self, path: str, **kw: Any) -> Any:
        return self.request("PUT", path, **kw)

    def patch(self, path: str, **kw: Any) -> Any:
        return self.request("PATCH", path, **kw)

    def delete(self, path: str, **kw: Any) -> Any:
        return self.request("DELETE", path, **kw)


@pytest.fixture
def api(client: FlaskClient, tokens: dict[str, str]) -> Api:
    return Api(client, tokens)
