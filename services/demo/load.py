"""Load the synthetic substation into the database and calibrate every camera, so that a
newcomer sees registrations at once (issue: Registration core, scope 5)."""

from __future__ import annotations

import datetime as dt
import zoneinfo
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Site
from services import catalog, registration
from services.demo.substation import build_substation
from services.errors import InvalidInput

DEMO_SITE_NAME = "Demo substation"


def load_demo(
    session: Session,
    *,
    seed: int = 0,
    storage: Any = None,
    queue: Any = None,
    photo_limits: tuple[int, int] = (50 * 1024 * 1024, 64_000_000),
    tunnel: bool = True,
    timezone: str = "UTC",
    now: dt.datetime | None = None,
) -> list[str]:
    """Create the demo site if it is absent; returns a report, one line per camera.

    An existing demo site with `storage` gets one fresh photo per camera instead.

    With `storage`, each camera also gets generated photos of its disconnector (closed, open,
    half way, closed; colour cameras a night shot too dark to judge), queued for state
    inference on `queue`, and the synthetic tunnel of paper 000 (issue 7) is loaded on a
    site of its own, "Demo tunnel" (issue 15).
    `timezone` is the site's (the feed's day and night follow it); `now` the load's clock."""
    try:
        zoneinfo.ZoneInfo(timezone)
    except (zoneinfo.ZoneInfoNotFoundError, ValueError) as exc:
        raise InvalidInput(
            f"{timezone!r} is not an IANA time zone (e.g. Europe/Lisbon)", field="timezone"
        ) from exc
    scene = build_substation(seed=seed)
    name = scene.site.get("name", DEMO_SITE_NAME)
    existing = session.scalar(select(Site).where(Site.name == name))
    if existing is not None:
        report = [f"demo site {name!r} already loaded (site {existing.id})"]
        if storage is not None:
            # Started again after a pause: its newest photos may be stale, and the alarm
            # clock would raise image_stale before the feed's first round. One fresh photo
            # per camera now, as the feed would take it.
            from services.demo.feed import ingest_round

            when = now or dt.datetime.now(dt.UTC)
            fresh = ingest_round(
                session, storage, existing.id, when, limits=photo_limits, queue=queue
            )
            report.append(f"  {len(fresh)} fresh photos, queued for state inference")
            if tunnel:  # a demo loaded before the tunnel had a site of its own gets one
                from services.demo.tunnel import load_tunnel_site

                report += load_tunnel_site(session, storage, timezone=timezone)
        return report
    site = catalog.create_site(
        session,
        name=name,
        kind=scene.site.get("kind", "substation"),
        description=scene.site.get("description"),
        timezone=timezone,
    )
    assets = {}
    for spec in scene.assets:
        asset = catalog.create_asset(
            session, site.id, name=spec.name, kind=spec.kind, scada_tag=spec.scada_tag
        )
        catalog.replace_model_keypoints(
            session,
            asset.id,
            [(n, float(p[0]), float(p[1]), float(p[2])) for n, p in spec.model_keypoints.items()],
        )
        assets[spec.name] = asset
    cameras: dict[str, int] = {}
    report = [f"site {site.id} {name!r}: {len(scene.assets)} assets, {len(scene.cameras)} cameras"]
    for cam in scene.cameras:
        camera = catalog.create_camera(
            session,
            assets[cam.asset_name].id,
            name=cam.name,
            mode=cam.mode,
            width=cam.width,
            height=cam.height,
            device=f"demo-{cam.mode}",
        )
        catalog.replace_keypoints(
            session,
            camera.id,
            [(n, float(p[0]), float(p[1])) for n, p in cam.keypoints.items()],
            max_keypoints=100000,
        )
        reg = registration.calibrate_camera(
            session, camera.id, registration.CalibrationRequest(), created_by="demo"
        )
        report.append(
            f"  camera {camera.id} {cam.name} ({cam.mode} {cam.width}×{cam.height}, "
            f"{reg.n_keypoints} keypoints): f = {reg.focal_length_scale:.4f} "
            f"(true {cam.focal_scale_true:.4f}), d_pnp = {reg.d_pnp:.3f} px"
        )
        cameras[cam.name] = camera.id
    if storage is not None:
        report += _load_photos(session, scene, seed, storage, queue, cameras, photo_limits, now=now)
        report += _load_model_and_annotation(session, scene, storage, site.id, cameras)
    if storage is not None and tunnel:
        from services.demo.tunnel import load_tunnel_site

        report += load_tunnel_site(session, storage, timezone=timezone)
    return report


def _load_model_and_annotation(
    session: Session, scene: Any, storage: Any, site_id: int, cameras: dict[str, int]
) -> list[str]:
    """The yard's GLB (the 3D view and annotations cast onto it) and one anomaly marked on
    thermal camera T1 at the jaw contact of phase A."""
    from services.annotations import service as annotations
    from services.annotations import site_model
    from services.demo.model import substation_glb

    model = site_model.put_model(
        session,
        storage,
        site_id,
        substation_glb(scene),
        filename="demo-substation.glb",
        uploaded_by="demo",
    )
    lines = [f"  site model: {model.n_faces} triangles ({model.bytes:,} bytes GLB)"]
    cam = scene.camera("T1")
    if "A6" in cam.keypoints and "T1" in cameras:
        x, y = (float(v) for v in cam.keypoints["A6"])
        a = annotations.create_from_pixel(
            session,
            storage,
            cameras["T1"],
            x,
            y,
            annotations.NewAnnotation(
                label="hot contact", severity="high", note="phase A jaw warmer than B and C"
            ),
            created_by="demo",
        )
        lines.append(f"  annotation {a.id}: {a.label!r} on the {a.surface}, {a.distance:.1f} m")
    return lines


def _load_photos(
    session: Session,
    scene: Any,
    seed: int,
    storage: Any,
    queue: Any,
    cameras: dict[str, int],
    limits: tuple[int, int],
    *,
    now: dt.datetime | None = None,
) -> list[str]:
    from services.inference.generator import demo_photos
    from services.photos.ingest import ingest_photo

    # Every camera's newest photo is taken now (a daylight one), so that none is stale
    # before the feed (`flask demo feed`) sends the next.
    end = (now or dt.datetime.now(dt.UTC)).replace(microsecond=0)
    n = 0
    for name, rows in demo_photos(scene, seed, end=end).items():
        for data, _angle, when in rows:
            ingest_photo(
                session,
                storage,
                cameras[name],
                data,
                captured_at=when,
                uploaded_by="demo",
                max_bytes=limits[0],
                max_pixels=limits[1],
                queue=queue,
                now=now,
            )
            n += 1
    return [f"  {n} generated photos, queued for state inference"]
