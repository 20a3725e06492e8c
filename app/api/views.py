"""What the operators' pages read beyond the original API (issue 15 §2): the UI is a client
of these like any other."""

from __future__ import annotations

from typing import Any

from flask import Response

from app.api import bp
from app.api.presenters import page
from app.api.schemas import JobOut, PageQuery
from app.api.views_schemas import (
    FrameViewQuery,
    JobListQuery,
    JobPage,
    PointCloudPage,
    PreviewOut,
    PreviewQuery,
    SurfacePointOut,
    SurfacePointQuery,
    TrajectoryPage,
)
from app.auth import current_principal, token_auth
from app.extensions import db, storage
from app.extensions import jobs as queue
from services import jobs
from services.inspection import point_clouds, preview
from services.localization import frame_views, trajectories

VIEW = {"roles": ["viewer"]}
EDIT = {"roles": ["operator"]}
_PNG = {200: {"description": "PNG", "content": {"image/png": {"schema": {"type": "string"}}}}}


@bp.get("/sites/<int:site_id>/point-clouds")
@bp.auth_required(token_auth, **VIEW)
@bp.input(PageQuery, location="query", arg_name="query")
@bp.output(PointCloudPage)
def list_point_clouds(site_id: int, query: PageQuery) -> dict[str, Any]:
    """A site's point clouds, newest first, with status (its job's) and results."""
    p = preview.list_point_clouds(db.session, site_id, limit=query.limit, cursor=query.cursor)
    return page(p, lambda pc: point_clouds.point_cloud_dict(db.session, pc))


@bp.get("/point-clouds/<int:point_cloud_id>/preview")
@bp.auth_required(token_auth, **VIEW)
@bp.input(PreviewQuery, location="query", arg_name="query")
@bp.output(PreviewOut)
@bp.doc(responses={404: "the cloud does not exist or is not processed yet"})
def point_cloud_preview(
    point_cloud_id: int, query: PreviewQuery
) -> tuple[dict[str, Any], int, dict[str, str]]:
    """A decimated sample of the lining points with deviation, chainage and angle."""
    out = preview.preview(db.session, storage(), point_cloud_id, max_points=query.max_points)
    return out, 200, {"Cache-Control": "private, max-age=60"}  # as unrolled.png


@bp.get("/point-clouds/<int:point_cloud_id>/surface-point")
@bp.auth_required(token_auth, **VIEW)
@bp.input(SurfacePointQuery, location="query", arg_name="query")
@bp.output(SurfacePointOut)
@bp.doc(responses={404: "the cloud does not exist or is not processed yet"})
def surface_point(point_cloud_id: int, query: SurfacePointQuery) -> dict[str, Any]:
    """The world point on the fitted surface at (chainage, angle): an unrolled-map pixel."""
    return preview.surface_point(db.session, point_cloud_id, query.chainage_m, query.angle_deg)


@bp.get("/jobs")
@bp.auth_required(token_auth, **VIEW)
@bp.input(JobListQuery, location="query", arg_name="query")
@bp.output(JobPage)
def list_jobs(query: JobListQuery) -> dict[str, Any]:
    """Jobs, newest first, optionally of one `kind` and `status`."""
    p = jobs.list_jobs(
        db.session, limit=query.limit, cursor=query.cursor, kind=query.kind, status=query.status
    )
    return page(p, jobs.job_dict)


@bp.post("/jobs/<int:job_id>/retry")
@bp.auth_required(token_auth, **EDIT)
@bp.output(JobOut, status_code=202)
@bp.doc(responses={409: "the job is not failed (queued, running or done)"})
def retry_job(job_id: int) -> dict[str, Any]:
    """Queue a failed job again with fresh attempts (same payload)."""
    job = jobs.retry_job(db.session, queue(), job_id, by=current_principal().name)
    return jobs.job_dict(job)


@bp.get("/trajectories")
@bp.auth_required(token_auth, **VIEW)
@bp.input(PageQuery, location="query", arg_name="query")
@bp.output(TrajectoryPage)
def list_trajectories(query: PageQuery) -> dict[str, Any]:
    """Uploaded trajectories, newest first, with their job's status."""
    p = frame_views.list_trajectories(db.session, limit=query.limit, cursor=query.cursor)
    return page(p, lambda t: trajectories.trajectory_dict(db.session, t))


@bp.get("/trajectories/<int:trajectory_id>/frames/<int:index>.png")
@bp.auth_required(token_auth, **VIEW)
@bp.input(FrameViewQuery, location="query", arg_name="query")
@bp.doc(responses={**_PNG, 404: "no such frame, or no corrected pose for render_corrected"})
def trajectory_frame_view(trajectory_id: int, index: int, query: FrameViewQuery) -> Response:
    """A frame's photo, its render (drifted pose) or the render at the corrected pose."""
    data = frame_views.frame_view(db.session, storage(), trajectory_id, index, query.view)
    response = Response(data, mimetype="image/png")
    response.headers["Cache-Control"] = "private, max-age=60"
    return response
