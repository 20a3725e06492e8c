"""Issue 12 items 2, 3, 10, 14 and issue 13 item 4 for the documents parsed inside the
annotation, BCF, site-model and control-point services: each reproducer was a 500, an
`Infinity` in an answer, an external fetch or a flaky "unchanged"; each now asserts the
4xx naming the field (and that nothing was written), or the finite answer."""

from __future__ import annotations

import io
import json
import math
import re
import struct
import uuid
import zipfile
from typing import Any

import numpy as np
import pytest
import trimesh

from tests.support.multipart import multipart

PROBLEM = "application/problem+json"


# --------------------------------------------------------------------------- helpers


def strict_json(text: str) -> Any:
    """What a browser's JSON.parse accepts: no NaN, no Infinity."""

    def refuse(name: str) -> Any:
        raise AssertionError(f"{name} in a JSON answer")

    return json.loads(text, parse_constant=refuse)


def assert_problem(r: Any, status: int, field: str, *words: str) -> dict[str, Any]:
    assert r.status_code == status, (r.status_code, r.get_data(as_text=True)[:500])
    assert r.mimetype == PROBLEM
    body = strict_json(r.get_data(as_text=True))
    fields = [e["field"] for e in body.get("errors", [])]
    assert field in fields, body
    for word in words:
        assert word in body["detail"], body
    return body


def new_site(api: Any) -> int:
    r = api.post("/sites", json={"name": f"Yard {uuid.uuid4().hex[:6]}", "kind": "substation"})
    assert r.status_code == 201, r.get_json()
    return r.get_json()["id"]


def upload_model(api: Any, site_id: int, data: bytes, filename: str) -> Any:
    body, ctype = multipart([("file", (data, filename))])
    return api.put(f"/sites/{site_id}/model", data=body, content_type=ctype, role="operator")


def import_bcf(api: Any, site_id: int, data: bytes) -> Any:
    body, ctype = multipart([("file", (data, "a.bcfzip"))])
    return api.post(
        f"/sites/{site_id}/annotations/import", data=body, content_type=ctype, role="operator"
    )


def annotations(api: Any, site_id: int) -> list[dict[str, Any]]:
    r = api.get(f"/sites/{site_id}/annotations?frame=wcs", role="viewer")
    assert r.status_code == 200
    return strict_json(r.get_data(as_text=True))["items"]


def markup(guid: str, *, title: str = "crack", author: str = "ana", date: str | None = None):
    return (
        '<?xml version="1.0" encoding="utf-8"?><Markup>'
        f'<Topic Guid="{guid}" TopicType="Anomaly" TopicStatus="Open">'
        f"<Title>{title}</Title><CreationDate>{date or '2026-01-02T03:04:05Z'}</CreationDate>"
        f"<CreationAuthor>{author}</CreationAuthor></Topic></Markup>"
    ).encode()


def bcf_zip(members: dict[str, bytes], compression: int = zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression) as z:
        z.writestr("bcf.version", '<Version VersionId="3.0"/>')
        for name, data in members.items():
            z.writestr(name, data)
    return buf.getvalue()


def one_topic(sidecar: bytes | None = None, **markup_kw: str) -> tuple[str, dict[str, bytes]]:
    guid = str(uuid.uuid4())
    members = {f"{guid}/markup.bcf": markup(guid, **markup_kw)}
    side = b'{"world": [1.0, 2.0, 3.0]}' if sidecar is None else sidecar
    members[f"{guid}/avreg-annotation.json"] = side
    return guid, members


def glb(doc: dict[str, Any], binary: bytes = b"") -> bytes:
    """A GLB container around `doc` (and an optional BIN chunk), by the glTF 2.0 layout."""
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    chunks = struct.pack("<II", len(js), 0x4E4F534A) + js
    if binary:
        binary += b"\0" * (-len(binary) % 4)
        chunks += struct.pack("<II", len(binary), 0x004E4942) + binary
    return b"glTF" + struct.pack("<II", 2, 12 + len(chunks)) + chunks


def triangle_gltf(uri: str) -> dict[str, Any]:
    """One triangle whose vertex buffer lives at `uri`."""
    return {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": 5126,
                "count": 3,
                "type": "VEC3",
                "min": [0, 0, 0],
                "max": [1, 1, 0],
            }
        ],
        "bufferViews": [{"buffer": 0, "byteLength": 36}],
        "buffers": [{"byteLength": 36, "uri": uri}],
    }


