"""Rows and renders the tour tests share: the lining's cylinder "fitted" exactly (a done
point cloud with one straight CylinderFit, the renderer's truth), and a whole tour site
(rig, registered captures with their photos, the fit) built through the services."""

from __future__ import annotations

from typing import Any

from models import CylinderFit, PointCloud


def exact_fit(session: Any, site_id: int, truth: dict) -> int:
    """A processed cloud's straight cylinder fit equal to the rendered tunnel's (its axis
    at the station, radius): the surface the tours and annotations cast onto."""
    pc = PointCloud(site_id=site_id, name="lining (exact)", status="done", format="ply",
                    source_key="pointclouds/exact/source.ply", bytes=1, sha256="0" * 64,
                    n_points=1, has_color=False, has_confidence=False, params={})  # fmt: skip
    session.add(pc)
    session.flush()
    fit = CylinderFit(point_cloud_id=pc.id, mode="straight", axis_point=truth["axis_point"],
                      axis_direction=truth["axis_direction"], radius=truth["radius_m"],
                      rms_mm=0.0, inlier_ratio=1.0, summary={"segments": []},
                      elapsed_ms=0.0)  # fmt: skip
    session.add(fit)
    session.flush()
    return fit.id


def tour_site(
    session: Any,
    storage: Any,
    *,
    name: str = "Tour tunnel",
    stations: tuple[float, ...] = (80.0, 81.0, 82.0),
    width: int = 160,
    height: int = 128,
    seed: int = 1,
    fit: bool = True,
) -> dict[str, Any]:
    """A tunnel site with a rendered rig, one registered capture per station (photos
    uploaded) and, with `fit`, the exact cylinder. Returns ids and the renders."""
    from services import catalog
    from services.inspection import capture_photos, rigs
    from services.inspection.rig_render import (
        encode_png,
        observations,
        render_rig_capture,
        rig_spec,
    )

    site = catalog.create_site(session, name=name, kind="tunnel")
    renders = [
        render_rig_capture(station=s, seed=seed, width=width, height=height) for s in stations
    ]
    rig = rigs.create_rig(session, site.id, **rig_spec(renders[0]))
    capture_ids = []
    for k, r in enumerate(renders):
        cap = rigs.register_capture(
            session, rig.id, observations(r, per_camera=10, seed=k), max_error_px=2.0
        )
        for i, img in enumerate(r.images):
            capture_photos.put_capture_photo(
                session, storage, cap.id, i, encode_png(img), max_bytes=1 << 24,
                max_pixels=1 << 24, exposure=r.exposures[i],
            )  # fmt: skip
        capture_ids.append(cap.id)
    fit_id = exact_fit(session, site.id, renders[0].truth) if fit else None
    return {"site_id": site.id, "rig_id": rig.id, "capture_ids": capture_ids,
            "fit_id": fit_id, "renders": renders}  # fmt: skip
