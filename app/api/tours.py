"""360° tours (issue 16 §2): rig captures stitched into panoramas along the chainage, and
anomalies marked on them."""

from __future__ import annotations

from typing import Any

from flask import Response

from app.api import bp
from app.api.annotations_schemas import AnnotationOut
from app.api.point_clouds import _send
from app.api.schemas import FrameQuery, PageQuery
from app.api.tours_schemas import (
    PanoramaQuery,
    TourAccepted,
    TourAnnotationIn,
    TourIn,
    TourOut,
    TourPage,
)
from app.auth import current_principal, token_auth
from app.extensions import db, storage
from app.extensions import jobs as queue
from services import jobs
from services.annotations import service as annotations
from services.inspection import tours

VIEW = {"roles": ["viewer"]}
EDIT = {"roles": ["operator"]}


@bp.get("/sites/<int:site_id>/tours")
@bp.auth_required(token_auth, **VIEW)
@bp.input(PageQuery, location="query", arg_name="query")
@bp.output(TourPage)
def list_tours(site_id: int, query: PageQuery) -> dict[str, Any]:
    """The site's tours."""
    page = tours.list_tours(db.session, site_id, limit=query.limit, cursor=query.cursor)
    items = [tours.tour_summary(db.session, t) for t in page.items]
    return {"items": items, "next_cursor": page.next_cursor}


@bp.post("/sites/<int:site_id>/tours")
@bp.auth_required(token_auth, **EDIT)
@bp.input(FrameQuery, location="query", arg_name="query")
@bp.input(TourIn, location="json", arg_name="body")
@bp.output(TourAccepted, status_code=202)
def create_tour(
    site_id: int, query: FrameQuery, body: TourIn
) -> tuple[dict[str, Any], int, dict[str, str]]:
    """Build a tour from registered rig captures (a job stitches each into a panorama)."""
    tour = tours.create_tour(
        db.session, queue(), site_id, **body.model_dump(), created_by=current_principal().name
    )
    job = jobs.get_job(db.session, tour.job_id)
    out = {"tour": tours.tour_dict(db.session, tour, query.frame), "job": jobs.job_dict(job)}
    return out, 202, {"Location": f"/api/v1/tours/{tour.id}"}


@bp.get("/tours/<int:tour_id>")
@bp.auth_required(token_auth, **VIEW)
@bp.input(FrameQuery, location="query", arg_name="query")
@bp.output(TourOut)
def get_tour(tour_id: int, query: FrameQuery) -> dict[str, Any]:
    """A tour: stations in chainage order with poses in `frame`, neighbours, panorama levels."""
    return tours.tour_dict(db.session, tours.get_tour(db.session, tour_id), query.frame)


@bp.get("/tours/<int:tour_id>/stations/<int:index>/panorama.jpg")
@bp.auth_required(token_auth, **VIEW)
@bp.input(PanoramaQuery, location="query", arg_name="query")
@bp.doc(responses={200: {"description": "JPEG", "content": {"image/jpeg": {}}}})
def panorama(tour_id: int, index: int, query: PanoramaQuery) -> Response:
    """A station's equirectangular panorama (level 0 full size, then smaller)."""
    return _send(tours.panorama_key(db.session, tour_id, index, query.level), "image/jpeg")


@bp.get("/tours/<int:tour_id>/stations/<int:index>/tiles/<int:level>/<int:row>/<int:col>.jpg")
@bp.auth_required(token_auth, **VIEW)
@bp.doc(responses={200: {"description": "JPEG", "content": {"image/jpeg": {}}}})
def panorama_tile(tour_id: int, index: int, level: int, row: int, col: int) -> Response:
    """One tile of a station's panorama level (`levels[i].tiles`: square tiles of `size` px,
    row 0 at the top, column 0 at u = 0; the last row and column may be narrower)."""
    key = tours.tile_key(db.session, tour_id, index, level, row, col)
    return _send(key, "image/jpeg")


@bp.post("/tours/<int:tour_id>/stations/<int:index>/annotations")
@bp.auth_required(token_auth, **EDIT)
@bp.input(FrameQuery, location="query", arg_name="query")
@bp.input(TourAnnotationIn, location="json", arg_name="body")
@bp.output(AnnotationOut, status_code=201)
@bp.doc(responses={422: "pixel outside the panorama, no surface hit"})
def mark_anomaly(tour_id: int, index: int, query: FrameQuery, body: TourAnnotationIn) -> dict:
    """Mark anomaly: panorama pixel (u, v) becomes the ray from the station's rig centre,
    pinned on the site model or fitted cylinder (an ordinary annotation)."""
    fields = annotations.NewAnnotation(
        label=body.label, severity=body.severity, note=body.note, assignee=body.assignee
    )
    row = tours.mark_anomaly(
        db.session, storage(), tour_id, index, body.u, body.v, fields,
        level=body.level, surface=body.surface, created_by=current_principal().name,
    )  # fmt: skip
    return annotations.present(row, query.frame)