TRIANGLE = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype="<f4").tobytes()


# --------------------------------------------------------------------------- item 2


def test_a_gltf_nested_a_thousand_deep_is_a_422_not_a_recursion_error(api):
    site_id = new_site(api)
    deep = b'{"asset": {"version": "2.0"}, "extras": ' + b"[" * 1000 + b"]" * 1000 + b"}"
    body = assert_problem(upload_model(api, site_id, deep, "deep.gltf"), 422, "file", "nested")
    assert "1001 levels" in body["detail"]
    # a GLB's JSON chunk is held to the same bound
    deep_glb = glb({"asset": {"version": "2.0"}, "extras": json.loads("[" * 90 + "]" * 90)})
    assert_problem(upload_model(api, site_id, deep_glb, "deep.glb"), 422, "file", "nested")
    assert api.get(f"/sites/{site_id}/model/meta").status_code == 404  # nothing stored


def test_non_finite_numbers_in_a_gltf_are_refused(api):
    site_id = new_site(api)
    doc = json.dumps(triangle_gltf("data:application/octet-stream;base64,AAAA"))
    bad = doc.replace('"max": [1, 1, 0]', '"max": [1e999, 1, 0]').encode()
    assert_problem(upload_model(api, site_id, bad, "inf.gltf"), 422, "file", "finite")


# --------------------------------------------------------------------------- item 3


def test_a_sidecar_distance_of_1e999_is_a_422_naming_it_and_nothing_is_imported(api):
    site_id = new_site(api)
    _, members = one_topic(b'{"world": [1, 2, 3], "distance": 1e999}')
    body = assert_problem(import_bcf(api, site_id, bcf_zip(members)), 422, "file", "distance")
    assert "avreg-annotation.json" in body["detail"]
    assert annotations(api, site_id) == []


@pytest.mark.parametrize(
    ("sidecar", "word"),
    [
        (b'{"world": [1, 2, 3], "distance": ' + b"1" + b"0" * 400 + b"}", "digits"),  # item 10
        (b'{"world": [1, 2, 3], "distance": NaN}', "distance"),
        (b'{"world": [1e300, 2, 3]}', "world[0]"),
        (b'{"world": [1, 2, 3], "normal": [0, 0, 0]}', "normal"),
        (b'{"world": [1, 2, 3], "pixel": [1e999, 3]}', "pixel[0]"),
        (b'{"world": [1, 2, 3], "surface_detail": {"u": -1e999}}', "surface_detail.u"),
        (b'{"world": [1, 2, 3], "surface_detail": {"a": {"b": 1}}}', "surface_detail.a"),
        (b'{"world": [1, 2, 3], "camera_id": true}', "camera_id"),
        (b'{"world": ' + b"[" * 70 + b"]" * 70 + b"}", "nested"),
    ],
)
def test_sidecar_values_are_checked_key_by_key(api, sidecar, word):
    site_id = new_site(api)
    _, members = one_topic(sidecar)
    assert_problem(import_bcf(api, site_id, bcf_zip(members)), 422, "file", word)
    assert annotations(api, site_id) == []


def test_control_point_report_stays_finite_for_large_finite_inputs(api):
    site_id = new_site(api)
    url = f"/sites/{site_id}/control-points/report"
    points = [
        {
            "label": "A",
            "model": {"x": 1e200, "y": 1e200, "z": 0},
            "reference": {"x": -1e200, "y": 0, "z": 0},
            "image_error_px": 1e200,
            "n_images": 3,
        },
        {
            "label": "B",
            "model": {"x": 1e300, "y": 0, "z": 0},
            "reference": {"x": 0, "y": 0, "z": 0},
        },
    ]
    r = api.post(url, json={"points": points}, role="viewer")
    assert r.status_code == 200, r.get_json()
    table = strict_json(r.get_data(as_text=True))  # was "Infinity" for every RMS
    a = table["points"][0]
    assert a["x_error_m"] == pytest.approx(2e200, rel=1e-12)
    assert a["total_m"] == pytest.approx(math.sqrt(5) * 1e200, rel=1e-12)
    assert table["rms"]["x_error_m"] == pytest.approx(1e300 / math.sqrt(2), rel=1e-12)
    assert table["rms"]["image_error_px"] == pytest.approx(1e200, rel=1e-12)
    assert table["mean"]["x_error_m"] == pytest.approx(5e299, rel=1e-12)
    csv_text = api.post(url + "?format=csv", json={"points": points}, role="viewer").get_data(
        as_text=True
    )
    assert "inf" not in csv_text.lower() and "nan" not in csv_text.lower()
    # an error no float64 can hold is refused, naming the point
    over = [
        {
            "label": "C",
            "model": {"x": 1.7e308, "y": 0, "z": 0},
            "reference": {"x": -1.7e308, "y": 0, "z": 0},
        }
    ]
    body = assert_problem(api.post(url, json={"points": over}, role="viewer"), 422, "points.0")
    assert "'C'" in body["detail"]


