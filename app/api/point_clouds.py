"""Point clouds of tunnels: upload, the fit and defects, unrolled images, LAS export."""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

from flask import Response, current_app, request

from app.api import accepts_multipart, bp
from app.api.inspection_schemas import (
    PointCloudAccepted,
    PointCloudOut,
    PointCloudUploadIn,
    UnrolledQuery,
)
from app.auth import current_principal, token_auth
from app.extensions import db, storage
from app.extensions import jobs as queue
from services import jobs
from services.inspection import point_clouds

VIEW = {"roles": ["viewer"]}
EDIT = {"roles": ["operator"]}
DEFAULT_MAX_BYTES = 4 * 1024**3
_MULTIPART_SLACK = 1 << 20  # the form's boundaries and other fields around the file


def max_cloud_bytes() -> int:
    return int(current_app.config.get("POINT_CLOUD_MAX_BYTES", DEFAULT_MAX_BYTES))


def body_limit(view: Callable[..., Any]) -> Callable[..., Any]:
    """Raise the request-body cap for this view to the point-cloud limit (413 beyond it)
    before the form is parsed; the exact limit is enforced while streaming the file."""

    @functools.wraps(view)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        request.max_content_length = max_cloud_bytes() + _MULTIPART_SLACK
        return view(*args, **kwargs)

    return wrapper


@bp.post("/sites/<int:site_id>/point-clouds")
@accepts_multipart
@body_limit
@bp.auth_required(token_auth, **EDIT)
@bp.input(PointCloudUploadIn, location="form_and_files", arg_name="body")
@bp.output(PointCloudAccepted, status_code=202)
@bp.doc(responses={413: "the file exceeds POINT_CLOUD_MAX_BYTES"})
def upload_point_cloud(
    site_id: int, body: PointCloudUploadIn
) -> tuple[dict[str, Any], int, dict[str, str]]:
    """Upload a PLY/LAS/LAZ/E57 cloud (multipart `file`); a job fits it (see `job`)."""
    params = body.model_dump(exclude={"file", "name"})
    pc, job = point_clouds.accept_upload(
        db.session,
        storage(),
        queue(),
        site_id,
        body.file.stream,
        Path(current_app.instance_path) / "uploads",
        max_bytes=max_cloud_bytes(),
        name=body.name,
        params=params,
        created_by=current_principal().name,
    )
    out = {"point_cloud": point_clouds.point_cloud_dict(db.session, pc), "job": jobs.job_dict(job)}
    return out, 202, {"Location": f"/api/v1/point-clouds/{pc.id}"}


@bp.get("/point-clouds/<int:point_cloud_id>")
@bp.auth_required(token_auth, **VIEW)
@bp.output(PointCloudOut)
def get_point_cloud(point_cloud_id: int) -> dict[str, Any]:
    """A cloud's status and, when done, its `fit`, `defects` and image URLs."""
    pc = point_clouds.get_point_cloud(db.session, point_cloud_id)
    return point_clouds.point_cloud_dict(db.session, pc)


def _send(key: str, mimetype: str, filename: str | None = None) -> Response:
    store = storage()
    path = store.local_path(key) if hasattr(store, "local_path") else None
    from flask import send_file

    if path is not None:
        response = send_file(path, mimetype=mimetype, conditional=True, download_name=filename)
    else:
        response = Response(store.get(key), mimetype=mimetype)
    response.headers["Cache-Control"] = "private, max-age=60"
    return response


@bp.get("/point-clouds/<int:point_cloud_id>/unrolled.png")
@bp.auth_required(token_auth, **VIEW)
@bp.input(UnrolledQuery, location="query", arg_name="query")
@bp.doc(responses={200: {"description": "PNG", "content": {"image/png": {}}}})
def unrolled_png(point_cloud_id: int, query: UnrolledQuery) -> Response:
    """Unrolled image (x: chainage, y: angle from the crown): deviation (colour bar, mm) or rgb."""
    return _send(point_clouds.unrolled_key(db.session, point_cloud_id, query.layer), "image/png")


@bp.get("/point-clouds/<int:point_cloud_id>/export.las")
@bp.auth_required(token_auth, **VIEW)
@bp.doc(responses={200: {"description": "LAS 1.4", "content": {"application/vnd.las": {}}}})
def export_las(point_cloud_id: int) -> Response:
    """The cloud with deviation_mm, chainage_m and angle_deg as extra LAS dimensions
    (export_format=las; a LAZ export is at …/export.laz)."""
    key = point_clouds.export_key(db.session, point_cloud_id, "las")
    return _send(key, "application/vnd.las", f"point-cloud-{point_cloud_id}.las")


@bp.get("/point-clouds/<int:point_cloud_id>/export.laz")
@bp.auth_required(token_auth, **VIEW)
@bp.doc(
    responses={
        200: {"description": "LAZ (LAS 1.4 compressed)", "content": {"application/vnd.laszip": {}}}
    }
)
def export_laz(point_cloud_id: int) -> Response:
    """The export_format=laz export: the same records as export.las, compressed."""
    key = point_clouds.export_key(db.session, point_cloud_id, "laz")
    return _send(key, "application/vnd.laszip", f"point-cloud-{point_cloud_id}.laz")
