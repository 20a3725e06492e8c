"""Annotations through the API, on a scene whose 3D truth is known: a camera registered by
the calibrate API from synthetic keypoints, a GLB model, pixels of known points marked."""

from __future__ import annotations

import csv
import io
import json
import zipfile

import numpy as np
import pytest
import trimesh

from services.geometry.frames import AxisMapping, unity_from_world
from tests.support.annotation_scene import MarkScene, build_scene
from tests.support.api_setup import camera_with_keypoints
from tests.support.multipart import multipart

PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def scene() -> MarkScene:
    return build_scene(seed=1, noise_px=0.3)


def make_site(api, scene: MarkScene, *, name="Yard", calibrate=True):
    site, _, cam = camera_with_keypoints(
        api,
        scene.keypoint_names,
        scene.keypoints_world,
        scene.keypoints_image,
        scene.width,
        scene.height,
        site={"name": name, "kind": "substation"},
        asset={"name": "Cabinet", "kind": "cabinet"},
    )
    if calibrate:
        r = api.post(f"/cameras/{cam['id']}/calibrate", json={}, role="operator")
        assert r.status_code == 201, r.get_json()
    return site, cam


def upload_model(api, site_id: int, data: bytes, filename="site.glb"):
    body, ctype = multipart([("file", (data, filename))])
    return api.put(f"/sites/{site_id}/model", data=body, content_type=ctype, role="operator")


def mark(api, cam_id: int, x: float, y: float, *, frame="wcs", **extra):
    body = {"x": x, "y": y, "label": "crack", **extra}
    return api.post(f"/cameras/{cam_id}/annotations?frame={frame}", json=body, role="operator")


def _mark_truth(api, scene: MarkScene) -> np.ndarray:
    site, cam = make_site(api, scene)
    r = upload_model(api, site["id"], scene.glb)
    assert r.status_code == 200, r.get_json()
    meta = r.get_json()
    assert meta["format"] == "glb" and meta["frame"] == "gltf" and meta["n_faces"] == 14
    assert meta["bounds_wcs"]["max"]["z"] == pytest.approx(3.0)
    errors = []
    for X, q, on in zip(scene.truth_world, scene.truth_image, scene.truth_on, strict=True):
        r = mark(api, cam["id"], float(q[0]), float(q[1]), severity="high", note=on)
        assert r.status_code == 201, r.get_json()
        a = r.get_json()
        assert a["surface"] == "mesh" and a["frame"] == "wcs"
        world = np.array([a["world"][k] for k in "xyz"])
        errors.append(np.linalg.norm(world - X))
        assert a["distance"] == pytest.approx(np.linalg.norm(world - scene.eye), abs=0.05)
        assert 8 < a["distance"] < 11
    assert len(errors) >= 20
    return np.array(errors)


def test_marked_pixels_land_within_a_centimetre_at_ten_metres(api):
    """With exact keypoints the registration is exact and so is the pin (the ray cast adds
    nothing); the issue's bound is 1 cm at 10 m."""
    errors = _mark_truth(api, build_scene(seed=2, noise_px=0.0))
    assert errors.max() < 1e-4, errors  # 0.1 mm, far inside 1 cm


def test_with_noisy_keypoints_the_pin_error_is_the_registrations(api, scene):
    # 0.3 px keypoint noise: the pose and f carry the error; grazing surfaces magnify it
    # (bench/annotations.py: median 2 mm, max 17 mm over 3 seeds at 10 m).
    errors = _mark_truth(api, scene)
    assert np.median(errors) < 0.005 and errors.max() < 0.03, errors


