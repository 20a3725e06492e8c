"""Cameras, their keypoints, calibration and registrations."""

from __future__ import annotations

from typing import Any

from flask import Response, current_app, request

from app.api import bp, presenters
from app.api.focal_scan_schemas import FocalScanOut, FocalScanQuery
from app.api.schemas import (
    CalibrateIn,
    CameraIn,
    CameraListQuery,
    CameraOut,
    CameraPage,
    CameraPatch,
    FramePageQuery,
    FrameQuery,
    KeypointList,
    KeypointsIn,
    QualityIn,
    QualityOut,
    RegistrationOut,
    RegistrationPage,
)
from app.auth import current_principal, token_auth
from app.extensions import db
from services import catalog, registration, registration_serving
from services.registration import CalibrationRequest, Viewer

VIEW = {"roles": ["viewer"]}
EDIT = {"roles": ["operator"]}


@bp.post("/assets/<int:asset_id>/cameras")
@bp.auth_required(token_auth, **EDIT)
@bp.input(CameraIn, location="json", arg_name="body")
@bp.output(CameraOut, status_code=201)
def create_camera(asset_id: int, body: CameraIn) -> dict[str, Any]:
    """Create a camera (one fixed view; a PTZ preset is its own camera) of an asset."""
    data = body.model_dump()
    return presenters.camera(catalog.create_camera(db.session, asset_id, **data))


@bp.get("/cameras")
@bp.auth_required(token_auth, **VIEW)
@bp.input(CameraListQuery, location="query", arg_name="query")
@bp.output(CameraPage)
def list_cameras(query: CameraListQuery) -> dict[str, Any]:
    """List cameras, optionally of one asset or site."""
    page = catalog.list_cameras(
        db.session,
        limit=query.limit,
        cursor=query.cursor,
        asset_id=query.asset_id,
        site_id=query.site_id,
    )
    return presenters.page(page, presenters.camera)


@bp.get("/cameras/<int:camera_id>")
@bp.auth_required(token_auth, **VIEW)
@bp.output(CameraOut)
def get_camera(camera_id: int) -> dict[str, Any]:
    """One camera."""
    return presenters.camera(catalog.get_camera(db.session, camera_id))


@bp.patch("/cameras/<int:camera_id>")
@bp.auth_required(token_auth, **EDIT)
@bp.input(CameraPatch, location="json", arg_name="body")
@bp.output(CameraOut)
def update_camera(camera_id: int, body: CameraPatch) -> dict[str, Any]:
    """Change a camera; `intrinsics: null` goes back to finding f."""
    changes = body.model_dump(exclude_unset=True)
    for key in ("name", "mode", "width", "height", "dav_threshold_px"):
        if key in changes and changes[key] is None:
            changes.pop(key)
    return presenters.camera(catalog.update_camera(db.session, camera_id, changes))


@bp.put("/cameras/<int:camera_id>/keypoints")
@bp.auth_required(token_auth, **EDIT)
@bp.input(KeypointsIn, location="json", arg_name="body")
@bp.output(KeypointList)
def put_keypoints(camera_id: int, body: KeypointsIn) -> dict[str, Any]:
    """Replace the camera's keypoints: pixels named like the asset's model keypoints."""
    points = [(p.name, p.x, p.y) for p in body.root]
    limit = current_app.config["MAX_KEYPOINTS"]
    return {"items": catalog.replace_keypoints(db.session, camera_id, points, max_keypoints=limit)}


@bp.get("/cameras/<int:camera_id>/keypoints")
@bp.auth_required(token_auth, **VIEW)
@bp.output(KeypointList)
def get_keypoints(camera_id: int) -> dict[str, Any]:
    """The camera's keypoints."""
    return {"items": catalog.keypoints(db.session, camera_id)}


@bp.post("/cameras/<int:camera_id>/calibrate")
@bp.auth_required(token_auth, **EDIT)
@bp.input(FrameQuery, location="query", arg_name="query")
@bp.input(CalibrateIn, location="json", arg_name="body")
@bp.output(RegistrationOut, status_code=201)
def calibrate(camera_id: int, query: FrameQuery, body: CalibrateIn) -> dict[str, Any]:
    """Find f and the pose from the keypoints; the result becomes the current registration."""
    reg = registration.calibrate_camera(
        db.session,
        camera_id,
        CalibrationRequest(**body.model_dump()),
        created_by=current_principal().name,
    )
    return registration.present_registration(reg, query.frame)


