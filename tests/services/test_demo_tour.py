"""The demo tunnel's tour step (issue 16 §2): the rig captures the demo loads become a tour
stitched at once onto the site's fitted tunnel."""

from __future__ import annotations

from sqlalchemy import func, select

from app.extensions import db, storage
from models import Site, Tour
from services.demo import tunnel
from tests.support.tours import tour_site


def test_the_demo_tours_its_rig_captures(app, monkeypatch):
    with app.app_context(), db.unit_of_work() as session:
        built = tour_site(session, storage(), stations=(80.0, 81.0), width=96, height=80)
        site = session.get(Site, built["site_id"])
        monkeypatch.setattr(tunnel, "DEMO_TOUR_WIDTH", 256)
        report = tunnel.load_tunnel_tour(session, storage(), site, built["capture_ids"])
        tour = session.scalars(select(Tour)).one()
        assert tour.status == "done" and [s.index for s in tour.stations] == [0, 1]
        assert tour.stations[0].chainage_m < tour.stations[1].chainage_m
        assert tour.stations[0].surface == "cylinder"
        assert storage().exists(tour.stations[1].levels[0]["key"])
        assert report == [f"  tour {tour.id}: 2 stations, /admin/tours/{tour.id}"]


def test_no_captures_make_no_tour(app):
    with app.app_context(), db.unit_of_work() as session:
        site = Site(name="T", kind="tunnel", timezone="UTC")
        session.add(site)
        session.flush()
        assert tunnel.load_tunnel_tour(session, storage(), site, []) == []
        assert session.scalar(select(func.count(Tour.id))) == 0