def test_answer_in_unity_and_gltf_frames_and_the_real_viewpoint(api, scene):
    site, cam = make_site(api, scene)
    assert upload_model(api, site["id"], scene.glb).status_code == 200
    q = scene.truth_image[0]
    a = mark(api, cam["id"], float(q[0]), float(q[1]), frame="unity").get_json()
    world = np.array([a["world"][k] for k in "xyz"])
    assert a["axis_mapping"].startswith("unity = (x, z, y)")
    assert np.allclose(
        [a["position"][k] for k in "xyz"], unity_from_world(world, AxisMapping.DEFAULT)
    )
    g = api.get(f"/annotations/{a['id']}?frame=gltf", role="viewer").get_json()
    assert np.allclose([g["position"][k] for k in "xyz"], [world[0], world[2], -world[1]])
    # The viewpoint is the photo's registered pose, the same the registration serves.
    reg = api.get(f"/cameras/{cam['id']}/registration?frame=unity", role="viewer").get_json()
    vp = a["viewpoint"]
    assert vp["position"] == pytest.approx(reg["camera"]["position"])
    assert vp["rotation"] == pytest.approx(reg["camera"]["rotation"])
    assert vp["vertical_fov_deg"] == pytest.approx(reg["camera"]["vertical_fov_deg"])
    assert vp["aspect_ratio"] == pytest.approx(scene.width / scene.height, rel=1e-6)
    w = api.get(f"/annotations/{a['id']}?frame=wcs", role="viewer").get_json()
    eye = scene.eye
    assert np.allclose([w["viewpoint"]["position"][k] for k in "xyz"], eye, atol=0.02)
    optical_axis = scene.R_cam_from_world[2]
    assert np.allclose([w["viewpoint"]["direction"][k] for k in "xyz"], optical_axis, atol=1e-3)


def test_without_a_model_the_overlay_plane_is_hit(api, scene):
    site, cam = make_site(api, scene)
    r = mark(api, cam["id"], 640.0, 512.0)
    assert r.status_code == 201
    a = r.get_json()
    assert a["surface"] == "overlay"
    reg = api.get(f"/cameras/{cam['id']}/registration?frame=wcs", role="viewer").get_json()
    assert a["distance"] == pytest.approx(reg["overlay"]["distance"], rel=1e-6)
    assert a["world"] == pytest.approx(reg["overlay"]["position"])  # the image centre
    r = mark(api, cam["id"], 640.0, 512.0, surface="mesh")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "surface"


def test_bad_input_is_a_clear_problem(api, scene):
    site, cam = make_site(api, scene)
    r = mark(api, cam["id"], scene.width + 0.5, 10.0)
    assert r.status_code == 422 and r.content_type == PROBLEM
    assert r.get_json()["errors"][0]["field"] == "x"
    r = mark(api, cam["id"], 10.0, -1.0)
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "y"
    # A pixel of the sky: the model is there but the ray misses it; forced to the mesh.
    assert upload_model(api, site["id"], scene.glb).status_code == 200
    r = mark(api, cam["id"], 640.0, 2.0, surface="mesh")
    assert r.status_code == 422, r.get_json()
    problem = r.get_json()
    assert problem["errors"][0]["field"] == "surface" and "hits no surface" in problem["detail"]
    # Not registered.
    _, cam2 = make_site(api, scene, name="Other", calibrate=False)
    r = mark(api, cam2["id"], 10.0, 10.0)
    assert r.status_code == 409 and r.get_json()["errors"][0]["field"] == "camera_id"
    assert mark(api, 999_999, 1.0, 1.0).status_code == 404
    # Viewers read, operators write.
    r = api.post(
        f"/cameras/{cam['id']}/annotations", json={"x": 1, "y": 1, "label": "a"}, role="viewer"
    )
    assert r.status_code == 403
    r = api.post(f"/cameras/{cam['id']}/annotations", json={"x": 1, "y": 1}, role="operator")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "label"
    # Broken models.
    r = upload_model(api, site["id"], b"glTF\x02\x00\x00\x00garbage")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "file"
    external = json.dumps(
        {"asset": {"version": "2.0"}, "buffers": [{"uri": "mesh.bin", "byteLength": 4}]}
    ).encode()
    r = upload_model(api, site["id"], external, "m.gltf")
    assert r.status_code == 422 and "external" in r.get_json()["detail"]


