"""The demo's tunnel has a site of its own (issue 15 §3), created once."""

from __future__ import annotations

from sqlalchemy import func, select

from app.extensions import db, storage
from models import PointCloud, Site
from services.demo.tunnel import DEMO_TUNNEL_NAME, load_tunnel_site


def test_tunnel_site_of_its_own_once(app):
    with app.app_context(), db.unit_of_work() as session:
        substation = Site(name="Demo substation", kind="substation", timezone="UTC")
        session.add(substation)
        session.flush()
        report = load_tunnel_site(session, storage(), n_points=20_000)
        site = session.scalar(select(Site).where(Site.name == DEMO_TUNNEL_NAME))
        assert site is not None and site.kind == "tunnel" and site.id != substation.id
        clouds = list(session.scalars(select(PointCloud)))
        assert [(c.site_id, c.status) for c in clouds] == [(site.id, "done")]
        assert any("point cloud" in line for line in report)
        again = load_tunnel_site(session, storage(), n_points=20_000)
        assert "already loaded" in again[0]
        assert session.scalar(select(func.count(PointCloud.id))) == 1
