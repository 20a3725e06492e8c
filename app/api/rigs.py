"""Camera rigs with constant relative poses, registered jointly per capture (paper 000 eq. 1)."""

from __future__ import annotations

from typing import Any

from app.api import bp
from app.api.inspection_schemas import RigCaptureIn, RigCaptureOut, RigIn, RigOut
from app.auth import current_principal, token_auth
from app.extensions import db
from services.inspection import rigs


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
