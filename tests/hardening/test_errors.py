"""Issue 12, items 9, 10 and 12: an error is a 4xx naming the field (or a 503 when the
database is away), never a 500, and the habits that keep it so."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import pytest
import sqlalchemy as sa

import services.errors
from app.extensions import db
from models import Site
from models.base import UnstorableValue

ROOT = Path(__file__).resolve().parents[2]
PROBLEM = "application/problem+json"
DOMAIN_ERRORS = {
    name
    for name, cls in inspect.getmembers(services.errors, inspect.isclass)
    if issubclass(cls, services.errors.DomainError)
}


def test_domain_errors_are_never_given_the_field_positionally():
    """`InvalidInput("msg", "field")` is a TypeError (a 500) because `field` is keyword-only;
    this walks every call in the product so the mistake cannot come back."""
    offenders = []
    for path in sorted([*ROOT.glob("app/**/*.py"), *ROOT.glob("services/**/*.py")]):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.Call):
                continue
            func = node.func
            name = func.id if isinstance(func, ast.Name) else getattr(func, "attr", None)
            if name in DOMAIN_ERRORS and len(node.args) > 1:
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} {name}")
    assert {"InvalidInput", "NotFound", "Conflict"} <= DOMAIN_ERRORS
    assert offenders == []


def test_the_field_of_a_domain_error_is_keyword_only():
    with pytest.raises(TypeError):
        services.errors.InvalidInput("detail", "field")  # type: ignore[misc]
    assert services.errors.InvalidInput("detail", field="f").field == "f"


@pytest.mark.parametrize(
    "values, field",
    [
        ({"name": "x" * 121}, "name"),
        ({"name": "a\x00b"}, "name"),
        ({"name": "S", "description": "nul\x00"}, "description"),
        ({"name": "S", "axis_mapping": {"offset": [0.0, float("nan"), 0.0]}}, "axis_mapping"),
        ({"name": "S", "axis_mapping": {"label": "x\x00"}}, "axis_mapping"),
    ],
)
def test_the_models_refuse_what_one_backend_would_store_and_the_other_refuse(app, values, field):
    with app.app_context():
        session = db.session
        session.add(Site(kind="substation", **values))
        with pytest.raises(UnstorableValue) as caught:
            session.flush()
        assert caught.value.field == field
        session.rollback()
        assert session.scalar(sa.select(sa.func.count()).select_from(Site)) == 0


def test_an_update_is_checked_like_an_insert(app):
    with app.app_context():
        session = db.session
        site = Site(name="S", kind="substation")
        session.add(site)
        session.commit()
        site.name = "y" * 500
        with pytest.raises(UnstorableValue):
            session.flush()
        session.rollback()


@pytest.fixture
def app_without_database(tmp_path, backend):
    """An app whose database is away: a PostgreSQL port nobody listens on, or an SQLite
    file in a folder that does not exist."""
    from tests.conftest import _make_app

    url = (
        "postgresql+psycopg://postgres@127.0.0.1:9/avreg?connect_timeout=1"
        if backend == "postgresql"
        else f"sqlite:///{tmp_path / 'missing' / 'db.sqlite3'}"
    )
    application = _make_app(tmp_path, url)
    yield application
    db.dispose(application)


@pytest.mark.parametrize(
    "path", ["/api/v1/cameras/1/photos/latest", "/api/v1/sites", "/api/v1/alarms"]
)
def test_a_database_outage_is_a_503_problem_not_a_500(app_without_database, path):
    client = app_without_database.test_client()
    r = client.get(path, headers={"Authorization": "Bearer avr_some-token-of-any-kind"})
    assert r.status_code == 503 and r.mimetype == PROBLEM
    assert r.headers["Retry-After"]
    assert "database" in r.get_json()["detail"]


def test_the_fast_path_answers_a_503_problem_during_an_outage(app_without_database):
    # GET of the latest photo with a bearer token and no query is the fast path's own case.
    assert app_without_database.config["LATEST_PHOTO_FAST_PATH"]
    client = app_without_database.test_client()
    r = client.get("/api/v1/cameras/7/photos/latest", headers={"Authorization": "Bearer avr_x"})
    assert r.status_code == 503 and r.mimetype == PROBLEM


@pytest.mark.parametrize(
    "path, method",
    [
        ("/api/v1/sites/{site_id}/control-points/report", "post"),
        ("/api/v1/sites/{site_id}/annotations/export.csv", "get"),
        ("/api/v1/trajectories/{trajectory_id}.csv", "get"),
    ],
)
def test_every_csv_answer_is_documented(client, path, method):
    """make fuzz found the control-point report answering text/csv where the spec said
    JSON only (issue 12, item 16)."""
    spec = client.get("/api/v1/openapi.json").get_json()
    assert "text/csv" in spec["paths"][path][method]["responses"]["200"]["content"]