def test_model_bytes_are_served_as_uploaded_with_an_etag(api, scene):
    site, _ = make_site(api, scene)
    assert api.get(f"/sites/{site['id']}/model", role="viewer").status_code == 404
    # glTF with embedded buffers is accepted too.
    gltf_mesh = trimesh.load_scene(io.BytesIO(scene.glb), file_type="glb")
    gltf = trimesh.exchange.gltf.export_gltf(gltf_mesh, embed_buffers=True)["model.gltf"]
    assert upload_model(api, site["id"], gltf, "m.gltf").get_json()["format"] == "gltf"
    assert upload_model(api, site["id"], scene.glb).status_code == 200
    r = api.get(f"/sites/{site['id']}/model", role="viewer")
    assert r.status_code == 200 and r.data == scene.glb
    assert r.content_type == "model/gltf-binary"
    etag = r.headers["ETag"]
    again = api.get(f"/sites/{site['id']}/model", role="viewer", headers={"If-None-Match": etag})
    assert again.status_code == 304
    meta = api.get(f"/sites/{site['id']}/model/meta", role="viewer").get_json()
    assert meta["bytes"] == len(scene.glb)


def test_place_in_3d_with_a_viewpoint_or_a_ray(api, scene):
    site, cam = make_site(api, scene)
    assert upload_model(api, site["id"], scene.glb).status_code == 200
    # A point in three.js coordinates with the camera that looked at it.
    X = scene.truth_world[0]
    g = {"x": X[0], "y": X[2], "z": -X[1]}
    eye = scene.eye
    d = X - eye
    body = {
        "frame": "gltf",
        "position": g,
        "label": "corrosion",
        "severity": "critical",
        "viewpoint": {
            "position": {"x": eye[0], "y": eye[2], "z": -eye[1]},
            "direction": {"x": d[0], "y": d[2], "z": -d[1]},
            "up": {"x": 0, "y": 1, "z": 0},
            "vertical_fov_deg": 50,
            "aspect_ratio": 1.5,
        },
    }
    r = api.post(f"/sites/{site['id']}/annotations?frame=wcs", json=body, role="operator")
    assert r.status_code == 201, r.get_json()
    a = r.get_json()
    assert a["surface"] == "manual" and np.allclose([a["world"][k] for k in "xyz"], X)
    assert a["distance"] == pytest.approx(np.linalg.norm(d))
    assert [a["viewpoint"]["up"][k] for k in "xyz"] == pytest.approx(
        list(np.array([0, 0, 1]) - (d / np.linalg.norm(d))[2] * d / np.linalg.norm(d))
        / np.linalg.norm(np.array([0, 0, 1]) - (d / np.linalg.norm(d))[2] * d / np.linalg.norm(d)),
        abs=1e-9,
    )
    # A ray in Unity coordinates is cast on the model.
    o_u = unity_from_world(eye, AxisMapping.DEFAULT)
    d_u = unity_from_world(d, AxisMapping.DEFAULT)
    body = {
        "frame": "unity",
        "ray": {
            "origin": dict(zip("xyz", o_u, strict=True)),
            "direction": dict(zip("xyz", d_u, strict=True)),
        },
        "label": "hotspot",
    }
    r = api.post(f"/sites/{site['id']}/annotations?frame=wcs", json=body, role="operator")
    assert r.status_code == 201, r.get_json()
    assert r.get_json()["surface"] == "mesh"
    assert np.allclose([r.get_json()["world"][k] for k in "xyz"], X, atol=1e-9)
    bad = {"frame": "wcs", "label": "x"}
    r = api.post(f"/sites/{site['id']}/annotations", json=bad, role="operator")
    assert r.status_code == 422


