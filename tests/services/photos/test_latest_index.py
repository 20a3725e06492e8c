"""The in-memory latest-photo index (services/photos/latest_index.py): a hit reads no
database, a new photo is answered at once in the process that stored it, an index behind the
notifier is not trusted, a load that raced an event is not kept, entries expire."""

from __future__ import annotations

import io
import threading
import time

import pytest
from sqlalchemy import event

from app.extensions import db
from services.photos import latest_index
from tests.support import images


@pytest.fixture
def fast_app(tmp_path):
    from app import create_app
    from models import Base

    app = create_app(
        {
            "ENV": "testing",
            "SECRET_KEY": "k",
            "TESTING": True,
            "LOG_LEVEL": "WARNING",
            "JSON_LOGS": False,
            "DATABASE_URL": f"sqlite:///{tmp_path / 'idx.sqlite3'}",
            "INSTANCE_PATH": str(tmp_path / "i"),
            "JOBS_URL": "immediate",
            "AUTH_CACHE_TTL_S": 30,
            "EVENTS_NOTIFIER": "inprocess",
        }
    )
    Base.metadata.create_all(db.engine(app))
    from services import catalog
    from services.auth import create_token

    with app.app_context(), db.unit_of_work() as s:
        site = catalog.create_site(s, name="S", kind="substation")
        asset = catalog.create_asset(s, site.id, name="Q", kind="d")
        cam = catalog.create_camera(s, asset.id, name="C", mode="color", width=64, height=48)
        app.config["T_CAMERA"] = cam.id
        app.config["T_ADMIN"] = create_token(s, name="a", role="admin")[1]
        app.config["T_VIEWER"] = create_token(s, name="v", role="viewer")[1]
    yield app
    db.dispose(app)


def _upload(client, app, seed):
    r = client.post(
        f"/api/v1/cameras/{app.config['T_CAMERA']}/photos",
        data={"file": (io.BytesIO(images.jpeg(seed=seed)), "p.jpg")},
        content_type="multipart/form-data",
        headers={"Authorization": f"Bearer {app.config['T_ADMIN']}"},
    )
    assert r.status_code == 201, r.data
    return r.get_json()


def _statements_on_this_thread(app):
    seen: list[str] = []
    me = threading.current_thread()

    def count(conn, cursor, statement, *args):
        if threading.current_thread() is me:
            seen.append(statement)

    event.listen(db.engine(app), "before_cursor_execute", count)
    return seen, lambda: event.remove(db.engine(app), "before_cursor_execute", count)


def _wait_current(index, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not index.current():
        assert time.monotonic() < deadline, "the index never caught up"
        time.sleep(0.01)


def test_a_hit_reads_no_database_and_a_new_photo_is_served_at_once(fast_app):
    client = fast_app.test_client()
    index = fast_app.extensions["latest_index"]
    viewer = {"Authorization": f"Bearer {fast_app.config['T_VIEWER']}"}
    path = f"/api/v1/cameras/{fast_app.config['T_CAMERA']}/photos/latest"
    first = _upload(client, fast_app, 1)
    _wait_current(index)
    assert client.get(path, headers=viewer).headers["X-Photo-Id"] == str(first["id"])  # miss
    seen, stop = _statements_on_this_thread(fast_app)
    try:
        for _ in range(20):
            r = client.get(path, headers={**viewer, "If-None-Match": f'"{first["sha256"]}"'})
            assert r.status_code == 304
            r = client.get(path, headers=viewer)
            assert r.status_code == 200 and r.data == images.jpeg(seed=1)
        assert seen == []  # token and photo both from memory
    finally:
        stop()
    # the upload's commit bumps the notifier before its response: the very next request
    # (no waiting) must not be answered from the old entry
    second = _upload(client, fast_app, 2)
    r = client.get(path, headers=viewer)
    assert r.headers["X-Photo-Id"] == str(second["id"])
    assert r.headers["ETag"] == f'"{second["sha256"]}"'
    r = client.get(path, headers={**viewer, "If-None-Match": f'"{first["sha256"]}"'})
    assert r.status_code == 200 and r.data == images.jpeg(seed=2)


def test_behind_the_notifier_means_not_trusted(fast_app):
    client = fast_app.test_client()
    index = fast_app.extensions["latest_index"]
    notifier = fast_app.extensions["events"]
    viewer = {"Authorization": f"Bearer {fast_app.config['T_VIEWER']}"}
    camera = fast_app.config["T_CAMERA"]
    _upload(client, fast_app, 3)
    client.get(f"/api/v1/cameras/{camera}/photos/latest", headers=viewer)
    _wait_current(index)
    client.get(f"/api/v1/cameras/{camera}/photos/latest", headers=viewer)
    assert index.get(camera) is not None
    index.stop()  # no follower: what the notifier knows of is not applied
    notifier._bump(notifier.latest + 1)
    assert not index.current() and index.get(camera) is None


def test_a_load_that_raced_an_event_is_not_kept(fast_app, monkeypatch):
    client = fast_app.test_client()
    index = fast_app.extensions["latest_index"]
    camera = fast_app.config["T_CAMERA"]
    _upload(client, fast_app, 4)
    _wait_current(index)
    real = latest_index.latest_blob

    def racing(session, camera_id):
        blob = real(session, camera_id)
        index.invalidate(camera_id)  # a photo.created event applied during the read
        return blob

    monkeypatch.setattr(latest_index, "latest_blob", racing)
    with db.session_factory(fast_app)() as session:
        entry = index.load(session, camera)
    assert entry.blob.sha256  # the request is answered
    assert index.get(camera) is None  # answered, not kept
    monkeypatch.setattr(latest_index, "latest_blob", real)
    with db.session_factory(fast_app)() as session:
        index.load(session, camera)
    assert index.get(camera) is not None


def test_entries_expire_after_max_age(fast_app):
    now = [1000.0]
    index = latest_index.LatestIndex(
        db.engine(fast_app),
        fast_app.extensions["events"],
        cache_control="private, no-cache",
        max_age_s=10.0,
        clock=lambda: now[0],
    )
    client = fast_app.test_client()
    _upload(client, fast_app, 5)
    camera = fast_app.config["T_CAMERA"]
    try:
        _wait_current(index)
        with db.session_factory(fast_app)() as session:
            entry = index.load(session, camera)
        assert entry.headers_304[0] == ("ETag", entry.etag)
        assert index.get(camera) is entry
        now[0] += 10.5
        assert index.get(camera) is None
    finally:
        index.stop()
