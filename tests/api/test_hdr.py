"""HDR bracket upload: brackets kept, merged 8- and 16-bit photos, the response curve kept."""

from __future__ import annotations

import pytest

from tests.support.hdr import EXPOSURES, brackets, encode
from tests.support.multipart import multipart

PROBLEM = "application/problem+json"


@pytest.fixture
def camera(api):
    site = api.post("/sites", json={"name": "S", "kind": "tunnel"}).get_json()
    asset = api.post(f"/sites/{site['id']}/assets", json={"name": "T", "kind": "tunnel"}).get_json()
    return api.post(
        f"/assets/{asset['id']}/cameras",
        json={"name": "A7Rii-1", "mode": "color", "width": 240, "height": 180},
    ).get_json()


def post(api, camera_id, files, exposures, role="uploader", **form):
    fields: list = [("file", (b, f"b{i}.png")) for i, b in enumerate(files)]
    if isinstance(exposures, list):
        fields += [("exposure_s", e) for e in exposures]
    elif exposures is not None:
        fields.append(("exposure_s", exposures))
    fields += list(form.items())
    body, ctype = multipart(fields)
    return api.post(f"/cameras/{camera_id}/hdr", data=body, content_type=ctype, role=role)


def _files(**kw):
    return [encode(im) for im in brackets(width=240, height=180, **kw)[1]]


def test_debevec_merge_keeps_brackets_and_the_response(api, camera):
    files = _files(shift=(2, 1))
    r = post(api, camera["id"], files, ",".join(str(t) for t in EXPOSURES))
    assert r.status_code == 201, r.get_json()
    out = r.get_json()
    assert out["method"] == "debevec" and out["response_calibrated"] is True
    assert [b["exposure_s"] for b in out["brackets"]] == list(EXPOSURES)
    assert out["brackets"][0]["shift_px"] == [-2, -1]
    assert out["photo"]["bit_depth"] == 8 and out["photo_16bit"]["bit_depth"] == 16
    assert out["stats"]["dynamic_range_stops"] > 8
    for b in out["brackets"]:
        meta = api.get(f"/photos/{b['photo_id']}/meta", role="viewer").get_json()
        assert meta["exposure_s"] == b["exposure_s"]
    latest = api.get(f"/cameras/{camera['id']}/photos/latest", role="viewer")
    assert latest.headers["X-Photo-Id"] == str(out["photo"]["id"])
    # the second set reuses the stored curve; exposures as repeated fields, in any order
    again = post(api, camera["id"], _files(seed=5), [str(t) for t in reversed(EXPOSURES)])
    assert again.status_code == 201, again.get_json()
    assert again.get_json()["response_calibrated"] is False
    assert again.get_json()["exposures_s"] == list(EXPOSURES)


def test_mertens_and_sixteen_bit(api, camera):
    r = post(api, camera["id"], _files(), "0.005 0.02 0.08", method="mertens")
    assert r.status_code == 201 and r.get_json()["method"] == "mertens"
    r = post(api, camera["id"], _files(bits=16), "0.005,0.02,0.08")
    assert r.status_code == 201, r.get_json()


def test_bad_inputs(api, camera):
    files = _files()
    cases = [
        (files, "0.01,abc", "exposure_s"),
        (files, "0.01,0.02", "exposure_s"),
        (files, "0.01,0.01,0.02", "exposure_s"),
        (files[:1], "0.01", "file"),
        (files, None, "exposure_s"),
        (files[:2] + [b"garbage"], "0.01,0.02,0.04", "file"),
    ]
    for f, ex, field in cases:
        r = post(api, camera["id"], f, ex)
        assert r.status_code == 422, (ex, r.get_json())
        assert r.mimetype == PROBLEM and field in [e["field"] for e in r.get_json()["errors"]]
    small = [encode(im) for im in brackets(width=96, height=64)[1]]
    r = post(api, camera["id"], small, "0.01,0.02,0.04")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "file"
    assert post(api, 9999, files, "0.01,0.02,0.04").status_code == 404
    assert post(api, camera["id"], files, "0.01,0.02,0.04", role="viewer").status_code == 403
    r = post(api, camera["id"], files, "0.01,0.02,0.04", method="durand")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "method"
