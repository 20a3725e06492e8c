"""The demo's tunnel has a site of its own (issue 15 §3), created once."""

from __future__ import annotations

from sqlalchemy import func, select

from app.extensions import db, storage
from models import DenseReconstruction, PointCloud, RigCapture, Site
from services.demo.tunnel import DEMO_TUNNEL_NAME, load_tunnel_rig, load_tunnel_site


def test_tunnel_site_of_its_own_once(app):
    with app.app_context(), db.unit_of_work() as session:
        substation = Site(name="Demo substation", kind="substation", timezone="UTC")
        session.add(substation)
        session.flush()
        report = load_tunnel_site(session, storage(), n_points=20_000, rig=False)
        site = session.scalar(select(Site).where(Site.name == DEMO_TUNNEL_NAME))
        assert site is not None and site.kind == "tunnel" and site.id != substation.id
        clouds = list(session.scalars(select(PointCloud)))
        assert [(c.site_id, c.status) for c in clouds] == [(site.id, "done")]
        assert any("point cloud" in line for line in report)
        again = load_tunnel_site(session, storage(), n_points=20_000, rig=False)
        assert "already loaded" in again[0]
        assert session.scalar(select(func.count(PointCloud.id))) == 1


def test_tunnel_rig_with_photos_and_its_dense_cloud(app):
    """issue 16: the demo's rig captures (small renders here) and their dense cloud, fitted."""
    with app.app_context(), db.unit_of_work() as session:
        site = Site(name=DEMO_TUNNEL_NAME, kind="tunnel", timezone="UTC")
        session.add(site)
        session.flush()
        ids = load_tunnel_rig(session, storage(), site, width=96, height=72)
        captures = [session.get(RigCapture, i) for i in ids]
        assert len(captures) == 5 and all(len(c.photos) == 7 for c in captures)
        recon = session.scalar(select(DenseReconstruction))
        assert recon.status == "done" and recon.capture_ids == ids
        cloud = session.get(PointCloud, recon.point_cloud_id)
        assert cloud.site_id == site.id and cloud.status == "done"
        assert abs(cloud.fits[-1].radius - 3.5) < 0.05