def test_life_cycle_comments_photos_history_events_and_listing(api, scene):
    from tests.support.images import jpeg

    site, cam = make_site(api, scene)
    q = scene.truth_image[1]
    a = mark(api, cam["id"], float(q[0]), float(q[1])).get_json()
    aid = a["id"]
    assert a["status"] == "open"
    r = api.patch(f"/annotations/{aid}", json={"status": "verified"}, role="operator")
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "status"
    for status in ("in_progress", "resolved", "verified"):
        r = api.patch(
            f"/annotations/{aid}", json={"status": status, "assignee": "ana"}, role="operator"
        )
        assert r.status_code == 200 and r.get_json()["status"] == status
    c = api.post(f"/annotations/{aid}/comments", json={"text": "seen again"}, role="operator")
    assert c.status_code == 201 and c.get_json()["author"] == "test-operator"
    body, ctype = multipart([("file", (jpeg(scene.width, scene.height), "p.jpg"))])
    photo = api.post(
        f"/cameras/{cam['id']}/photos", data=body, content_type=ctype, role="uploader"
    ).get_json()
    r = api.post(f"/annotations/{aid}/photos", json={"photo_id": photo["id"]}, role="operator")
    assert r.status_code == 201 and r.get_json()["photos"][0]["photo_id"] == photo["id"]
    # A pixel on that photo, with its id.
    b = mark(api, cam["id"], 100.0, 100.0, photo_id=photo["id"]).get_json()
    assert b["photo_id"] == photo["id"] and b["photos"][0]["photo_id"] == photo["id"]
    hist = api.get(f"/annotations/{aid}/history", role="viewer").get_json()["items"]
    assert [h["action"] for h in hist] == [
        "created",
        "updated",
        "updated",
        "updated",
        "commented",
        "photo_attached",
    ]
    assert hist[1]["changes"]["status"] == ["open", "in_progress"]
    assert hist[1]["changes"]["assignee"] == [None, "ana"]
    events = api.get("/events?after=0&types=annotation.*", role="viewer").get_json()
    kinds = [e["type"] for e in events["items"]]
    assert kinds.count("annotation.created") == 2 and "annotation.commented" in kinds
    assert kinds.count("annotation.updated") == 4
    # VR listing: pins with viewpoints, paginated, filtered.
    page = api.get(f"/sites/{site['id']}/annotations?frame=unity&limit=1", role="viewer")
    page = page.get_json()
    assert len(page["items"]) == 1 and page["next_cursor"]
    assert page["items"][0]["viewpoint"]["rotation"]["w"] is not None
    nxt = api.get(
        f"/sites/{site['id']}/annotations?limit=1&cursor={page['next_cursor']}", role="viewer"
    ).get_json()
    assert nxt["items"][0]["id"] == b["id"] and nxt["next_cursor"] is None
    only = api.get(f"/sites/{site['id']}/annotations?status=verified", role="viewer").get_json()
    assert [x["id"] for x in only["items"]] == [aid]


def test_csv_and_json_exports_in_a_frame(api, scene):
    site, cam = make_site(api, scene)
    q = scene.truth_image[2]
    a = mark(api, cam["id"], float(q[0]), float(q[1]), note='a, "quoted"\nnote').get_json()
    r = api.get(f"/sites/{site['id']}/annotations/export.csv?frame=gltf", role="viewer")
    assert r.status_code == 200 and r.content_type.startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.get_data(as_text=True))))
    assert len(rows) == 1 and rows[0]["frame"] == "gltf"
    w = a["world"]
    assert float(rows[0]["x"]) == pytest.approx(w["x"]) and float(rows[0]["y"]) == pytest.approx(
        w["z"]
    )
    assert float(rows[0]["z"]) == pytest.approx(-w["y"])
    assert float(rows[0]["wcs_z"]) == pytest.approx(w["z"])
    assert rows[0]["note"] == 'a, "quoted"\nnote'
    doc = api.get(f"/sites/{site['id']}/annotations/export.json?frame=unity", role="viewer")
    doc = doc.get_json()
    assert doc["frame"] == "unity" and doc["items"][0]["guid"] == a["guid"]
    assert doc["items"][0]["position"] == pytest.approx(
        dict(
            zip("xyz", unity_from_world([w["x"], w["y"], w["z"]], AxisMapping.DEFAULT), strict=True)
        )
    )


