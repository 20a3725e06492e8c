"""The demo tunnel loader: a processed Blue Mountain tunnel on a site, spall and bulge found."""

from __future__ import annotations

from app.extensions import db, storage
from services import catalog
from services.inspection.point_clouds import point_cloud_dict
from services.inspection.synthetic import load_tunnel_demo


def test_load_tunnel_demo(app):
    with app.app_context(), db.unit_of_work() as session:
        site = catalog.create_site(session, name="Blue Mountain dam", kind="tunnel")
        pc = load_tunnel_demo(session, storage(), site.id, n_points=300_000)
        out = point_cloud_dict(session, pc)
    assert out["status"] == "done" and out["format"] == "laz"
    assert out["fit"]["mode"] == "piecewise"  # the demo tunnel curves gently
    assert abs(out["fit"]["radius"] - 3.5) < 0.002
    assert out["fit"]["rms_mm"] < 7.5
    kinds = sorted(d["kind"] for d in out["defects"])
    assert kinds == ["bulge", "spall"], out["defects"]
    spall = next(d for d in out["defects"] if d["kind"] == "spall")
    assert abs(spall["chainage_m"] - 87.0) < 0.5 and abs(spall["angle_deg"] - 60.0) < 5
