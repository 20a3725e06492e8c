"""The sign-in limit holds across processes, as across gunicorn's workers: without Redis the
counters live in the database (services/ratelimit.py), so two app processes on one SQLite
file count one limit together. The other process is a real one: in a single process every
app shares the one `limiter` of app/extensions.py, and with it one storage, so two apps
there would agree even on "memory://"."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from flask.testing import FlaskClient

from app import config as config_module
from app.extensions import db
from tests.conftest import _make_app

# serial: asserts wall-clock bounds (latency, kill/restart timing); make test runs it alone
pytestmark = pytest.mark.serial

ROOT = Path(__file__).resolve().parent.parent
PASSWORD = "correct horse battery"

# The other worker: the same app on the same database, two wrong sign-ins, their statuses.
OTHER_WORKER = """
import json, sys
from tests.test_sign_in_limit import wrong_sign_ins
from tests.conftest import _make_app
from pathlib import Path

app = _make_app(Path(sys.argv[1]), sys.argv[2], **json.loads(sys.argv[3]))
print(json.dumps(wrong_sign_ins(app.test_client(), int(sys.argv[4]))))
"""


def wrong_sign_ins(client: FlaskClient, n: int, password: str = "wrong password") -> list[int]:
    """Post the sign-in form `n` times (with the page's CSRF token); the answers' statuses."""
    statuses = []
    for _ in range(n):
        page = client.get("/admin/login").get_data(as_text=True)
        match = re.search(r'name="csrf_token" type="hidden" value="([^"]+)"', page)
        assert match, page
        form = {"csrf_token": match.group(1), "username": "operator", "password": password}
        statuses.append(client.post("/admin/login", data=form).status_code)
    return statuses


def _in_another_process(tmp_path: Path, url: str, extra: dict[str, Any], n: int) -> list[int]:
    env = {k: v for k, v in os.environ.items() if k != "REDIS_URL" and not k.startswith("AVREG_")}
    env["PYTHONPATH"] = str(ROOT)
    done = subprocess.run(
        [sys.executable, "-c", OTHER_WORKER, str(tmp_path / "b"), url, json.dumps(extra), str(n)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return list(json.loads(done.stdout.strip().splitlines()[-1]))


def _first_worker(tmp_path: Path, extra: dict[str, Any]) -> tuple[Any, str]:
    """A migrated SQLite file with the user "operator", and the app of the first worker."""
    from alembic import command

    from app.cli import alembic_config
    from services.auth import create_user

    url = f"sqlite:///{tmp_path / 'shared.sqlite3'}"
    command.upgrade(alembic_config(url), "head")
    app = _make_app(tmp_path / "a", url, **extra)
    with app.app_context(), db.unit_of_work() as session:
        create_user(session, username="operator", password=PASSWORD, role="operator")
    return app, url


def test_two_worker_processes_share_the_sign_in_limit(tmp_path: Path):
    extra = {"LOGIN_RATE_LIMIT": "3 per minute", "REDIS_URL": None}
    app, url = _first_worker(tmp_path, extra)
    try:
        assert app.config["RATELIMIT_STORAGE_URI"] == "avreg+sql://" + url
        client = app.test_client()
        assert wrong_sign_ins(client, 2) == [401, 401]
        # The other worker's first attempt is the third in the window, its second the fourth.
        assert _in_another_process(tmp_path, url, extra, 2) == [401, 429]
        # Back here the limit holds too, even for the right password.
        assert wrong_sign_ins(client, 1, password=PASSWORD) == [429]
    finally:
        db.dispose(app)


def test_memory_storage_counts_in_each_process_alone(tmp_path: Path):
    """The control: "memory://", still selectable, gives each process a limit of its own,
    which is what the test above would see if the counters were not shared."""
    extra = {
        "LOGIN_RATE_LIMIT": "3 per minute",
        "REDIS_URL": None,
        "RATELIMIT_STORAGE_URI": "memory://",
    }
    app, url = _first_worker(tmp_path, extra)
    try:
        client = app.test_client()
        assert wrong_sign_ins(client, 2) == [401, 401]
        assert _in_another_process(tmp_path, url, extra, 2) == [401, 401]
    finally:
        db.dispose(app)


@pytest.mark.parametrize(
    ("given", "expected"),
    [
        ({}, "avreg+sql://sqlite:////srv/avreg.sqlite3"),
        # Redis, with the database as fallback while Redis does not answer
        ({"REDIS_URL": "redis://cache:6379/0"}, "avreg+redis://cache:6379/0"),
        ({"RATELIMIT_STORAGE_URI": "memory://"}, "memory://"),
        ({"REDIS_URL": "redis://cache:6379/0", "RATELIMIT_STORAGE_URI": "memory://"}, "memory://"),
        ({"DATABASE_URL": "sqlite://"}, "memory://"),
    ],
)
def test_the_counters_live_in_redis_when_set_else_in_the_database(given, expected):
    config = {
        "ENV": "testing",
        "SECRET_KEY": "k",
        "INSTANCE_PATH": "/nonexistent",
        "DATABASE_URL": "sqlite:////srv/avreg.sqlite3",
        "RATELIMIT_STORAGE_URI": None,
        **given,
    }
    config_module.finalise(config)
    assert config["RATELIMIT_STORAGE_URI"] == expected
    if expected.startswith("avreg+redis://"):
        # While Redis does not answer, the counting goes on in the database.
        fallback = config["RATELIMIT_STORAGE_OPTIONS"]["fallback_uri"]
        assert fallback == "avreg+sql://sqlite:////srv/avreg.sqlite3"
