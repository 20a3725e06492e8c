"""HDR bracket sets: several exposures of one camera merged into one photo (paper 000)."""

from __future__ import annotations

from typing import Any

from flask import current_app, request

from app.api import accepts_multipart, bp
from app.api.inspection_schemas import HdrSetOut, HdrUploadIn
from app.auth import current_principal, token_auth
from app.extensions import db, storage
from services.inspection import hdr


@bp.post("/cameras/<int:camera_id>/hdr")
@accepts_multipart
@bp.auth_required(token_auth, roles=["uploader", "operator"])
@bp.input(HdrUploadIn, location="form_and_files", arg_name="body")
@bp.output(HdrSetOut, status_code=201)
def upload_hdr(camera_id: int, body: HdrUploadIn) -> tuple[dict[str, Any], int, dict[str, str]]:
    """Upload brackets (`file` × n, `exposure_s` × n) → merged 8- and 16-bit photos."""
    limit = current_app.config["PHOTO_MAX_BYTES"]
    brackets = [f.read(limit + 1) for f in body.file]
    hdr_set = hdr.create_hdr_set(
        db.session,
        storage(),
        camera_id,
        brackets,
        request.form.getlist("exposure_s"),
        method=body.method,
        align_brackets=body.align,
        recalibrate=body.recalibrate,
        captured_at=body.captured_at,
        uploaded_by=current_principal().name,
        max_bytes=limit,
        max_pixels=current_app.config["PHOTO_MAX_PIXELS"],
        max_clock_skew_s=float(current_app.config["PHOTO_MAX_CLOCK_SKEW_S"]),
    )
    out = hdr.hdr_set_dict(db.session, hdr_set)
    return out, 201, {"Location": out["photo"]["url"]}