def _export(api, site_id):
    r = api.get(f"/sites/{site_id}/annotations/export.bcf", role="viewer")
    assert r.status_code == 200
    return r.data


def test_bcf_round_trip_keeps_every_field(api, scene):
    site, cam = make_site(api, scene)
    assert upload_model(api, site["id"], scene.glb).status_code == 200
    ids = []
    for i, sev in enumerate(("low", "critical")):
        q = scene.truth_image[i]
        a = mark(api, cam["id"], float(q[0]), float(q[1]), severity=sev, note=f"note {i}")
        ids.append(a.get_json()["id"])
    api.patch(
        f"/annotations/{ids[0]}", json={"status": "in_progress", "assignee": "bo"}, role="operator"
    )
    api.post(f"/annotations/{ids[0]}/comments", json={"text": "first"}, role="operator")
    api.post(f"/annotations/{ids[0]}/comments", json={"text": "second <&> ü"}, role="admin")
    X = scene.truth_world[3]
    api.post(
        f"/sites/{site['id']}/annotations",
        json={"frame": "wcs", "position": dict(zip("xyz", X, strict=True)), "label": "bare"},
        role="operator",
    )
    before = api.get(f"/sites/{site['id']}/annotations?frame=wcs", role="viewer").get_json()
    before = {
        a["guid"]: api.get(f"/annotations/{a['id']}?frame=wcs", role="viewer").get_json()
        for a in before["items"]
    }
    data = _export(api, site["id"])

    names = zipfile.ZipFile(io.BytesIO(data)).namelist()
    assert {"bcf.version", "extensions.xml", "project.bcfp"} <= set(names)
    assert sum(n.endswith("/markup.bcf") for n in names) == 3
    assert sum(n.endswith(".bcfv") for n in names) == 2

    for aid in [a["id"] for a in before.values()]:
        assert api.delete(f"/annotations/{aid}", role="operator").status_code == 204
    body, ctype = multipart([("file", (data, "a.bcfzip"))])
    r = api.post(
        f"/sites/{site['id']}/annotations/import", data=body, content_type=ctype, role="operator"
    )
    assert r.status_code == 200, r.get_json()
    report = r.get_json()
    assert len(report["created"]) == 3 and report["skipped"] == []
    after = api.get(f"/sites/{site['id']}/annotations?frame=wcs", role="viewer").get_json()
    after = {
        a["guid"]: api.get(f"/annotations/{a['id']}?frame=wcs", role="viewer").get_json()
        for a in after["items"]
    }
    assert after.keys() == before.keys()
    volatile = {"id", "url", "updated_at", "updated_by"}
    for guid, old in before.items():
        new = after[guid]
        for key in set(old) - volatile - {"comments", "photos"}:
            assert new[key] == old[key], (key, old[key], new[key])
        assert new["updated_at"] == old["updated_at"]
        strip = [
            {k: v for k, v in c.items() if k not in ("id", "annotation_id")}
            for c in old["comments"]
        ]
        assert [
            {k: v for k, v in c.items() if k not in ("id", "annotation_id")}
            for c in new["comments"]
        ] == strip
    # Importing the same file again changes nothing.
    r = api.post(
        f"/sites/{site['id']}/annotations/import", data=body, content_type=ctype, role="operator"
    )
    assert len(r.get_json()["unchanged"]) == 3


