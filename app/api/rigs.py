"""Camera rigs with constant relative poses, registered jointly per capture (paper 000 eq. 1)."""

from __future__ import annotations

from typing import Any

from flask import Response, current_app, request

from app.api import accepts_multipart, bp
from app.api.inspection_schemas import (
    RigCaptureIn,
    RigCaptureOut,
    RigCapturePhotoIn,
    RigCapturePhotoOut,
    RigIn,
    RigOut,
)
from app.auth import current_principal, token_auth
from app.extensions import db, storage
from services.inspection import capture_photos, rigs

_IMAGE = {"schema": {"type": "string", "format": "binary"}}


@bp.post("/sites/<int:site_id>/rigs")
@bp.auth_required(token_auth, roles=["operator"])
@bp.input(RigIn, location="json", arg_name="body")
@bp.output(RigOut, status_code=201)
def create_rig(site_id: int, body: RigIn) -> dict[str, Any]:
    """Create a rig: cameras with intrinsics and `cam_from_rig` poses."""
    data = body.model_dump()
    return rigs.rig_dict(rigs.create_rig(db.session, site_id, **data))


@bp.get("/rigs/<int:rig_id>")
@bp.auth_required(token_auth, roles=["viewer"])
@bp.output(RigOut)
def get_rig(rig_id: int) -> dict[str, Any]:
    """A rig and its cameras."""
    return rigs.rig_dict(rigs.get_rig(db.session, rig_id))


@bp.post("/rigs/<int:rig_id>/captures")
@bp.auth_required(token_auth, roles=["uploader", "operator"])
@bp.input(RigCaptureIn, location="json", arg_name="body")
@bp.output(RigCaptureOut, status_code=201)
def register_capture(rig_id: int, body: RigCaptureIn) -> dict[str, Any]:
    """Register a capture from 2D–3D keypoints in any camera: rig pose and camera poses."""
    data = body.model_dump()
    capture = rigs.register_capture(
        db.session,
        rig_id,
        data["observations"],
        initial_world_from_rig=data["initial_world_from_rig"],
        max_error_px=body.max_error_px,
        captured_at=body.captured_at,
        created_by=current_principal().name,
    )
    return rigs.capture_dict(capture)


@bp.get("/rig-captures/<int:capture_id>")
@bp.auth_required(token_auth, roles=["viewer"])
@bp.output(RigCaptureOut)
def get_capture(capture_id: int) -> dict[str, Any]:
    """A registered capture: the rig and camera poses and the photos uploaded so far."""
    return rigs.capture_dict(capture_photos.get_capture(db.session, capture_id))


@bp.put("/rig-captures/<int:capture_id>/photos/<int:index>")
@accepts_multipart
@bp.auth_required(token_auth, roles=["uploader", "operator"])
@bp.input(RigCapturePhotoIn, location="form_and_files", arg_name="body")
@bp.output(RigCapturePhotoOut, status_code=201)
@bp.doc(
    responses={
        200: "the same bytes again, or a replaced photo",
        201: "stored",
        404: "no such capture, or the rig has no camera `index`",
        413: "more than PHOTO_MAX_BYTES",
        422: "not an accepted image, or not the rig camera's size",
    }
)
def put_capture_photo(
    capture_id: int, index: int, body: RigCapturePhotoIn
) -> tuple[dict[str, Any], int, dict[str, str]]:
    """Upload rig camera `index`'s photo of the capture (multipart `file`, `exposure`)."""
    limit = current_app.config["PHOTO_MAX_BYTES"]
    try:
        data = body.file.read(limit + 1)
    finally:
        body.file.close()
    photo, created = capture_photos.put_capture_photo(
        db.session,
        storage(),
        capture_id,
        index,
        data,
        max_bytes=limit,
        max_pixels=current_app.config["PHOTO_MAX_PIXELS"],
        exposure=body.exposure,
        uploaded_by=current_principal().name,
    )
    out = capture_photos.photo_dict(photo)
    return out, 201 if created else 200, {"Location": out["url"]}


@bp.get("/rig-captures/<int:capture_id>/photos/<int:index>")
@bp.auth_required(token_auth, roles=["viewer"])
@bp.doc(
    responses={
        200: {
            "description": "the photo's bytes; ETag is its SHA-256",
            "content": {"image/jpeg": _IMAGE, "image/png": _IMAGE, "image/tiff": _IMAGE},
        },
        304: "not modified (If-None-Match)",
    }
)
def get_capture_photo(capture_id: int, index: int) -> Response:
    """The photo rig camera `index` took in the capture."""
    photo = capture_photos.get_capture_photo(db.session, capture_id, index)
    if request.if_none_match and request.if_none_match.contains(photo.sha256):
        response = Response(status=304)
    else:
        response = Response(storage().get(photo.storage_key), mimetype=photo.content_type)
    response.set_etag(photo.sha256)
    response.headers["Cache-Control"] = "private, no-cache"  # a new upload replaces it
    return response
