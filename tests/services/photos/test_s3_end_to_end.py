"""The whole photo path on S3-compatible storage (a real moto server on loopback): upload
through the API, the latest photo with its ETag and a thumbnail, a rolled-back upload leaves
no object, and the sweep finds orphans in the bucket."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
import sqlalchemy as sa

from app import create_app
from app.extensions import db
from models import Base, Photo
from services import catalog
from services.auth import create_token
from tests.support import images


@pytest.fixture
def s3_app(s3_url: str, tmp_path: Path):
    app = create_app(
        {
            "ENV": "testing",
            "SECRET_KEY": "k",
            "LOG_LEVEL": "WARNING",
            "JSON_LOGS": False,
            "DATABASE_URL": f"sqlite:///{tmp_path / 's3.sqlite3'}",
            "INSTANCE_PATH": str(tmp_path / "i"),
            "STORAGE_URL": s3_url,
            "JOBS_URL": "immediate",
            "AUTH_CACHE_TTL_S": 0,
        }
    )
    Base.metadata.create_all(db.engine(app))
    with app.app_context(), db.unit_of_work() as s:
        site = catalog.create_site(s, name="S", kind="substation")
        asset = catalog.create_asset(s, site.id, name="Q", kind="d")
        cam = catalog.create_camera(s, asset.id, name="C", mode="color", width=64, height=48)
        _, token = create_token(s, name="t", role="admin")
        app.config["TEST_CAMERA"], app.config["TEST_TOKEN"] = cam.id, token
    yield app
    db.dispose(app)


def test_photos_on_s3(s3_app, monkeypatch):
    client = s3_app.test_client()
    cam, auth = (
        s3_app.config["TEST_CAMERA"],
        {"Authorization": f"Bearer {s3_app.config['TEST_TOKEN']}"},
    )
    storage = s3_app.extensions["storage"]
    assert type(storage).__name__ == "S3Storage"
    data = images.jpeg(seed=70)
    r = client.post(
        f"/api/v1/cameras/{cam}/photos",
        data={"file": (io.BytesIO(data), "a.jpg")},
        content_type="multipart/form-data",
        headers=auth,
    )
    assert r.status_code == 201, r.get_json()
    photo = r.get_json()
    keys = list(storage.keys("cameras/"))
    assert len(keys) == 1 and photo["sha256"] in keys[0]
    r = client.get(f"/api/v1/cameras/{cam}/photos/latest", headers=auth)
    assert r.status_code == 200 and r.data == data and r.headers["ETag"] == f'"{photo["sha256"]}"'
    r = client.get(f"/api/v1/photos/{photo['id']}", headers={**auth, "Range": "bytes=2-5"})
    assert r.status_code == 206 and r.data == data[2:6]
    r = client.get(f"/api/v1/cameras/{cam}/photos/latest?max_side=16", headers=auth)
    assert r.status_code == 200 and list(storage.keys("thumbnails/"))

    import services.events

    def boom(*args, **kwargs):
        raise RuntimeError("commit never happens")

    monkeypatch.setattr(services.events, "publish", boom)
    r = client.post(
        f"/api/v1/cameras/{cam}/photos",
        data={"file": (io.BytesIO(images.jpeg(seed=71)), "b.jpg")},
        content_type="multipart/form-data",
        headers=auth,
    )
    assert r.status_code == 500
    assert len(list(storage.keys("cameras/"))) == 1  # the rolled-back upload's object is gone
    monkeypatch.undo()

    from services.photos.ingest import photo_key

    orphan = photo_key(cam, "cd" * 32, "jpg")
    storage.put(orphan, b"left by a crash")
    runner = s3_app.test_cli_runner()
    out = runner.invoke(args=["photos", "sweep", "--grace", "0"]).output
    assert "removed 1 file(s) without a photo row" in out and not storage.exists(orphan)
    with s3_app.app_context():
        assert db.session.scalar(sa.select(sa.func.count()).select_from(Photo)) == 1


def test_redirect_to_a_presigned_url(s3_app):
    """`?redirect=true` on S3: a 302 to a presigned URL that serves the bytes without
    credentials (fetched from moto with a plain HTTP client), the server's validators on the
    redirect, 304 still for a matching If-None-Match; bad values are 422 naming the field."""
    import requests

    client = s3_app.test_client()
    cam = s3_app.config["TEST_CAMERA"]
    auth = {"Authorization": f"Bearer {s3_app.config['TEST_TOKEN']}"}
    data = images.jpeg(seed=71)
    r = client.post(
        f"/api/v1/cameras/{cam}/photos",
        data={"file": (io.BytesIO(data), "a.jpg")},
        content_type="multipart/form-data",
        headers=auth,
    )
    assert r.status_code == 201
    photo = r.get_json()
    for path in (f"/api/v1/cameras/{cam}/photos/latest", f"/api/v1/photos/{photo['id']}"):
        r = client.get(f"{path}?redirect=true", headers=auth)
        assert r.status_code == 302, r.data
        assert r.headers["ETag"] == f'"{photo["sha256"]}"'
        assert r.headers["X-Photo-Id"] == str(photo["id"])
        assert r.headers["Cache-Control"] == "private, max-age=55"
        location = r.headers["Location"]
        assert "Signature=" in location  # SigV2 or SigV4, as the client is configured
        got = requests.get(location, timeout=10)  # no credentials: the signature is enough
        assert got.status_code == 200 and got.content == data
        assert got.headers["Content-Type"] == "image/jpeg"
        # (moto accepts any signature: that S3 refuses a tampered or expired one is S3's part)
        r = client.get(
            f"{path}?redirect=true", headers={**auth, "If-None-Match": f'"{photo["sha256"]}"'}
        )
        assert r.status_code == 304 and "Location" not in r.headers
    r = client.get(f"/api/v1/cameras/{cam}/photos/latest?redirect=maybe", headers=auth)
    assert r.status_code == 422
    assert any("redirect" in e["field"] for e in r.get_json()["errors"])
    r = client.get(f"/api/v1/cameras/{cam}/photos/latest?redirect=true")
    assert r.status_code == 401 and "Location" not in r.headers