def test_bcf_export_reads_back_with_a_bcf_library(api, scene, tmp_path):
    bcf = pytest.importorskip("bcf.bcfxml")
    site, cam = make_site(api, scene)
    q = scene.truth_image[0]
    a = mark(api, cam["id"], float(q[0]), float(q[1]), severity="high", note="n").get_json()
    api.post(f"/annotations/{a['id']}/comments", json={"text": "checked"}, role="operator")
    path = tmp_path / "x.bcfzip"
    path.write_bytes(_export(api, site["id"]))
    with bcf.load(path) as doc:
        assert doc.version.version_id == "3.0"
        topic = doc.topics[a["guid"]]
        t = topic.topic
        assert t.title == "crack" and t.priority == "High" and t.topic_status == "Open"
        assert t.description == "n"
        assert [c.comment for c in topic.comments] == ["checked"]
        (vp,) = topic.viewpoints.values()
        cam_el = vp.visualization_info.perspective_camera
        eye = [cam_el.camera_view_point.x, cam_el.camera_view_point.y, cam_el.camera_view_point.z]
        assert np.allclose(eye, scene.eye, atol=0.02)
        direction = [
            cam_el.camera_direction.x,
            cam_el.camera_direction.y,
            cam_el.camera_direction.z,
        ]
        assert np.allclose(direction, scene.R_cam_from_world[2], atol=1e-3)
        up = [cam_el.camera_up_vector.x, cam_el.camera_up_vector.y, cam_el.camera_up_vector.z]
        assert np.allclose(up, -scene.R_cam_from_world[1], atol=1e-3)
        reg = api.get(f"/cameras/{cam['id']}/registration", role="viewer").get_json()
        assert cam_el.field_of_view == pytest.approx(reg["camera"]["vertical_fov_deg"], rel=1e-9)
        fov = np.degrees(2 * np.arctan(scene.height / 2 / scene.K[1, 1]))
        assert cam_el.field_of_view == pytest.approx(fov, abs=0.5)  # f found from 0.3 px noise
        assert cam_el.aspect_ratio == pytest.approx(scene.width / scene.height, rel=1e-4)
        assert doc.extensions is not None


def test_bcf_import_refuses_garbage_and_skips_pinless_topics(api, scene):
    site, _ = make_site(api, scene, calibrate=False)
    body, ctype = multipart([("file", (b"not a zip", "a.bcfzip"))])
    r = api.post(
        f"/sites/{site['id']}/annotations/import", data=body, content_type=ctype, role="operator"
    )
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "file"
    buf = io.BytesIO()
    guid = "0f1e2d3c-4b5a-4978-8695-a4b3c2d1e0f9"
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("bcf.version", '<Version VersionId="3.0"/>')
        z.writestr(
            f"{guid}/markup.bcf",
            f'<Markup><Topic Guid="{guid}" TopicType="Issue" TopicStatus="Closed">'
            "<Title>t</Title><CreationDate>2026-01-02T03:04:05Z</CreationDate>"
            "<CreationAuthor>x</CreationAuthor></Topic></Markup>",
        )
    body, ctype = multipart([("file", (buf.getvalue(), "a.bcfzip"))])
    r = api.post(
        f"/sites/{site['id']}/annotations/import", data=body, content_type=ctype, role="operator"
    )
    assert r.status_code == 200
    assert r.get_json()["skipped"][0]["guid"] == guid


def test_bcf_members_parse_strictly_against_the_bcf3_model(api, scene):
    """Element names, attributes and types as BCF 3.0 defines them (bcf-client's xsdata
    classes, generated from the buildingSMART XSDs), unknown ones failing."""
    pytest.importorskip("bcf.v3.model")
    from bcf.v3 import model as m
    from xsdata.formats.dataclass.parsers import XmlParser
    from xsdata.formats.dataclass.parsers.config import ParserConfig

    parser = XmlParser(
        config=ParserConfig(
            fail_on_unknown_properties=True,
            fail_on_unknown_attributes=True,
            fail_on_converter_warnings=True,
        )
    )
    site, cam = make_site(api, scene)
    q = scene.truth_image[0]
    a = mark(api, cam["id"], float(q[0]), float(q[1]), assignee="ana").get_json()
    api.post(f"/annotations/{a['id']}/comments", json={"text": "c"}, role="operator")
    z = zipfile.ZipFile(io.BytesIO(_export(api, site["id"])))
    assert parser.from_bytes(z.read("bcf.version"), m.Version).version_id == "3.0"
    parser.from_bytes(z.read("extensions.xml"), m.Extensions)
    parser.from_bytes(z.read("project.bcfp"), m.ProjectInfo)
    markup = parser.from_bytes(z.read(f"{a['guid']}/markup.bcf"), m.Markup)
    assert markup.topic.assigned_to == "ana" and markup.topic.topic_type == "Anomaly"
    (vp_ref,) = markup.topic.viewpoints.view_point
    vis = parser.from_bytes(z.read(f"{a['guid']}/{vp_ref.viewpoint}"), m.VisualizationInfo)
    end = vis.lines.line[0].end_point
    assert [end.x, end.y, end.z] == pytest.approx([a["world"][k] for k in "xyz"])


