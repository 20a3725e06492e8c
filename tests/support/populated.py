"""A populated database for walks over the whole API (tests/hardening, bench/fuzz.py): the
demo substation (photos, inferred states, site model, an annotation), a tunnel site with a
processed point cloud, and SCADA states that disagree with the cameras."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import sqlalchemy as sa

from app.extensions import db
from tests.support.multipart import multipart


def _other(state: str | None) -> str:
    return "open" if state == "closed" else "closed"


def populate(app: Any, api: Any, tmp_path: Path) -> None:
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
        {"tag": row["scada_tag"], "state": _other(row["inferred_state"])}
        for row in report
        if row["scada_tag"]
    ]
    assert api.post("/scada/states", json=states, role="scada").status_code == 200


def first_ids(app: Any) -> dict[str, int]:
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