# --------------------------------------------------------------------------- item 10


def _corrupt(archive: bytes, payload: bytes) -> bytes:
    i = archive.index(payload)
    flipped = bytes(b ^ 0x20 for b in payload)
    return archive[:i] + flipped + archive[i + len(payload) :]


@pytest.mark.parametrize("damage", ["bad_crc", "corrupt_deflate", "truncated"])
def test_a_damaged_bcf_member_is_a_422_naming_it(api, damage):
    site_id = new_site(api)
    guid, members = one_topic()
    name = f"{guid}/markup.bcf"
    if damage == "bad_crc":  # was BadZipFile → 500
        archive = _corrupt(bcf_zip(members, zipfile.ZIP_STORED), b"<Title>crack</Title>")
    elif damage == "corrupt_deflate":  # was zlib.error → 500
        archive = bcf_zip(members)
        with zipfile.ZipFile(io.BytesIO(archive)) as z:
            info = z.getinfo(name)
        start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
        archive = archive[:start] + b"\xff" * 8 + archive[start + 8 :]
    else:  # an upload cut short
        archive = bcf_zip(members)[:-40]
    body = assert_problem(import_bcf(api, site_id, archive), 422, "file")
    expected = "not a BCF zip" if damage == "truncated" else name
    assert expected in body["detail"], body
    assert annotations(api, site_id) == []


def test_a_nul_in_a_label_is_a_422_on_every_backend(api):
    site_id = new_site(api)
    body = {"label": "crack\u0000", "frame": "wcs", "position": {"x": 1, "y": 2, "z": 3}}
    assert_problem(
        api.post(f"/sites/{site_id}/annotations", json=body, role="operator"), 422, "label"
    )
    # a control character XML cannot carry would make the BCF export unreadable
    bell = {**body, "label": "crack\u0007"}
    r = api.post(f"/sites/{site_id}/annotations", json=bell, role="operator")
    assert_problem(r, 422, "label", "U+0007")
    # and inside a BCF sidecar, which no request-body guard sees
    side = b'{"world": [1, 2, 3], "surface_detail": {"source": "a\\u0000b"}}'
    _, members = one_topic(side)
    assert_problem(import_bcf(api, site_id, bcf_zip(members)), 422, "file", "NUL")
    assert annotations(api, site_id) == []


@pytest.mark.parametrize(
    ("markup_kw", "element"),
    [
        ({"author": "a" * 121}, "Topic/CreationAuthor"),
        ({"title": "t" * 201}, "Topic/Title"),
        ({"date": "0001-01-01T00:00:00+05:00"}, "Topic/CreationDate"),
        ({"date": "9999-12-31T23:59:59-05:00"}, "Topic/CreationDate"),
        ({"date": "yesterday"}, "Topic/CreationDate"),
    ],
)
def test_bcf_strings_and_dates_the_columns_cannot_hold_are_a_422_naming_the_element(
    api, markup_kw, element
):
    site_id = new_site(api)
    _, members = one_topic(**markup_kw)
    assert_problem(import_bcf(api, site_id, bcf_zip(members)), 422, "file", element)
    assert annotations(api, site_id) == []


