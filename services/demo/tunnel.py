"""The demo's tunnel site (issue 15 §3): the synthetic dam outflow tunnel of paper 000 on a
site of its own (kind `tunnel`), so the tunnel inspection pages have a cloud to show and the
substation's pages are not mixed with it."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from models import PointCloud, Site
from services import catalog

DEMO_TUNNEL_NAME = "Demo tunnel"


def load_tunnel_site(
    session: Session, storage: Any, *, timezone: str = "UTC", n_points: int = 300_000
) -> list[str]:
    """Create the tunnel site with its processed cloud, once; report lines."""
    from services.inspection.synthetic import load_tunnel_demo

    site = session.scalar(select(Site).where(Site.name == DEMO_TUNNEL_NAME))
    if site is not None and session.scalar(
        select(PointCloud.id).where(PointCloud.site_id == site.id).limit(1)
    ):
        return [f"demo site {DEMO_TUNNEL_NAME!r} already loaded (site {site.id})"]
    if site is None:
        site = catalog.create_site(
            session,
            name=DEMO_TUNNEL_NAME,
            kind="tunnel",
            description="Synthetic 300 m dam outflow tunnel (paper 000): a 25 mm spall and a "
            "35 mm bulge on a gently curved 7 m lining",
            timezone=timezone,
        )
    cloud = load_tunnel_demo(session, storage, site.id, n_points=n_points)
    report = [
        f"site {site.id} {DEMO_TUNNEL_NAME!r}:",
        f"  point cloud {cloud.id}: synthetic 300 m tunnel ({cloud.status})",
    ]
    capture_ids = _rig_capture_ids(session, storage, site)
    return report + load_tunnel_tour(session, storage, site, capture_ids)


DEMO_TOUR_WIDTH = 2048  # the demo rig's photos are small; it loads at once


def _rig_capture_ids(session: Session, storage: Any, site: Site) -> list[int] | None:
    """The demo rig's registered captures with their photos: engineer t16a's
    `load_tunnel_rig(session, storage, site)` (issue 16 §1), to live in this module; None
    while it is not in this tree."""
    loader = globals().get("load_tunnel_rig")
    return None if loader is None else list(loader(session, storage, site))


def load_tunnel_tour(
    session: Session, storage: Any, site: Site, capture_ids: list[int] | None
) -> list[str]:
    """The 360° tour over the demo rig's captures (issue 16 §2), stitched here, at once,
    onto the site's fitted tunnel."""
    from services.inspection import tours

    if capture_ids is None:
        return ["  no rig captures to tour (the demo rig loader is not installed)"]
    if not capture_ids:
        return []
    tour = tours.create_tour(
        session, None, site.id, capture_ids=list(capture_ids), width=DEMO_TOUR_WIDTH,
        name="Demo tunnel walk (rig captures)", created_by="demo",
    )  # fmt: skip
    tours.build_now(session, storage, tour.id)
    return [f"  tour {tour.id}: {len(tour.stations)} stations, /admin/tours/{tour.id}"]