def test_foreign_bcf_topic_is_pinned_by_casting_its_view_direction(api, scene):
    site, _ = make_site(api, scene, calibrate=False)
    assert upload_model(api, site["id"], scene.glb).status_code == 200
    X = scene.truth_world[0]
    eye = scene.eye
    d = (X - eye) / np.linalg.norm(X - eye)
    up = np.array([0, 0, 1.0]) - d[2] * d
    guid, vguid = "0f1e2d3c-4b5a-4978-8695-a4b3c2d1e0f9", "1a2b3c4d-5e6f-4a7b-8c9d-0e1f2a3b4c5d"

    def xyz(tag, v):
        return f"<{tag}><X>{float(v[0])!r}</X><Y>{float(v[1])!r}</Y><Z>{float(v[2])!r}</Z></{tag}>"

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("bcf.version", '<Version VersionId="3.0"/>')
        z.writestr(
            f"{guid}/markup.bcf",
            f'<Markup><Topic Guid="{guid}" TopicType="Issue" TopicStatus="In Progress">'
            "<Title>rust</Title><Priority>Major</Priority>"
            "<CreationDate>2026-01-02T03:04:05Z</CreationDate><CreationAuthor>bim@x</CreationAuthor>"
            '<Comments><Comment Guid="2a2b3c4d-5e6f-4a7b-8c9d-0e1f2a3b4c5d">'
            "<Date>2026-01-03T00:00:00Z</Date><Author>bim@x</Author><Comment>see</Comment>"
            f'</Comment></Comments><Viewpoints><ViewPoint Guid="{vguid}">'
            f"<Viewpoint>{vguid}.bcfv</Viewpoint></ViewPoint></Viewpoints></Topic></Markup>",
        )
        z.writestr(
            f"{guid}/{vguid}.bcfv",
            f'<VisualizationInfo Guid="{vguid}"><PerspectiveCamera>{xyz("CameraViewPoint", eye)}'
            f"{xyz('CameraDirection', d)}{xyz('CameraUpVector', up)}"
            "<FieldOfView>40</FieldOfView><AspectRatio>1.6</AspectRatio>"
            "</PerspectiveCamera></VisualizationInfo>",
        )
    body, ctype = multipart([("file", (buf.getvalue(), "a.bcfzip"))])
    r = api.post(
        f"/sites/{site['id']}/annotations/import", data=body, content_type=ctype, role="operator"
    )
    assert r.status_code == 200, r.get_json()
    assert len(r.get_json()["created"]) == 1, r.get_json()
    (aid,) = r.get_json()["created"]
    a = api.get(f"/annotations/{aid}?frame=wcs", role="viewer").get_json()
    assert a["surface"] == "mesh" and a["guid"] == guid
    assert np.allclose([a["world"][k] for k in "xyz"], X, atol=1e-9)
    assert a["status"] == "in_progress" and a["severity"] == "high"
    assert a["created_by"] == "bim@x" and a["comments"][0]["text"] == "see"
    assert a["viewpoint"]["vertical_fov_deg"] == 40 and a["viewpoint"]["aspect_ratio"] == 1.6