def test_a_120_character_author_and_a_200_character_title_still_import(api):
    site_id = new_site(api)
    _, members = one_topic(author="a" * 120, title="t" * 200)
    r = import_bcf(api, site_id, bcf_zip(members))
    assert r.status_code == 200, r.get_json()
    (a,) = annotations(api, site_id)
    assert a["label"] == "t" * 200 and a["created_by"] == "a" * 120


def test_a_non_finite_viewpoint_number_is_a_422_naming_the_element(api):
    site_id = new_site(api)
    guid, members = one_topic()
    vguid = str(uuid.uuid4())
    members[f"{guid}/markup.bcf"] = markup(guid).replace(
        b"</Topic>",
        f"<Viewpoints><ViewPoint Guid='{vguid}'><Viewpoint>{vguid}.bcfv</Viewpoint>"
        "</ViewPoint></Viewpoints></Topic>".encode(),
    )
    members[f"{guid}/{vguid}.bcfv"] = (
        f'<VisualizationInfo Guid="{vguid}"><PerspectiveCamera>'
        "<CameraViewPoint><X>1e999</X><Y>0</Y><Z>0</Z></CameraViewPoint>"
        "<CameraDirection><X>1</X><Y>0</Y><Z>0</Z></CameraDirection>"
        "<CameraUpVector><X>0</X><Y>0</Y><Z>1</Z></CameraUpVector>"
        "<FieldOfView>60</FieldOfView></PerspectiveCamera></VisualizationInfo>"
    ).encode()
    assert_problem(import_bcf(api, site_id, bcf_zip(members)), 422, "file", "CameraViewPoint/X")


# --------------------------------------------------------------------------- item 14


@pytest.mark.parametrize(
    ("kind", "uri"),
    [
        ("glb", "https://attacker.invalid/track.bin"),
        ("glb", "buffer.bin"),
        ("gltf", "//attacker.invalid/x.bin"),
        ("gltf", "file:///etc/passwd"),
    ],
)
def test_a_model_with_an_external_buffer_uri_is_refused_naming_its_path(api, kind, uri):
    site_id = new_site(api)
    doc = triangle_gltf(uri)
    data = glb(doc, TRIANGLE) if kind == "glb" else json.dumps(doc).encode()
    body = assert_problem(
        upload_model(api, site_id, data, f"m.{kind}"), 422, "file", "buffers[0].uri"
    )
    assert "external" in body["detail"]
    assert api.get(f"/sites/{site_id}/model/meta").status_code == 404


def test_an_external_image_uri_in_a_glb_is_refused_and_embedded_models_still_load(api):
    site_id = new_site(api)
    doc = triangle_gltf("x")
    del doc["buffers"][0]["uri"]  # the GLB's BIN chunk
    ok = glb(doc, TRIANGLE)
    r = upload_model(api, site_id, ok, "ok.glb")
    assert r.status_code == 200, r.get_json()
    assert r.get_json()["n_faces"] == 1
    doc["images"] = [{"uri": "data:image/png;base64,AAAA"}, {"uri": "https://cdn.invalid/a.png"}]
    doc["extras"] = {"uri": "https://docs.invalid/manual"}  # application data: not fetched
    assert_problem(
        upload_model(api, site_id, glb(doc, TRIANGLE), "m.glb"), 422, "file", "images[1].uri"
    )
    # a trimesh-written GLB (buffers in the BIN chunk) is accepted as before
    box = trimesh.creation.box().export(file_type="glb")
    assert upload_model(api, site_id, box, "box.glb").status_code == 200


# --------------------------------------------------------------------------- issue 13 item 4


def _next_digit(value: float) -> float:
    """`value` moved in its last (16th–17th significant) digit."""
    return float(np.nextafter(value, math.inf))


