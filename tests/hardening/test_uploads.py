"""Issue 12 items 7, 8, 13 and 2 (trajectory manifests): upload limits applied from the
header before anything is decoded, stored or queued; capture times from the future refused;
no file left behind by an upload whose commit failed. Every test runs on SQLite and on
PostgreSQL (tests/hardening/conftest.py)."""

from __future__ import annotations

import datetime as dt
import io
import json
import logging
import struct
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from functools import lru_cache

import numpy as np
import pytest
import sqlalchemy as sa
from PIL import ImageFile
from sqlalchemy import event, func, select

from app.extensions import db
from models import Camera, Job, Photo, Trajectory
from services.errors import InvalidInput
from services.photos import ingest
from services.photos.storage import MemoryStorage
from tests.support import images
from tests.support.localization import multipart, npy

PROBLEM = "application/problem+json"
W, H = 64, 48  # the camera's size


# ----------------------------------------------------------------------------- helpers


@lru_cache(maxsize=4)
def png_of_zeros(width: int, height: int, *, bit_depth: int = 8, colour_type: int = 0) -> bytes:
    """A valid PNG of `width`×`height` black pixels, written row by row through zlib so the
    test never holds the decoded image (a 20000×20000 1-bit PNG is ~50 kB on disk)."""
    channels = {0: 1, 2: 3}[colour_type]
    row = b"\x00" * (1 + (width * channels * bit_depth + 7) // 8)  # filter byte + samples
    z = zlib.compressobj(9)
    chunks = [z.compress(row) for _ in range(height)]
    idat = b"".join(chunks) + z.flush()

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body))
            + kind
            + body
            + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)
        )

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def small_png(seed: int, width: int = W, height: int = H) -> bytes:
    from PIL import Image

    rng = np.random.default_rng(seed)
    out = io.BytesIO()
    arr = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    Image.fromarray(arr).save(out, "PNG")
    return out.getvalue()


def K_for(width: int, height: int) -> list[list[float]]:
    return [[50.0, 0.0, width / 2], [0.0, 50.0, height / 2], [0.0, 0.0, 1.0]]


