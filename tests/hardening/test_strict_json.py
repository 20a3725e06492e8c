"""Issue 12, item 3: every answer is strict JSON. One walk over every GET operation of the
spec, on a populated database (the demo substation with its photos, inferences, model and
annotation, a tunnel point cloud, SCADA states and alarms), parsing each JSON answer and each
SSE message with NaN and Infinity refused."""

from __future__ import annotations

import json
import re
from typing import Any

import sqlalchemy as sa

from app.extensions import db
from tests.support.multipart import multipart


def _strict(text: str) -> Any:
    def refuse(name: str) -> Any:
        raise ValueError(f"non-finite constant {name} in an answer")

    return json.loads(text, parse_constant=refuse)


def _populate(app: Any, api: Any, tmp_path: Any) -> None:
    from services.demo.load import load_demo
    from services.inspection import point_io
    from services.inspection.synthetic import make_tunnel

    with app.app_context(), db.unit_of_work() as session:
        load_demo(
            session,
            storage=app.extensions["storage"],
            queue=app.extensions["jobs"],
            tunnel=False,
        )
    tunnel = make_tunnel(8_000, length_m=20.0, seed=3, azimuth_deg=0.0, slope=0.0)
    site = api.post("/sites", json={"name": "Tunnel", "kind": "tunnel"}).get_json()
    point_io.write_ply(tmp_path / "t.ply", tunnel.points, colors=tunnel.colors)
    body, ctype = multipart([("file", ((tmp_path / "t.ply").read_bytes(), "t.ply"))])
    r = api.post(f"/sites/{site['id']}/point-clouds", data=body, content_type=ctype)
    assert r.status_code in (201, 202), r.get_json()
    # SCADA disagreeing with what the cameras see raises alarms (after their on-delay).
    report = api.get("/scada/report").get_json()["items"]
    states = [
        {"tag": row["scada_tag"], "state": "open" if row["inferred_state"] == "closed" else "closed"}
        for row in report
        if row["scada_tag"]
    ]
    assert api.post("/scada/states", json=states, role="scada").status_code == 200


def _first_ids(app: Any) -> dict[str, int]:
    tables = {
        "alarm_id": "alarms",
        "annotation_id": "annotations",
        "asset_id": "assets",
        "camera_id": "cameras",
        "photo_id": "photos",
        "point_cloud_id": "point_clouds",
        "site_id": "sites",
        "job_id": "jobs",
        "rig_id": "rigs",
        "trajectory_id": "trajectories",
        "alignment_id": "device_alignments",
    }
    ids = {}
    with app.app_context():
        names = set(sa.inspect(db.engine()).get_table_names())
        for param, table in tables.items():
            if table in names:
                value = db.session.scalar(sa.text(f"SELECT min(id) FROM {table}"))
                ids[param] = int(value) if value is not None else 999_999
    return ids


def test_every_get_answers_strict_json_on_a_populated_database(app, api, tmp_path):
    _populate(app, api, tmp_path)
    ids = _first_ids(app)
    assert ids["photo_id"] != 999_999 and ids["annotation_id"] != 999_999
    spec = api.get("/api/v1/openapi.json", role=None).get_json()
    walked, json_answers = [], 0
    for path, operations in spec["paths"].items():
        if "get" not in operations:
            continue
        params = {p["name"]: p for p in operations["get"].get("parameters", [])}
        url = path
        for name in re.findall(r"{(\w+)}", path):
            if name in ids:
                value = str(ids[name])
            else:
                enum = (params.get(name, {}).get("schema") or {}).get("enum")
                value = str(enum[0]) if enum else "1"
            url = url.replace("{" + name + "}", value)
        variants = [url]
        if "frame" in params:
            variants += [f"{url}?frame=gltf", f"{url}?frame=wcs"]
        for target in variants:
            r = api.get(target)
            walked.append((target, r.status_code))
            assert r.status_code < 500, (target, r.get_data(as_text=True)[:500])
            text = r.get_data().decode("utf-8", "replace")
            if r.mimetype in ("application/json", "application/problem+json"):
                _strict(text)
                json_answers += 1
            elif r.mimetype == "text/event-stream":
                for line in text.splitlines():
                    if line.startswith("data: "):
                        _strict(line[6:])
                        json_answers += 1
            r.close()
    ok = [t for t, s in walked if s == 200]
    assert len(walked) >= 49 and json_answers >= 40
    # the populated database makes most of them real answers, not 404s
    assert len(ok) >= 35, [w for w in walked if w[1] != 200]