@bp.get("/cameras/<int:camera_id>/focal-scan")
@bp.auth_required(token_auth, **VIEW)
@bp.input(FocalScanQuery, location="query", arg_name="query")
@bp.output(FocalScanOut)
@bp.doc(
    description="d_pnp (paper 001 eq. 15) with the pose re-solved by PnP ITERATIVE at `n` "
    "focal scales evenly spaced over [f_min, f_max]: the objective the ternary search "
    "(Algorithm 1) minimises, as in the paper's Fig. 14. Uses the camera's saved keypoints, or "
    "with `registration_id` those that registration kept (its outliers left out); "
    "422 (field `keypoints`) when fewer than 4 match model keypoints."
)
def focal_scan(camera_id: int, query: FocalScanQuery) -> dict[str, Any]:
    """d_pnp against the focal length scale over a range (paper 001 Fig. 14)."""
    return registration.focal_scan(
        db.session,
        camera_id,
        f_min=query.f_min,
        f_max=query.f_max,
        n=query.n,
        registration_id=query.registration_id,
    )


REGISTRATION_CACHE = "private, no-cache"  # a new calibration may come at any time
REGISTRATION_HEADERS = {
    "ETag": {
        "schema": {"type": "string"},
        "description": "strong: changes with the registration, the frame and the site's "
        "axis mapping; send it back in If-None-Match",
    },
    "Cache-Control": {"schema": {"type": "string"}},
}


@bp.get("/cameras/<int:camera_id>/registration")
@bp.auth_required(token_auth, **VIEW)
@bp.input(FrameQuery, location="query", arg_name="query")
@bp.output(RegistrationOut)
@bp.doc(
    responses={
        200: {"description": "the current registration", "headers": REGISTRATION_HEADERS},
        304: {"description": "not modified (If-None-Match matched): no body"},
    }
)
def get_registration(camera_id: int, query: FrameQuery) -> Response:
    """The current registration, posed in the requested frame (default unity)."""
    version = registration_serving.current_version(db.session, camera_id, query.frame)
    return registration_response(version)


def presented_registration(version: registration_serving.RegistrationVersion) -> bytes:
    """The serialised body of `version`, from this process's cache or built once."""
    cache = current_app.extensions["registration_cache"]
    body: bytes | None = cache.get(version.etag)
    if body is None:
        reg = registration_serving.registration_of(db.session, version)
        data = RegistrationOut.model_validate(registration.present_registration(reg, version.frame))
        body = current_app.json.dumps(data.model_dump(mode="json", by_alias=True)).encode()
        cache.put(version.etag, body)
    return body


def registration_response(version: registration_serving.RegistrationVersion) -> Response:
    """200 with the body, or 304 when the client's If-None-Match names this version."""
    if request.if_none_match.contains(version.etag) or request.if_none_match.star_tag:
        response = Response(status=304)
    else:
        response = Response(presented_registration(version), mimetype="application/json")
    response.set_etag(version.etag)
    response.headers["Cache-Control"] = REGISTRATION_CACHE
    response.headers["X-Registration-Id"] = str(version.registration_id)
    return response


@bp.get("/cameras/<int:camera_id>/registrations")
@bp.auth_required(token_auth, **VIEW)
@bp.input(FramePageQuery, location="query", arg_name="query")
@bp.output(RegistrationPage)
def list_registrations(camera_id: int, query: FramePageQuery) -> dict[str, Any]:
    """Every calibration run of the camera, newest first."""
    page = registration.list_registrations(
        db.session, camera_id, limit=query.limit, cursor=query.cursor
    )
    return presenters.page(page, lambda r: registration.present_registration(r, query.frame))


@bp.post("/cameras/<int:camera_id>/registration/quality")
@bp.auth_required(token_auth, **VIEW)
@bp.input(QualityIn, location="json", arg_name="body")
@bp.output(QualityOut)
def registration_quality(camera_id: int, body: QualityIn) -> dict[str, Any]:
    """d_av, dx_pct, dy_pct (paper 001 eqs. 19–21) for a viewer camera."""
    v = body.viewer
    viewer = Viewer(
        position=(v.position.x, v.position.y, v.position.z),
        rotation=(v.rotation.x, v.rotation.y, v.rotation.z, v.rotation.w),
        vertical_fov_deg=v.vertical_fov_deg,
        viewport_width=v.viewport.width,
        viewport_height=v.viewport.height,
    )
    return registration.registration_quality(db.session, camera_id, body.frame, viewer)
