"""Annotations pages (issue 8 §4; DESIGN §10): a site's pins as a list with filters, live
over the event stream, with BCF / CSV / JSON export and BCF import; one annotation with its
world point, viewpoint, the photo it was marked on with the pin drawn, its life cycle
(status, assignee, severity, label, note), comments, attached photos and history.

The pages are shells: static/admin/annotations.js does the work through the JSON API
(`/api/v1/sites/{id}/annotations…`, `/api/v1/annotations/{id}…`,
`/api/v1/cameras/{id}/annotations`), so the page and an API client get the same answers and
the same refusals. Marking happens on the camera page (a photo pixel) and in the 3D view (a
ray from the view camera)."""

from __future__ import annotations

from flask import render_template
from flask_login import login_required
from sqlalchemy import select

from app.admin import bp
from app.extensions import db
from models import ANNOTATION_SEVERITIES, ANNOTATION_STATUSES, Asset, Camera
from services import catalog
from services.annotations import service


def _site_cameras(site_id: int) -> list[Camera]:
    stmt = (
        select(Camera)
        .join(Asset, Camera.asset_id == Asset.id)
        .where(Asset.site_id == site_id)
        .order_by(Camera.name, Camera.id)
    )
    return list(db.session.scalars(stmt))


@bp.get("/sites/<int:site_id>/annotations")
@login_required
def annotations(site_id: int) -> str:
    site = catalog.get_site(db.session, site_id)
    return render_template(
        "admin/annotations.html",
        nav="sites",
        site=site,
        cameras=_site_cameras(site.id),
        statuses=ANNOTATION_STATUSES,
        severities=ANNOTATION_SEVERITIES,
    )


@bp.get("/annotations/<int:annotation_id>")
@login_required
def annotation(annotation_id: int) -> str:
    row = service.get_annotation(db.session, annotation_id)
    camera = catalog.get_camera(db.session, row.camera_id) if row.camera_id else None
    return render_template(
        "admin/annotation.html",
        nav="sites",
        annotation=row,
        site=row.site,
        camera=camera,
        statuses=ANNOTATION_STATUSES,
        severities=ANNOTATION_SEVERITIES,
    )