def test_bcf_round_trip_is_unchanged_when_a_viewpoint_differs_in_the_16th_digit(api):
    site_id = new_site(api)
    body = {
        "label": "crack",
        "frame": "wcs",
        "position": {"x": 4.0, "y": 2.0, "z": 1.5},
        "viewpoint": {
            "position": {"x": 0.1, "y": -7.3, "z": 1.7},
            "direction": {"x": 0.4, "y": 0.9, "z": -0.19},
            "up": {"x": 0.0, "y": 0.2, "z": 1.0},
            "vertical_fov_deg": 48.5,
        },
    }
    r = api.post(f"/sites/{site_id}/annotations", json=body, role="operator")
    assert r.status_code == 201, r.get_json()
    stored = annotations(api, site_id)[0]
    archive = api.get(f"/sites/{site_id}/annotations/export.bcf", role="viewer").get_data()

    def rewrite(tag: str, shift) -> bytes:
        src = zipfile.ZipFile(io.BytesIO(archive))
        out = io.BytesIO()
        with zipfile.ZipFile(out, "w") as z:
            for info in src.infolist():
                data = src.read(info)
                if info.filename.endswith(".bcfv"):
                    text = data.decode()
                    block = re.search(f"<{tag}>.*?</{tag}>", text, re.S).group()
                    z_value = re.search(r"<Z>(.*?)</Z>", block).group(1)
                    new_block = block.replace(
                        f"<Z>{z_value}</Z>", f"<Z>{shift(float(z_value))!r}</Z>"
                    )
                    data = text.replace(block, new_block).encode()
                z.writestr(info, data)
        return out.getvalue()

    for tag in ("CameraUpVector", "CameraDirection", "CameraViewPoint"):
        r = import_bcf(api, site_id, rewrite(tag, _next_digit))
        assert r.status_code == 200, r.get_json()
        assert len(r.get_json()["unchanged"]) == 1 and r.get_json()["updated"] == [], tag
    after = annotations(api, site_id)[0]
    assert after["viewpoint"] == stored["viewpoint"]  # the row was left exactly as it was
    assert after["world"] == stored["world"]
    history = api.get(f"/annotations/{stored['id']}/history", role="viewer").get_json()["items"]
    assert [h["action"] for h in history] == ["created"]
    # a real change (1 µm of up-vector component) is still an update
    r = import_bcf(api, site_id, rewrite("CameraUpVector", lambda v: v + 1e-6))
    assert r.get_json()["updated"] == [stored["id"]]


@pytest.mark.parametrize("encoding", ["utf-8", "utf-16"])
def test_a_doctype_is_refused_in_any_encoding(api, encoding):
    """The byte test for `<!DOCTYPE` cannot see one written in UTF-16; the parser can."""
    site_id = new_site(api)
    guid, members = one_topic()
    text = markup(guid).decode().replace("<Title>crack</Title>", "<Title>&x;</Title>")
    text = text.replace(
        '<?xml version="1.0" encoding="utf-8"?>',
        f'<?xml version="1.0" encoding="{encoding}"?><!DOCTYPE Markup [<!ENTITY x "boom">]>',
    )
    members[f"{guid}/markup.bcf"] = text.encode(encoding)
    assert_problem(import_bcf(api, site_id, bcf_zip(members)), 422, "file", "DTD")
    assert annotations(api, site_id) == []


def test_a_3d_pin_or_viewpoint_beyond_1e9_m_is_a_422_naming_it(api):
    """A finite 1e300 m pin made `distance` (its norm to the viewpoint) infinite."""
    site_id = new_site(api)
    url = f"/sites/{site_id}/annotations"
    view = {
        "position": {"x": 0, "y": 0, "z": 0},
        "direction": {"x": 1e300, "y": 1e300, "z": 0},  # huge but a fine direction
        "up": {"x": 0, "y": 0, "z": 1},
        "vertical_fov_deg": 60,
    }
    far = {"label": "x", "frame": "wcs", "position": {"x": 1e300, "y": 0, "z": 0}}
    assert_problem(api.post(url, json={**far, "viewpoint": view}, role="operator"), 422, "position")
    far_view = {**view, "position": {"x": 0, "y": -2e9, "z": 0}}
    body = {"label": "x", "frame": "unity", "position": {"x": 1, "y": 2, "z": 3}}
    r = api.post(url, json={**body, "viewpoint": far_view}, role="operator")
    assert_problem(r, 422, "viewpoint.position")
    r = api.post(url, json={**body, "frame": "wcs", "viewpoint": view}, role="operator")
    assert r.status_code == 201, r.get_json()
    a = strict_json(r.get_data(as_text=True))
    assert a["viewpoint"]["direction"]["x"] == pytest.approx(math.sqrt(0.5), abs=1e-15)
    assert a["distance"] == pytest.approx(math.sqrt(14), abs=1e-12)
    assert len(annotations(api, site_id)) == 1
