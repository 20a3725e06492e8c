"""Photos: upload with validation, idempotence and atomicity; serving with ETag, 304, Range
and thumbnails; history."""

from __future__ import annotations

import datetime as dt
import io

import pytest
from PIL import Image
from sqlalchemy import func, select

from app.extensions import db
from models import Photo, Thumbnail
from tests.support import images

PROBLEM = "application/problem+json"


@pytest.fixture
def camera(api):
    site = api.post(
        "/sites", json={"name": "S", "kind": "substation", "timezone": "Europe/Berlin"}
    ).get_json()
    asset = api.post(
        f"/sites/{site['id']}/assets", json={"name": "Q1", "kind": "disconnector"}
    ).get_json()
    return api.post(
        f"/assets/{asset['id']}/cameras",
        json={"name": "C1", "mode": "color", "width": 64, "height": 48},
    ).get_json()


def upload(api, camera_id, data, *, role="uploader", filename="p.jpg", **form):
    body = {"file": (io.BytesIO(data), filename), **form}
    return api.post(
        f"/cameras/{camera_id}/photos", data=body, content_type="multipart/form-data", role=role
    )


def test_upload_then_the_same_bytes_again(api, app, camera):
    data = images.jpeg(seed=1)
    r = upload(api, camera["id"], data)
    assert r.status_code == 201, r.get_json()
    photo = r.get_json()
    assert (
        photo["content_type"] == "image/jpeg" and photo["bit_depth"] == 8 and photo["channels"] == 3
    )
    assert photo["captured_at_source"] == "received" and photo["bytes"] == len(data)
    assert r.headers["Location"] == f"/api/v1/photos/{photo['id']}"
    again = upload(api, camera["id"], data)
    assert again.status_code == 200 and again.get_json()["id"] == photo["id"]
    with app.app_context():
        assert db.session.scalar(select(func.count()).select_from(Photo)) == 1
    meta = api.get(f"/photos/{photo['id']}/meta", role="viewer").get_json()
    assert meta["sha256"] == photo["sha256"]


def test_sixteen_bit_png_and_tiff(api, camera):
    for data, ctype in ((images.png16(seed=2), "image/png"), (images.tiff16(seed=3), "image/tiff")):
        r = upload(api, camera["id"], data)
        assert r.status_code == 201, r.get_json()
        assert r.get_json()["bit_depth"] == 16 and r.get_json()["content_type"] == ctype


def test_capture_time_from_form_then_exif_then_receive_time(api, camera):
    r = upload(api, camera["id"], images.jpeg(seed=4), captured_at="2018-01-01T10:00:00+00:00")
    assert r.get_json()["captured_at_source"] == "form"
    assert r.get_json()["captured_at"].startswith("2018-01-01T10:00:00")
    # EXIF without an offset is read in the site's zone (Europe/Berlin: UTC+1 in January)
    r = upload(api, camera["id"], images.jpeg(seed=5, when=dt.datetime(2017, 12, 31, 23, 3)))
    assert r.get_json()["captured_at_source"] == "exif"
    assert r.get_json()["captured_at"].startswith("2017-12-31T22:03:00")
    r = upload(
        api,
        camera["id"],
        images.jpeg(seed=6, when=dt.datetime(2018, 1, 1, 22, 46), offset="-02:00"),
    )
    assert r.get_json()["captured_at"].startswith("2018-01-02T00:46:00")


