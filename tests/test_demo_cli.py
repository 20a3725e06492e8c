"""`flask demo feed | token | wait` against a real server on loopback: the feed uploads
through POST /api/v1/cameras/{id}/photos with an uploader token it keeps in instance/ (0600)."""

from __future__ import annotations

import stat
import threading
from pathlib import Path

import pytest
import sqlalchemy as sa
from werkzeug.serving import make_server

from app import create_app
from app.extensions import db
from models import ApiToken, Camera, Photo


@pytest.fixture(scope="module")
def demo_server(tmp_path_factory):
    """A migrated database with the demo loaded (no tunnel), served on 127.0.0.1."""
    tmp = tmp_path_factory.mktemp("democli")
    app = create_app(
        {
            "ENV": "testing",
            "SECRET_KEY": "k",
            "LOG_LEVEL": "WARNING",
            "JSON_LOGS": False,
            "DATABASE_URL": f"sqlite:///{tmp / 'cli.sqlite3'}",
            "INSTANCE_PATH": str(tmp / "instance"),
            "AUTH_CACHE_TTL_S": 0,
        }
    )
    runner = app.test_cli_runner()
    assert runner.invoke(args=["db", "upgrade"]).exit_code == 0
    r = runner.invoke(args=["demo", "--no-tunnel", "--timezone", "Europe/Lisbon"])
    assert r.exit_code == 0, r.output
    server = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield app, runner, f"http://127.0.0.1:{server.server_port}", tmp / "instance"
    finally:
        server.shutdown()
        db.dispose(app)


def _feed_photos(app) -> int:
    with app.app_context():
        n = db.session.scalar(
            sa.select(sa.func.count(Photo.id)).where(Photo.uploaded_by == "demo feed")
        )
        db.session.rollback()
        return int(n)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_feed_uploads_one_photo_per_camera_over_http(demo_server):
    app, runner, url, instance = demo_server
    before = _feed_photos(app)
    r = runner.invoke(args=["demo", "feed", "--url", url, "--rounds", "1", "--every", "0.1"])
    assert r.exit_code == 0, r.output
    assert "8 cameras" in r.output and "failed" not in r.output, r.output
    assert _feed_photos(app) == before + 8
    token_file = instance / "demo_uploader_token"
    assert _mode(token_file) == 0o600
    token = token_file.read_text().strip()
    with app.app_context():
        # Every camera's latest photo is now the feed's, and the site says so in the site's
        # time zone (the form's captured_at carries UTC).
        for cam in db.session.scalars(sa.select(Camera)):
            latest = db.session.get(Photo, cam.latest_photo_id)
            assert latest.uploaded_by == "demo feed", cam.name
        row = db.session.scalar(sa.select(ApiToken).where(ApiToken.name == "demo feed"))
        assert row.role == "uploader"
        db.session.rollback()

    # A second run reuses the saved token; two rounds, two photos per camera.
    r = runner.invoke(args=["demo", "feed", "--url", url, "--rounds", "2", "--every", "0.1"])
    assert r.exit_code == 0, r.output
    assert _feed_photos(app) == before + 8 * 3
    assert token_file.read_text().strip() == token

    # Revoked (or from another database): the feed makes itself a new one and carries on.
    with app.app_context(), db.unit_of_work() as session:
        session.execute(sa.update(ApiToken).values(revoked_at=sa.func.now()))
    r = runner.invoke(args=["demo", "feed", "--url", url, "--rounds", "1", "--every", "0.1"])
    assert r.exit_code == 0, r.output
    assert "failed" not in r.output, r.output
    assert _feed_photos(app) == before + 8 * 4
    assert token_file.read_text().strip() != token and _mode(token_file) == 0o600


def test_feed_refuses_bad_options(demo_server):
    app, runner, url, _ = demo_server
    r = runner.invoke(args=["demo", "feed", "--url", url, "--every", "0"])
    assert r.exit_code == 2 and "--every" in r.output
    r = runner.invoke(args=["demo", "feed", "--url", url, "--site-id", "999", "--rounds", "1"])
    assert r.exit_code == 1 and "site 999 does not exist" in r.output
    for spec, message in (("SS1.Q9=open", "'SS1.Q9'"), ("SS1.Q1=ajar", "one of"), ("Q1", "TAG")):
        r = runner.invoke(args=["demo", "feed", "--url", url, "--field", spec, "--rounds", "1"])
        assert r.exit_code == 2 and "--field" in r.output and message in r.output, r.output


def test_token_is_saved_0600_and_reused_while_it_works(demo_server):
    app, runner, url, instance = demo_server
    r = runner.invoke(args=["demo", "token", "--role", "admin"])
    assert r.exit_code == 0, r.output
    token = r.output.strip().splitlines()[-1]
    path = instance / "admin_token"
    assert path.read_text().strip() == token and _mode(path) == 0o600
    r = runner.invoke(args=["demo", "token", "--role", "admin"])
    assert r.output.strip().splitlines()[-1] == token and "saved admin token" in r.output
    # The printed token works against the server.
    import urllib.request

    req = urllib.request.Request(
        f"{url}/api/v1/cameras", headers={"Authorization": f"Bearer {token}"}
    )
    with urllib.request.urlopen(req, timeout=5) as answer:
        assert answer.status == 200
    # A file holding a token of another role (or garbage) is replaced by a new admin token.
    path.write_text("avr_not-a-token\n")
    r = runner.invoke(args=["demo", "token", "--role", "admin"])
    new = r.output.strip().splitlines()[-1]
    assert new != token and path.read_text().strip() == new and "new admin token" in r.output


def test_wait_gives_up_when_nothing_answers(demo_server):
    _, runner, url, _ = demo_server
    assert runner.invoke(args=["demo", "wait", "--url", url, "--timeout", "5"]).exit_code == 0
    # A loopback port nobody listens on (the server's port + a fresh socket would race).
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    r = runner.invoke(
        args=["demo", "wait", "--url", f"http://127.0.0.1:{free}", "--timeout", "0.5"]
    )
    assert r.exit_code == 1 and "did not answer" in r.output


def test_demo_refuses_an_unknown_time_zone(tmp_path):
    app = create_app(
        {
            "ENV": "testing",
            "SECRET_KEY": "k",
            "LOG_LEVEL": "WARNING",
            "JSON_LOGS": False,
            "DATABASE_URL": f"sqlite:///{tmp_path / 'tz.sqlite3'}",
            "INSTANCE_PATH": str(tmp_path / "instance"),
        }
    )
    runner = app.test_cli_runner()
    runner.invoke(args=["db", "upgrade"])
    r = runner.invoke(args=["demo", "--no-photos", "--timezone", "Mars/Olympus"])
    assert r.exit_code == 2 and "--timezone" in r.output and "IANA" in r.output
    with app.app_context():
        assert db.session.scalar(sa.text("SELECT count(*) FROM sites")) == 0
    db.dispose(app)
