"""flask photos import | watch | replay | sweep."""

from __future__ import annotations

import datetime as dt
import os
import time
from pathlib import Path

import pytest
import sqlalchemy as sa

from app import create_app
from app.extensions import db
from models import Photo
from services.photos import importer
from tests.support import images


@pytest.fixture
def cli_app(tmp_path: Path):
    app = create_app(
        {
            "ENV": "testing",
            "SECRET_KEY": "k",
            "LOG_LEVEL": "WARNING",
            "JSON_LOGS": False,
            "DATABASE_URL": f"sqlite:///{tmp_path / 'cli.sqlite3'}",
            "INSTANCE_PATH": str(tmp_path / "instance"),
        }
    )
    runner = app.test_cli_runner()
    assert runner.invoke(args=["db", "upgrade"]).exit_code == 0
    from services import catalog

    with app.app_context(), db.unit_of_work() as s:
        site = catalog.create_site(s, name="S", kind="substation")
        asset = catalog.create_asset(s, site.id, name="Q", kind="d")
        cam = catalog.create_camera(s, asset.id, name="C", mode="color", width=64, height=48)
        app.config["CAMERA_ID"] = cam.id
    yield app
    db.dispose(app)


def _count(app) -> int:
    with app.app_context():
        return db.session.scalar(sa.select(sa.func.count()).select_from(Photo))


def test_import_folder(cli_app, tmp_path: Path):
    folder = tmp_path / "drop"
    folder.mkdir()
    for i in range(3):
        (folder / f"{i}.jpg").write_bytes(images.jpeg(seed=i))
    (folder / "dup.jpg").write_bytes(images.jpeg(seed=0))
    (folder / "bad.jpg").write_bytes(b"not a jpeg")
    (folder / "wrong.png").write_bytes(images.png16(80, 48))
    (folder / "notes.txt").write_text("ignored")
    cam = cli_app.config["CAMERA_ID"]
    r = cli_app.test_cli_runner().invoke(
        args=["photos", "import", str(folder), "--camera", str(cam)]
    )
    assert r.exit_code == 0, r.output
    assert "3 created, 1 already there, 2 rejected" in r.output
    assert "bad.jpg" in r.output and "wrong.png" in r.output
    assert _count(cli_app) == 3
    r = cli_app.test_cli_runner().invoke(args=["photos", "import", str(folder), "--camera", "999"])
    assert r.exit_code != 0 and "camera 999" in r.output


def test_watch_waits_for_stable_files(cli_app, tmp_path: Path):
    folder = tmp_path / "watch"
    folder.mkdir()
    (folder / "a.jpg").write_bytes(images.jpeg(seed=30))
    outcomes = []
    polls = {"n": 0}

    def stop() -> bool:
        polls["n"] += 1
        return polls["n"] > 20 or len(outcomes) == 2

    with cli_app.app_context():
        ingest_one = __import__("app.cli", fromlist=["_ingest_one"])._ingest_one(
            cli_app.config["CAMERA_ID"], "watch"
        )
        for i, (path, outcome) in enumerate(
            importer.watch(folder, ingest_one, interval_s=0.01, stop=stop)
        ):
            outcomes.append((path.name, outcome))
            if i == 0:
                (folder / "b.jpg").write_bytes(images.jpeg(seed=31))
    assert outcomes == [("a.jpg", "created"), ("b.jpg", "created")]
    assert _count(cli_app) == 2


def test_replay_at_speed(cli_app, tmp_path: Path):
    folder = tmp_path / "replay"
    folder.mkdir()
    base = dt.datetime(2018, 1, 1, 0, 0, tzinfo=dt.UTC)
    for i in range(3):
        p = folder / f"{i}.jpg"
        p.write_bytes(images.jpeg(seed=40 + i))
        stamp = (base + dt.timedelta(seconds=60 * i)).timestamp()
        os.utime(p, (stamp, stamp))
    sleeps: list[float] = []
    start = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    with cli_app.app_context():
        ingest_one = __import__("app.cli", fromlist=["_ingest_one"])._ingest_one(
            cli_app.config["CAMERA_ID"], "replay"
        )
        out = list(
            importer.replay(
                importer.image_files(folder),
                ingest_one,
                speed=60,
                sleep=sleeps.append,
                clock=lambda: start,
            )
        )
    assert sleeps == [1.0, 1.0]  # 60 s gaps at 60×
    assert [stamp for _, stamp, _ in out] == [
        start,
        start + dt.timedelta(seconds=1),
        start + dt.timedelta(seconds=2),
    ]
    with cli_app.app_context():
        kept = sorted(db.session.scalars(sa.select(Photo.captured_at)))
    assert kept[0] == start
    r = cli_app.test_cli_runner().invoke(
        args=[
            "photos",
            "replay",
            str(folder),
            "--camera",
            str(cli_app.config["CAMERA_ID"]),
            "--speed",
            "100000",
            "--keep-times",
        ]
    )
    assert r.exit_code == 0 and r.output.count("duplicate") == 3


def test_sweep_removes_orphans_and_reports_missing(cli_app, tmp_path: Path):
    cam = cli_app.config["CAMERA_ID"]
    storage = cli_app.extensions["storage"]
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / "a.jpg").write_bytes(images.jpeg(seed=50))
    (folder / "b.jpg").write_bytes(images.jpeg(seed=51))
    runner = cli_app.test_cli_runner()
    runner.invoke(args=["photos", "import", str(folder), "--camera", str(cam)])
    # a file whose row never committed, and a row whose file vanished
    from services.photos.ingest import photo_key

    orphan = photo_key(cam, "ab" * 32, "jpg")
    storage.put(orphan, b"left by a crash")
    with cli_app.app_context():
        victim = db.session.scalars(sa.select(Photo).order_by(Photo.id)).first()
        storage.delete(victim.storage_key)
        victim_id = victim.id
    r = runner.invoke(args=["photos", "sweep", "--grace", "3600"])
    assert "kept 1 recent file" in r.output and storage.exists(orphan)
    r = runner.invoke(args=["photos", "sweep", "--grace", "0", "--dry-run"])
    assert "would remove 1 file" in r.output and storage.exists(orphan)
    r = runner.invoke(args=["photos", "sweep", "--grace", "0"])
    assert r.exit_code == 0, r.output
    assert "removed 1 file(s) without a photo row" in r.output and not storage.exists(orphan)
    assert f"missing file for photo {victim_id}" in r.output
    r = runner.invoke(args=["photos", "sweep", "--grace", "0", "--delete-missing"])
    assert r.exit_code == 0 and _count(cli_app) == 1
    client = cli_app.test_client()
    tok = (
        runner.invoke(args=["tokens", "create", "--role", "viewer", "--name", "v"])
        .output.strip()
        .splitlines()[-1]
    )
    latest = client.get(
        f"/api/v1/cameras/{cam}/photos/latest", headers={"Authorization": f"Bearer {tok}"}
    )
    assert latest.status_code == 200  # the camera points at its remaining photo
    time.sleep(0)
