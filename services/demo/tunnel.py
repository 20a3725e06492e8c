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
    session: Session,
    storage: Any,
    *,
    timezone: str = "UTC",
    n_points: int = 300_000,
    rig: bool = True,
) -> list[str]:
    """Create the tunnel site with its processed cloud (and, with `rig`, the rig captures
    and their dense cloud: `load_tunnel_rig`), once; report lines."""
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
    lines = [
        f"site {site.id} {DEMO_TUNNEL_NAME!r}:",
        f"  point cloud {cloud.id}: synthetic 300 m tunnel ({cloud.status})",
    ]
    if rig:
        capture_ids = load_tunnel_rig(session, storage, site)
        lines.append(f"  rig captures {capture_ids} with photos, and their dense cloud")
        lines += load_tunnel_tour(session, storage, site, capture_ids)
    return lines


def load_tunnel_rig(
    session: Session,
    storage: Any,
    site: Site,
    *,
    stations: tuple[float, ...] = (84.0, 85.5, 87.0, 88.5, 90.0),
    width: int = 192,
    height: int = 144,
) -> list[int]:
    """A TunnelCAM-like rig on the demo tunnel (issue 16): captures rendered around the
    spall at `stations`, registered jointly from exact lining targets, every camera's photo
    stored, and their dense reconstruction run and processed at once. Returns the capture
    ids in chainage order."""
    from services.inspection import capture_photos, dense, rigs
    from services.inspection.rig_render import (
        TunnelModel,
        encode_png,
        observations,
        render_rig_capture,
        rig_spec,
    )

    tunnel = TunnelModel(curve_radius_m=1500.0)  # the demo cloud's gentle curve
    renders = [
        render_rig_capture(station=s, seed=k, width=width, height=height, tunnel=tunnel)
        for k, s in enumerate(stations)
    ]
    spec = rig_spec(renders[0], name="TunnelCAM (synthetic)")
    rig = rigs.create_rig(session, site.id, name=spec["name"], cameras=spec["cameras"])
    ids = []
    for k, cap in enumerate(renders):
        capture = rigs.register_capture(
            session, rig.id, observations(cap, per_camera=10, seed=k), created_by="demo"
        )
        for i, img in enumerate(cap.images):
            capture_photos.put_capture_photo(
                session,
                storage,
                capture.id,
                i,
                encode_png(img),
                max_bytes=50 << 20,
                max_pixels=width * height,
                exposure=cap.exposures[i],
                uploaded_by="demo",
            )
        ids.append(capture.id)
    recon = dense.start(
        session, None, rig.id, capture_ids=ids, params={"pairs": "sequential"}, created_by="demo"
    )
    dense.run_now(session, storage, recon.id)
    return ids


DEMO_TOUR_WIDTH = 2048  # the demo rig's photos are small; it loads at once


def load_tunnel_tour(
    session: Session, storage: Any, site: Site, capture_ids: list[int]
) -> list[str]:
    """The 360° tour over the demo rig's captures (issue 16 §2), stitched here, at once,
    onto the site's fitted tunnel."""
    from services.inspection import tours

    if not capture_ids:
        return []
    tour = tours.create_tour(
        session, None, site.id, capture_ids=list(capture_ids), width=DEMO_TOUR_WIDTH,
        name="Demo tunnel walk (rig captures)", created_by="demo",
    )  # fmt: skip
    tours.build_now(session, storage, tour.id)
    return [f"  tour {tour.id}: {len(tour.stations)} stations, /admin/tours/{tour.id}"]
