"""Rig capture photos over the API (issue 16): one per rig camera, validated, replaceable,
served back byte for byte and read as images by the services."""

from __future__ import annotations

import hashlib

import numpy as np

from services.inspection.capture_photos import capture_images
from services.inspection.rig_render import encode_png
from tests.support.rig_captures import registered_captures, upload_photo

PROBLEM = "application/problem+json"


def test_upload_list_serve_and_read_back(api, app):
    rig, (capture,), (render,) = registered_captures(api, width=96, height=64)
    cid = capture["id"]
    out = api.get(f"/rig-captures/{cid}", role="viewer").get_json()
    assert [p["camera_index"] for p in out["photos"]] == list(range(7))
    first = out["photos"][0]
    assert (first["width"], first["height"]) == (96, 64)
    assert abs(first["exposure"] - render.exposures[0]) < 1e-9
    png = encode_png(render.images[3])
    r = api.get(f"/rig-captures/{cid}/photos/3", role="viewer")
    assert r.status_code == 200 and r.data == png and r.mimetype == "image/png"
    assert r.headers["ETag"].strip('"') == hashlib.sha256(png).hexdigest()
    r = api.get(
        f"/rig-captures/{cid}/photos/3",
        role="viewer",
        headers={"If-None-Match": r.headers["ETag"]},
    )
    assert r.status_code == 304
    # the same bytes again: 200, nothing new; other bytes replace the photo
    assert upload_photo(api, cid, 3, png).status_code == 200
    other = encode_png(render.images[3][::-1].copy())
    r = upload_photo(api, cid, 3, other)
    assert r.status_code == 200 and r.get_json()["sha256"] == hashlib.sha256(other).hexdigest()
    assert api.get(f"/rig-captures/{cid}/photos/3", role="viewer").data == other
    with app.app_context():
        from app.extensions import db, storage

        images = capture_images(db.session, storage(), cid)
    assert len(images) == 7 and images[0].shape == (64, 96, 3)
    assert np.array_equal(images[0], render.images[0])  # PNG is lossless
    assert np.array_equal(images[3], render.images[3][::-1])


def test_bad_uploads(api, app):
    rig, (capture,), (render,) = registered_captures(api, width=96, height=64, photos=False)
    cid = capture["id"]
    png = encode_png(render.images[0])
    cases = [
        (cid, 0, encode_png(render.images[0][:32]), {}, 422, "file"),  # wrong size
        (cid, 0, b"not an image", {}, 422, "file"),
        (cid, 0, png[: len(png) // 2], {}, 422, "file"),  # truncated
        (cid, 0, png, {"exposure": "-1"}, 422, "exposure"),
        (cid, 0, png, {"exposure": "nan"}, 422, "exposure"),
        (cid, 7, png, {}, 404, None),  # the rig has cameras 0…6
        (cid + 999, 0, png, {}, 404, None),
    ]
    for capture_id, index, data, form, status, field in cases:
        r = upload_photo(api, capture_id, index, data, **form)
        assert r.status_code == status, (index, form, r.get_json())
        assert r.mimetype == PROBLEM
        if field:
            assert field in {e["field"].split(".")[0] for e in r.get_json().get("errors", [])} or (
                field in r.get_json()["detail"]
            ), r.get_json()
    assert upload_photo(api, cid, 0, png, role="viewer").status_code == 403
    assert api.get(f"/rig-captures/{cid}", role="viewer").get_json()["photos"] == []
    assert api.get(f"/rig-captures/{cid}/photos/0", role="viewer").status_code == 404
    with app.app_context():
        from app.extensions import db, storage

        assert not list(storage().keys(f"rig-captures/{cid}/"))  # nothing half-written
        try:
            capture_images(db.session, storage(), cid)
        except Exception as exc:  # noqa: BLE001
            assert getattr(exc, "field", None) == "photos"
        else:
            raise AssertionError("capture_images must refuse a capture without photos")


def test_oversized_photo_is_refused(api, app):
    rig, (capture,), (render,) = registered_captures(api, width=96, height=64, photos=False)
    app.config["PHOTO_MAX_BYTES"] = 1000
    r = upload_photo(api, capture["id"], 0, encode_png(render.images[0]))
    assert r.status_code == 413 and r.mimetype == PROBLEM