IDENTITY = {"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 0]}


def trajectory_zip(
    n: int = 4, *, images_by_frame=None, manifest_extra=None, frame_extra=None, deflate=False
):
    """A zip of `n` small frames; `images_by_frame[i]` replaces frame i's image bytes,
    `frame_extra[i]` adds keys to frame i's entry, `manifest_extra` to the manifest."""
    buf = io.BytesIO()
    frames = []
    xyz = np.zeros((H, W, 3), np.float32)
    method = zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", method) as z:
        for i in range(n):
            names = {"image": f"f{i}.png", "render": f"f{i}_r.png", "xyz": f"f{i}.npy"}
            z.writestr(names["image"], (images_by_frame or {}).get(i) or small_png(i))
            z.writestr(names["render"], small_png(100 + i))
            z.writestr(names["xyz"], npy(xyz))
            frames.append({"name": f"f{i}", **names, "cam_from_world": IDENTITY,
                           **(frame_extra or {}).get(i, {})})  # fmt: skip
        manifest = {"K": K_for(W, H), "frames": frames, **(manifest_extra or {})}
        z.writestr("manifest.json", json.dumps(manifest))
    return buf.getvalue()


def post_trajectory(api, data: bytes, **form):
    body = {"file": (io.BytesIO(data), "walk.zip"), **form}
    return api.post("/trajectories", role="operator", **multipart(body))


def assert_nothing_kept(app) -> None:
    with app.app_context():
        assert db.session.scalar(select(func.count()).select_from(Trajectory)) == 0
        assert db.session.scalar(select(func.count()).select_from(Job)) == 0
    assert list(app.extensions["storage"].keys("trajectories/")) == []


def field_of(r) -> str:
    return r.get_json()["errors"][0]["field"]


@pytest.fixture
def camera(api):
    site = api.post("/sites", json={"name": "S", "kind": "substation"}).get_json()
    asset = api.post(f"/sites/{site['id']}/assets", json={"name": "Q", "kind": "d"}).get_json()
    return api.post(
        f"/assets/{asset['id']}/cameras",
        json={"name": "C", "mode": "color", "width": W, "height": H},
    ).get_json()


def upload(api, camera_id, data, **form):
    body = {"file": (io.BytesIO(data), "p.png"), **form}
    return api.post(f"/cameras/{camera_id}/photos", role="uploader", **multipart(body))


def iso(when: dt.datetime) -> str:
    return when.isoformat().replace("+00:00", "Z")


# ----------------------------------------------------------------------------- item 7


def test_a_20000_square_png_in_a_trajectory_is_refused_at_upload_and_queues_nothing(api, app):
    huge = png_of_zeros(20000, 20000, bit_depth=1)
    assert len(huge) < 200_000  # a small file that would decode to 400 Mpx
    r = post_trajectory(api, trajectory_zip(2, images_by_frame={1: huge}))
    assert r.status_code == 413, r.get_json()
    assert r.mimetype == PROBLEM and field_of(r) == "manifest.frames[1].image"
    assert "20000×20000" in r.get_json()["detail"]
    assert_nothing_kept(app)


def test_bad_manifest_params_are_422_naming_the_field_and_queue_nothing(api, app):
    for params, field in (
        ({"detector": "bogus"}, "manifest.params.detector"),
        ({"ransac_threshold_px": -1}, "manifest.params.ransac_threshold_px"),
        ({"min_inliers": "many"}, "manifest.params.min_inliers"),
        ({"no_such_option": 1}, "manifest.params.no_such_option"),
        ("kaze", "manifest.params"),
    ):
        r = post_trajectory(api, trajectory_zip(manifest_extra={"params": params}))
        assert r.status_code == 422, (params, r.get_json())
        assert field_of(r) == field, (params, r.get_json())
    assert_nothing_kept(app)


def test_a_bad_frame_is_refused_at_upload_naming_the_frame(api, app):
    small_render = {3: {"render": "f0.png"}}  # same image as frame 0: fine, same size
    bad_k = {3: {"K": [[50, 0, 500], [0, 50, 24], [0, 0, 1]]}}  # principal point outside
    cases = (
        (trajectory_zip(images_by_frame={3: small_png(7, 80, 60)}), "manifest.frames[3].render"),
        (trajectory_zip(frame_extra=bad_k), "manifest.frames[3].K"),
        (trajectory_zip(frame_extra={3: {"xyz": "f3.png"}}), "manifest.frames[3].xyz"),
    )
    for data, field in cases:
        r = post_trajectory(api, data)
        assert r.status_code == 422, (field, r.get_json())
        assert field_of(r) == field, r.get_json()
    # a member whose deflate stream is damaged (zlib.error, not an OSError) is a 422 too
    data = bytearray(trajectory_zip(frame_extra={}, deflate=True))
    info = zipfile.ZipFile(io.BytesIO(bytes(data))).getinfo("f2.png")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    data[start : start + 16] = b"\xff" * 16
    r = post_trajectory(api, bytes(data))
    assert r.status_code == 422, r.get_json()
    assert field_of(r) == "manifest.frames[2].image", r.get_json()
    assert_nothing_kept(app)
    # the same checks let a sound upload through, with the params it set (not the defaults)
    r = post_trajectory(
        api,
        trajectory_zip(frame_extra=small_render, manifest_extra={"params": {"min_inliers": 12}}),
        params=json.dumps({"detector": "akaze"}),
    )
    assert r.status_code == 202, r.get_json()
    assert r.get_json()["params"] == {"min_inliers": 12, "detector": "akaze"}
    # its job ran (JOBS_URL=immediate) and, with no frame localised, still made its plots
    job = api.get(r.get_json()["job"]["url"], role="viewer").get_json()
    assert job["status"] == "done", job


def test_a_deeply_nested_manifest_is_422_not_a_500(api, app):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("manifest.json", "[" * 1000 + "]" * 1000)
    r = post_trajectory(api, buf.getvalue())
    assert r.status_code == 422, r.get_json()
    assert field_of(r) == "manifest.json" and "nested" in r.get_json()["detail"]
    # a non-finite number is refused the same way
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("manifest.json", '{"K": [[1e999, 0, 1], [0, 1, 1], [0, 0, 1]], "frames": []}')
    r = post_trajectory(api, buf.getvalue())
    assert r.status_code == 422 and field_of(r) == "manifest.json"
    assert_nothing_kept(app)


@pytest.fixture
def decode_spy(monkeypatch):
    """Counts full decodes: Pillow's ImageFile.load is where pixel data is inflated."""
    calls = []
    real = ImageFile.ImageFile.load

    def load(self):  # noqa: ANN001, ANN202
        calls.append(self.size)
        return real(self)

    monkeypatch.setattr(ImageFile.ImageFile, "load", load)
    return calls


def test_a_wrong_size_16_bit_png_is_refused_from_its_header(api, app, camera, decode_spy):
    big = png_of_zeros(8000, 8000, bit_depth=16)
    assert app.config["PHOTO_MAX_PIXELS"] >= 8000 * 8000  # only the size check stops it
    r = upload(api, camera["id"], big)
    assert r.status_code == 422, r.get_json()
    assert field_of(r) == "file" and "8000×8000" in r.get_json()["detail"]
    assert decode_spy == []  # refused without a full decode
    with app.app_context():
        assert db.session.scalar(select(func.count()).select_from(Photo)) == 0
    # the spy does see a decode when the size is right
    r = upload(api, camera["id"], png_of_zeros(W, H, bit_depth=16))
    assert r.status_code == 201, r.get_json()
    assert r.get_json()["bit_depth"] == 16 and (W, H) in decode_spy


def test_too_many_pixels_is_refused_from_the_header(api, app, camera, decode_spy):
    app.config["PHOTO_MAX_PIXELS"] = 1_000_000
    r = upload(api, camera["id"], png_of_zeros(20000, 20000, bit_depth=1))
    assert r.status_code == 422 and field_of(r) == "file"
    assert "decompression bomb" in r.get_json()["detail"] and decode_spy == []


# ----------------------------------------------------------------------------- item 8


def test_a_capture_time_beyond_the_skew_is_refused_from_the_form(api, app, camera):
    assert app.config["PHOTO_MAX_CLOCK_SKEW_S"] == 300
    r = upload(api, camera["id"], small_png(1), captured_at="2999-01-01T00:00:00Z")
    assert r.status_code == 422, r.get_json()
    assert field_of(r) == "captured_at" and "PHOTO_MAX_CLOCK_SKEW_S" in r.get_json()["detail"]
    r = upload(api, camera["id"], small_png(1), captured_at="9999-12-31T23:00:00-05:00")
    assert r.status_code == 422 and field_of(r) == "captured_at"  # no UTC time: not a 500
    soon = dt.datetime.now(dt.UTC) + dt.timedelta(minutes=20)
    r = upload(api, camera["id"], small_png(1), captured_at=iso(soon))
    assert r.status_code == 422 and field_of(r) == "captured_at"
    # within the skew: accepted, and it is the latest
    near = dt.datetime.now(dt.UTC) + dt.timedelta(seconds=60)
    r = upload(api, camera["id"], small_png(1), captured_at=iso(near))
    assert r.status_code == 201, r.get_json()
    assert r.get_json()["captured_at_source"] == "form"
    # the setting widens it
    app.config["PHOTO_MAX_CLOCK_SKEW_S"] = 3600
    r = upload(api, camera["id"], small_png(2), captured_at=iso(soon))
    assert r.status_code == 201, r.get_json()


def test_a_capture_time_beyond_the_skew_is_refused_from_exif(api, app, camera):
    future = dt.datetime(2999, 1, 1, 0, 0)
    r = upload(api, camera["id"], images.jpeg(W, H, seed=3, when=future, offset="+00:00"))
    assert r.status_code == 422, r.get_json()
    assert field_of(r) == "file.exif.DateTimeOriginal"
    near = dt.datetime.now(dt.UTC).replace(tzinfo=None) + dt.timedelta(seconds=60)
    r = upload(api, camera["id"], images.jpeg(W, H, seed=3, when=near, offset="+00:00"))
    assert r.status_code == 201, r.get_json()
    assert r.get_json()["captured_at_source"] == "exif"
    with app.app_context():
        assert db.session.scalar(select(func.count()).select_from(Photo)) == 1


def test_the_skew_boundary_with_an_injected_clock(app, camera):
    now = dt.datetime(2026, 6, 1, 12, 0, tzinfo=dt.UTC)
    store = MemoryStorage()
    limits = {"max_bytes": 10**7, "max_pixels": 10**7, "max_clock_skew_s": 300.0}
    with app.app_context(), db.unit_of_work() as session:
        at_limit = now + dt.timedelta(seconds=300)
        got = ingest.ingest_photo(
            session, store, camera["id"], small_png(1), captured_at=at_limit, now=now, **limits
        )
        assert got.created and got.photo.captured_at == at_limit
        with pytest.raises(InvalidInput) as refused:
            ingest.ingest_photo(
                session, store, camera["id"], small_png(2), now=now, **limits,
                captured_at=at_limit + dt.timedelta(seconds=1),
            )  # fmt: skip
        assert refused.value.field == "captured_at"


def test_a_stored_future_photo_no_longer_pins_latest(app, camera):
    """Photos stored before the check (simulated with a huge skew) give way to the next
    upload instead of staying "latest" until 2999."""
    store = MemoryStorage()
    limits = {"max_bytes": 10**7, "max_pixels": 10**7}
    now = dt.datetime(2026, 6, 1, 12, 0, tzinfo=dt.UTC)
    with app.app_context(), db.unit_of_work() as session:
        pinned = ingest.ingest_photo(
            session, store, camera["id"], small_png(1), now=now, max_clock_skew_s=1e12,
            captured_at=dt.datetime(2999, 1, 1, tzinfo=dt.UTC), **limits,
        ).photo  # fmt: skip
        assert session.get(Camera, camera["id"]).latest_photo_id == pinned.id
        later = now + dt.timedelta(minutes=5)
        fresh = ingest.ingest_photo(
            session, store, camera["id"], small_png(2), now=later, **limits
        ).photo
        assert session.get(Camera, camera["id"]).latest_photo_id == fresh.id
        # an older (but sane) photo afterwards does not take it back
        ingest.ingest_photo(
            session, store, camera["id"], small_png(3), now=later, **limits,
            captured_at=now,
        )  # fmt: skip
        assert session.get(Camera, camera["id"]).latest_photo_id == fresh.id


# ----------------------------------------------------------------------------- item 13


class Outage:
    """The database goes away after the file was written.

    `at="commit"`: the COMMIT raises. `at="insert"`: the photo's INSERT raises, and so does
    the ROLLBACK that follows (SQLAlchemy's after_rollback event never fires then). With
    `stays_down`, every later connection attempt fails until `end()`, so the compensation
    cannot ask the database either."""

    def __init__(self, engine: sa.Engine, *, at: str, stays_down: bool) -> None:
        self.engine, self.at, self.stays_down = engine, at, stays_down
        self.armed, self.down, self.rollback_failed = True, False, False
        self._events = (
            ("commit", self._commit),
            ("before_cursor_execute", self._execute),
            ("rollback", self._rollback),
            ("checkout", self._checkout),
        )
        for name, fn in self._events:
            event.listen(engine, name, fn)

    def _fail(self, what: str) -> None:
        self.armed, self.down = False, self.stays_down
        raise sa.exc.OperationalError(what, {}, ConnectionError("server went away"))

    def _commit(self, conn) -> None:  # noqa: ANN001
        if self.armed and self.at == "commit":
            self._fail("COMMIT")

    def _execute(self, conn, cursor, statement, *args) -> None:  # noqa: ANN001
        # the photo's row, or the trajectory's job (its zip is written before that INSERT)
        if self.armed and self.at == "insert" and statement.startswith(_DOOMED_INSERTS):
            self._fail("INSERT")

    def _rollback(self, conn) -> None:  # noqa: ANN001
        if not self.armed and self.at == "insert" and not self.rollback_failed:
            self.rollback_failed = True
            # a server that went away has dropped the transaction (and its locks) itself
            conn.connection.dbapi_connection.rollback()
            raise sa.exc.OperationalError("ROLLBACK", {}, ConnectionError("server went away"))

    def _checkout(self, dbapi_conn, record, proxy) -> None:  # noqa: ANN001
        if self.down:
            raise sa.exc.DisconnectionError("connection refused")

    def end(self) -> None:
        self.down = False
        for name, fn in self._events:
            event.remove(self.engine, name, fn)


@contextmanager
def unlogged() -> Iterator[None]:
    """The outage's unhandled errors are logged with rich tracebacks (locals included) that
    take seconds each to render on a busy machine; they are the expected ones here."""
    logging.disable(logging.CRITICAL)
    try:
        yield
    finally:
        logging.disable(logging.NOTSET)


_DOOMED_INSERTS = ("INSERT INTO photos ", "INSERT INTO jobs ")
OUTAGES = {
    "commit-raises": {"at": "commit", "stays_down": False},
    "commit-raises-database-down": {"at": "commit", "stays_down": True},
    "insert-and-rollback-raise-database-down": {"at": "insert", "stays_down": True},
}


@pytest.mark.parametrize("outage", list(OUTAGES))
@pytest.mark.parametrize("store", ["file", "memory"])
def test_a_failed_upload_leaves_no_photo_file(api, app, camera, store, outage):
    if store == "memory":  # the fake, standing in for S3: same interface, no disk
        app.extensions["storage"] = MemoryStorage()
    storage = app.extensions["storage"]
    down = Outage(db.engine(app), **OUTAGES[outage])
    try:
        with unlogged():
            r = upload(api, camera["id"], small_png(5))
    finally:
        down.end()
    assert r.status_code >= 500
    # the failure came after the file was written (and the ROLLBACK failed where planned)
    assert not down.armed and down.rollback_failed == (down.at == "insert")
    assert list(storage.keys("cameras/")) == []
    if store == "file":
        root = storage.root / "cameras"
        assert not root.exists() or [p for p in root.rglob("*") if p.is_file()] == []
    with app.app_context():
        assert db.session.scalar(select(func.count()).select_from(Photo)) == 0
    # the database is back: the same photo goes through
    assert upload(api, camera["id"], small_png(5)).status_code == 201
    assert len(list(storage.keys("cameras/"))) == 1


@pytest.mark.parametrize("outage", list(OUTAGES))
def test_a_failed_upload_leaves_no_trajectory_zip(api, app, outage):
    down = Outage(db.engine(app), **OUTAGES[outage])
    try:
        with unlogged():
            r = post_trajectory(api, trajectory_zip(1))
    finally:
        down.end()
    assert r.status_code >= 500
    assert not down.armed and down.rollback_failed == (down.at == "insert")
    assert_nothing_kept(app)


def test_a_folder_is_sorted_by_exif_time_without_decoding_it(tmp_path, decode_spy):
    """`flask photos replay` orders a folder by capture time: from the headers alone."""
    from services.photos.importer import file_time

    when = dt.datetime(2021, 5, 4, 3, 2, 1)
    path = tmp_path / "a.jpg"
    path.write_bytes(images.jpeg(W, H, seed=9, when=when, offset="+02:00"))
    got = file_time(path)
    assert got == when.replace(tzinfo=dt.timezone(dt.timedelta(hours=2)))
    assert decode_spy == []
    broken = tmp_path / "b.jpg"
    broken.write_bytes(b"not an image")
    assert file_time(broken).tzinfo is not None  # its modification time