@pytest.mark.parametrize(
    "case",
    ["wrong_size", "not_an_image", "truncated", "gif", "bomb", "empty", "no_file", "bad_time"],
)
def test_bad_uploads_are_422_and_leave_nothing(api, app, camera, case):
    app.config["PHOTO_MAX_PIXELS"] = 1_000_000
    form = {}
    if case == "wrong_size":
        data = images.jpeg(80, 48)
    elif case == "not_an_image":
        data = b"%PDF-1.4 definitely not a photo"
    elif case == "truncated":
        full = images.jpeg(seed=7)
        data = full[: len(full) * 3 // 5]
    elif case == "gif":
        data = images.gif()
    elif case == "bomb":
        data = images.png_bomb(4000)
    elif case == "empty":
        data = b""
    elif case == "bad_time":
        data, form = images.jpeg(seed=8), {"captured_at": "yesterday-ish"}
    if case == "no_file":
        r = api.post(
            f"/cameras/{camera['id']}/photos",
            data={"captured_at": "2018-01-01T00:00:00Z"},
            content_type="multipart/form-data",
            role="uploader",
        )
    else:
        r = upload(api, camera["id"], data, **form)
    assert r.status_code == 422, (case, r.get_json())
    assert r.mimetype == PROBLEM
    err = r.get_json()["errors"][0]
    assert err["field"] == ("captured_at" if case == "bad_time" else "file")
    reason = r.get_json()["detail"]
    expected = {
        "wrong_size": "64×48",
        "not_an_image": "not an image",
        "truncated": "decoded",
        "gif": "GIF",
        "bomb": "decompression bomb",
        "empty": "empty",
    }
    if case in expected:
        assert expected[case] in reason, reason
    with app.app_context():
        assert db.session.scalar(select(func.count()).select_from(Photo)) == 0
    assert list(app.extensions["storage"].keys("cameras/")) == []


def test_upload_limits_roles_and_content_type(api, app, camera):
    app.config["PHOTO_MAX_BYTES"] = 1000
    r = upload(api, camera["id"], images.jpeg(seed=9))
    assert r.status_code == 413 and r.mimetype == PROBLEM
    app.config["PHOTO_MAX_BYTES"] = 10**7
    assert upload(api, camera["id"], images.jpeg(seed=9), role="viewer").status_code == 403
    assert upload(api, camera["id"], images.jpeg(seed=9), role="scada").status_code == 403
    assert upload(api, camera["id"], images.jpeg(seed=9), role="operator").status_code == 201
    r = api.post(f"/cameras/{camera['id']}/photos", json={"file": "x"}, role="uploader")
    assert r.status_code == 415
    assert upload(api, 999, images.jpeg(seed=10)).status_code == 404


def test_a_failed_commit_removes_the_file(api, app, camera, monkeypatch):
    import services.events

    def boom(*args, **kwargs):
        raise RuntimeError("the database went away")

    monkeypatch.setattr(services.events, "publish", boom)
    r = upload(api, camera["id"], images.jpeg(seed=11))
    assert r.status_code == 500 and r.mimetype == PROBLEM
    with app.app_context():
        assert db.session.scalar(select(func.count()).select_from(Photo)) == 0
    assert list(app.extensions["storage"].keys("cameras/")) == []


def test_latest_photo_etag_304_range(api, camera):
    assert api.get(f"/cameras/{camera['id']}/photos/latest").status_code == 404
    data = images.jpeg(seed=12)
    photo = upload(api, camera["id"], data, captured_at="2020-05-01T12:00:00Z").get_json()
    r = api.get(f"/cameras/{camera['id']}/photos/latest", role="viewer")
    assert r.status_code == 200 and r.data == data and r.mimetype == "image/jpeg"
    assert r.headers["ETag"] == f'"{photo["sha256"]}"'
    assert r.headers["Cache-Control"] == "private, no-cache"
    assert r.headers["Accept-Ranges"] == "bytes" and "Last-Modified" in r.headers
    etag, last_mod = r.headers["ETag"], r.headers["Last-Modified"]
    r = api.get(f"/cameras/{camera['id']}/photos/latest", headers={"If-None-Match": etag})
    assert r.status_code == 304 and r.data == b"" and r.headers["ETag"] == etag
    r = api.get(f"/cameras/{camera['id']}/photos/latest", headers={"If-None-Match": '"other"'})
    assert r.status_code == 200
    r = api.get(f"/cameras/{camera['id']}/photos/latest", headers={"If-Modified-Since": last_mod})
    assert r.status_code == 304
    # If-None-Match wins over If-Modified-Since (RFC 9110 §13.2.2)
    r = api.get(
        f"/cameras/{camera['id']}/photos/latest",
        headers={"If-Modified-Since": last_mod, "If-None-Match": '"other"'},
    )
    assert r.status_code == 200
    r = api.get(f"/cameras/{camera['id']}/photos/latest", headers={"Range": "bytes=0-9"})
    assert r.status_code == 206 and r.data == data[:10]
    assert r.headers["Content-Range"] == f"bytes 0-9/{len(data)}"
    r = api.get(f"/cameras/{camera['id']}/photos/latest", headers={"Range": "bytes=-5"})
    assert r.status_code == 206 and r.data == data[-5:]
    r = api.get(
        f"/cameras/{camera['id']}/photos/latest", headers={"Range": f"bytes={len(data) + 10}-"}
    )
    assert r.status_code == 416 and r.headers["Content-Range"] == f"bytes */{len(data)}"
    by_id = api.get(f"/photos/{photo['id']}")
    assert by_id.data == data and "immutable" in by_id.headers["Cache-Control"]


def test_latest_is_by_capture_time(api, camera):
    new = upload(
        api, camera["id"], images.jpeg(seed=13), captured_at="2021-01-01T00:00:00Z"
    ).get_json()
    upload(api, camera["id"], images.jpeg(seed=14), captured_at="2019-01-01T00:00:00Z")
    r = api.get(f"/cameras/{camera['id']}/photos/latest")
    assert r.headers["X-Photo-Id"] == str(new["id"])
    newer = upload(
        api, camera["id"], images.jpeg(seed=15), captured_at="2022-01-01T00:00:00Z"
    ).get_json()
    assert api.get(f"/cameras/{camera['id']}/photos/latest").headers["X-Photo-Id"] == str(
        newer["id"]
    )


def test_thumbnails_are_made_once_and_kept(api, app, camera):
    upload(api, camera["id"], images.jpeg(seed=16))
    r1 = api.get(f"/cameras/{camera['id']}/photos/latest?max_side=32")
    assert r1.status_code == 200 and r1.mimetype == "image/jpeg"
    with Image.open(io.BytesIO(r1.data)) as img:
        assert max(img.size) == 32 and img.size == (32, 24)
    r2 = api.get(f"/cameras/{camera['id']}/photos/latest?max_side=32")
    assert r2.data == r1.data and r2.headers["ETag"] == r1.headers["ETag"]
    with app.app_context():
        assert db.session.scalar(select(func.count()).select_from(Thumbnail)) == 1
    big = api.get(f"/cameras/{camera['id']}/photos/latest?max_side=4096")
    assert big.headers["ETag"] != r1.headers["ETag"]  # no upscaling: the photo itself
    assert api.get(f"/cameras/{camera['id']}/photos/latest?max_side=3").status_code == 422
    thermal = upload(api, camera["id"], images.png16(seed=17)).get_json()
    r = api.get(f"/photos/{thermal['id']}?max_side=16")
    assert r.status_code == 200 and r.mimetype == "image/jpeg"


def test_history_since_until_cursor(api, camera):
    ids = []
    for i in range(5):
        p = upload(
            api, camera["id"], images.jpeg(seed=20 + i), captured_at=f"2020-01-0{i + 1}T00:00:00Z"
        ).get_json()
        ids.append(p["id"])
    page = api.get(f"/cameras/{camera['id']}/photos?limit=2").get_json()
    assert [p["id"] for p in page["items"]] == [ids[4], ids[3]]
    page2 = api.get(
        f"/cameras/{camera['id']}/photos?limit=2&cursor={page['next_cursor']}"
    ).get_json()
    assert [p["id"] for p in page2["items"]] == [ids[2], ids[1]]
    ranged = api.get(
        f"/cameras/{camera['id']}/photos?since=2020-01-02T00:00:00Z&until=2020-01-04T00:00:00Z"
    ).get_json()
    assert [p["id"] for p in ranged["items"]] == [ids[2], ids[1]]
    r = api.get(
        f"/cameras/{camera['id']}/photos?since=2020-01-04T00:00:00Z&until=2020-01-02T00:00:00Z"
    )
    assert r.status_code == 422
    r = api.get(f"/cameras/{camera['id']}/photos?cursor=nonsense")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "query.cursor"


def test_fast_path_answers_exactly_like_the_full_route(api, app, camera):
    """The latest-photo fast path (app/fastpath.py) and the Flask route give the same answer."""
    photo = upload(api, camera["id"], images.jpeg(seed=60)).get_json()
    path = f"/cameras/{camera['id']}/photos/latest"
    etag = f'"{photo["sha256"]}"'
    cases = [
        ("GET", {}),
        ("HEAD", {}),
        ("GET", {"If-None-Match": etag}),
        ("GET", {"If-None-Match": f'"x", {etag}'}),
        ("GET", {"If-None-Match": '"x"'}),
        ("GET", {"Range": "bytes=0-99"}),
        ("GET", {"Range": "bytes=-100"}),
        ("HEAD", {"Range": "bytes=10-"}),
        ("GET", {"Range": "bytes=10-", "If-None-Match": '"x"'}),
    ]

    def answers():
        out = []
        for method, headers in cases:
            r = api.request(method, path, role="viewer", headers=headers)
            kept = {k: v for k, v in r.headers.items() if k not in ("X-Request-ID", "Date")}
            out.append((r.status_code, kept, r.data))
        return out

    fast = answers()
    wsgi = app.wsgi_app
    assert type(wsgi).__name__ == "LatestPhotoFastPath"
    app.wsgi_app = wsgi.next  # the plain Flask app underneath
    try:
        slow = answers()
    finally:
        app.wsgi_app = wsgi
    for (fs, fh, fb), (ss, sh, sb) in zip(fast, slow, strict=True):
        assert fs == ss and fb == sb
        assert {k.lower(): v for k, v in fh.items()} == {k.lower(): v for k, v in sh.items()}
    assert [s for s, _, _ in fast] == [200, 200, 304, 304, 200, 206, 206, 206, 206]
    assert len(fast[5][2]) == 100 and fast[5][2] == fast[0][2][:100]
    assert fast[6][2] == fast[0][2][-100:]
    # What the fast path leaves to Flask still works: bad token, viewer-less role, no photo.
    assert api.get(path, role=None, headers={"Authorization": "Bearer nope"}).status_code == 401
    assert api.get(path, role="uploader").status_code == 403


def test_the_event_loops_metrics_are_summed_then_written_as_observed(
    api, app, camera, tokens, monkeypatch
):
    """app/gunicorn_worker.py's loop answers with `memory_only`: its request counts and
    durations are summed in memory (fastpath._defer) and written by `flush_metrics` into the
    same series, counts and histogram buckets as one observation each would."""
    import time as _time

    from app.fastpath import LATEST_RULE
    from services import metrics

    photo = upload(api, camera["id"], images.jpeg(seed=61)).get_json()
    etag = f'"{photo["sha256"]}"'
    path = f"/cameras/{camera['id']}/photos/latest"
    assert api.get(path, role="viewer", headers={"If-None-Match": etag}).status_code == 304
    fast = app.wsgi_app
    monkeypatch.setattr(fast.cache, "ttl_s", 60.0)  # the tests' app caches no token
    environ = {
        "REQUEST_METHOD": "GET",
        "PATH_INFO": "/api/v1" + path,
        "QUERY_STRING": "",
        "HTTP_AUTHORIZATION": f"Bearer {tokens['viewer']}",
        "HTTP_IF_NONE_MATCH": etag,
    }
    m = metrics.instruments()
    counter = m.requests.labels(LATEST_RULE, "GET", "304")
    histogram = m.request_seconds.labels(LATEST_RULE, "GET")

    def state():
        return (
            counter._value.get(),
            sum(b.get() for b in histogram._buckets),
            histogram._sum.get(),
        )

    fast.flush_metrics()
    before = state()
    answered, deadline = 0, _time.monotonic() + 10
    while answered < 5:  # from memory once the index has caught up with the upload's event
        assert _time.monotonic() < deadline, "the fast path never answered from memory"
        got = fast.respond(dict(environ), memory_only=True)
        if got is None:
            fast.respond(dict(environ))  # loads the index (observed at once: not memory_only)
            before = state()
            _time.sleep(0.05)
            continue
        assert got[0].startswith("304")
        answered += 1
    assert state() == before  # summed, not written yet
    fast.flush_metrics()
    count, in_buckets, total = state()
    assert count == pytest.approx(before[0] + 5)
    assert in_buckets == pytest.approx(before[1] + 5)
    assert 0 < total - before[2] < 5.0  # five durations, each well under a second
    fast.flush_metrics()  # nothing pending: nothing written twice
    assert state()[0] == pytest.approx(count)


def test_a_large_upload_leaves_no_open_temporary_file(api, app):
    """Werkzeug spools parts over 500 kB to a temporary file; nothing may leak it (pytest
    turns the ResourceWarning of a leaked file into an error). The body is encoded here,
    because werkzeug's test client leaks its own spooled file when it encodes one."""
    import gc

    from tests.support.multipart import multipart

    site = api.post("/sites", json={"name": "Big", "kind": "substation"}).get_json()
    asset = api.post(f"/sites/{site['id']}/assets", json={"name": "Q", "kind": "d"}).get_json()
    cam = api.post(
        f"/assets/{asset['id']}/cameras",
        json={"name": "C", "mode": "thermal", "width": 720, "height": 624},
    ).get_json()
    data = images.png16(720, 624, seed=80)
    assert len(data) > 600_000
    body, ctype = multipart([("file", (data, "t.png"))])
    r = api.post(f"/cameras/{cam['id']}/photos", data=body, content_type=ctype, role="uploader")
    assert r.status_code == 201, r.get_json()
    gc.collect()
