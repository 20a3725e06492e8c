"""Annotations (DESIGN §10): pins from photo pixels or 3D views, their life cycle, exchange
as BCF 3.0 / CSV / JSON; and the site model (glTF/GLB) they are cast onto."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from flask import Response, current_app, request

from app.api import accepts_multipart, bp
from app.api.annotations_schemas import (
    AnnotationOut,
    AnnotationPage,
    AnnotationPatch,
    AnnotationQuery,
    AttachPhotoIn,
    BcfExportQuery,
    CameraAnnotationPage,
    CameraAnnotationQuery,
    ChangeList,
    CommentIn,
    CommentList,
    CommentOut,
    ExportQuery,
    FileIn,
    ImportOut,
    PixelAnnotationIn,
    SiteModelOut,
    WorldAnnotationIn,
)
from app.api.schemas import FrameQuery
from app.auth import current_principal, token_auth
from app.extensions import db, storage
from services.annotations import bcf, bcf_import, exports, service, site_model
from services.annotations.service import ListFilters, NewAnnotation, ViewpointIn
from services.errors import PayloadTooLarge

VIEW = {"roles": ["viewer"]}
EDIT = {"roles": ["operator"]}
BCF_MIMETYPE = "application/vnd.buildingsmart.bcf+zip"  # no registered type; zip inside
_MULTIPART_SLACK = 1 << 20
BCF_MAX_BYTES = 128 * 1024**2


def _body_limit(key: str, default: int) -> Callable[..., Any]:
    """Raise the request-body cap of one upload view to `config[key]` before the form is
    parsed (the exact limit is checked on the file itself)."""

    def decorate(view: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(view)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            request.max_content_length = _limit(key, default) + _MULTIPART_SLACK
            return view(*args, **kwargs)

        return wrapper

    return decorate


def _limit(key: str, default: int) -> int:
    return int(current_app.config.get(key, default))


def _by() -> str:
    return current_principal().name


def _fields(body: Any) -> NewAnnotation:
    return NewAnnotation(
        label=body.label, severity=body.severity, note=body.note, assignee=body.assignee
    )


def _filters(query: Any) -> ListFilters:
    return ListFilters(
        status=query.status,
        severity=query.severity,
        camera_id=query.camera_id,
        assignee=query.assignee,
    )


def _xyz(v: Any) -> tuple[float, float, float]:
    return (v.x, v.y, v.z)


def _read_upload(body: FileIn, limit: int) -> bytes:
    try:
        return body.file.read(limit + 1)
    finally:
        body.file.close()


# ---- site model ---------------------------------------------------------------------------


def _model_limit() -> int:
    return _limit("SITE_MODEL_MAX_BYTES", site_model.DEFAULT_MAX_BYTES)


@bp.put("/sites/<int:site_id>/model")
@accepts_multipart
@_body_limit("SITE_MODEL_MAX_BYTES", site_model.DEFAULT_MAX_BYTES)
@bp.auth_required(token_auth, **EDIT)
@bp.input(FileIn, location="form_and_files", arg_name="body")
@bp.output(SiteModelOut)
@bp.doc(
    responses={
        413: "the file exceeds SITE_MODEL_MAX_BYTES",
        422: "field `file`: not a GLB or glTF 2.0; its JSON nested deeper than 64 levels or "
        "holding NaN, Infinity, 1e999 or an integer of more than 308 digits; a `uri` that is "
        "not a data: URI, in GLB or glTF (the detail names its JSON path, e.g. "
        "buffers[0].uri); no triangles",
    }
)
def put_site_model(site_id: int, body: FileIn) -> dict[str, Any]:
    """Upload the site's 3D model (multipart `file`: GLB, or glTF with embedded buffers; glTF
    frame, y up); kept byte for byte, replaces the previous one."""
    data = _read_upload(body, _model_limit())
    row = site_model.put_model(
        db.session,
        storage(),
        site_id,
        data,
        filename=body.file.filename,
        uploaded_by=_by(),
        max_bytes=_model_limit(),
    )
    return site_model.model_dict(row)


@bp.get("/sites/<int:site_id>/model")
@bp.auth_required(token_auth, **VIEW)
@bp.doc(
    responses={
        200: {
            "description": "the model as uploaded",
            "content": {"model/gltf-binary": {}, "model/gltf+json": {}},
        },
        304: {"description": "not modified (If-None-Match)"},
    }
)
def get_site_model(site_id: int) -> Response:
    """The site's model bytes (ETag = SHA-256) for three.js GLTFLoader or Unity."""
    row = site_model.require_site_model(db.session, site_id)
    if request.if_none_match and request.if_none_match.contains(row.sha256):
        response = Response(status=304)
    else:
        response = Response(storage().get(row.storage_key), mimetype=row.content_type)
    response.set_etag(row.sha256)
    response.headers["Cache-Control"] = "private, no-cache"
    return response


@bp.get("/sites/<int:site_id>/model/meta")
@bp.auth_required(token_auth, **VIEW)
@bp.output(SiteModelOut)
def get_site_model_meta(site_id: int) -> dict[str, Any]:
    """The site model's metadata: format, size, triangles, WCS bounds."""
    return site_model.model_dict(site_model.require_site_model(db.session, site_id))


@bp.delete("/sites/<int:site_id>/model")
@bp.auth_required(token_auth, **EDIT)
@bp.output({}, status_code=204)
def delete_site_model(site_id: int) -> tuple[str, int]:
    """Remove the site's model (pins fall back to the cylinder or the overlay)."""
    site_model.delete_model(db.session, site_id)
    return "", 204


# ---- marking ------------------------------------------------------------------------------


@bp.post("/cameras/<int:camera_id>/annotations")
@bp.auth_required(token_auth, **EDIT)
@bp.input(FrameQuery, location="query", arg_name="query")
@bp.input(PixelAnnotationIn, location="json", arg_name="body")
@bp.output(AnnotationOut, status_code=201)
@bp.doc(responses={409: "the camera is not registered", 422: "pixel outside, no surface hit"})
def mark_pixel(camera_id: int, query: FrameQuery, body: PixelAnnotationIn) -> dict[str, Any]:
    """Mark a pixel of a registered photo: its ray (paper 001 eqs. 7–8) is pinned on the site
    model, else the fitted cylinder, else the overlay plane."""
    row = service.create_from_pixel(
        db.session,
        storage(),
        camera_id,
        body.x,
        body.y,
        _fields(body),
        photo_id=body.photo_id,
        surface=body.surface,
        created_by=_by(),
    )
    return service.present(row, query.frame)


@bp.post("/sites/<int:site_id>/annotations")
@bp.auth_required(token_auth, **EDIT)
@bp.input(FrameQuery, location="query", arg_name="query")
@bp.input(WorldAnnotationIn, location="json", arg_name="body")
@bp.output(AnnotationOut, status_code=201)
def place_in_3d(site_id: int, query: FrameQuery, body: WorldAnnotationIn) -> dict[str, Any]:
    """Place a pin from a 3D view: a `position`, or a `ray` cast on the site model/cylinder,
    in `frame` (body), with an optional viewpoint; answered in `?frame`."""
    vp = body.viewpoint
    viewpoint = (
        ViewpointIn(
            position=_xyz(vp.position),
            vertical_fov_deg=vp.vertical_fov_deg,
            rotation=(vp.rotation.x, vp.rotation.y, vp.rotation.z, vp.rotation.w)
            if vp.rotation
            else None,
            direction=_xyz(vp.direction) if vp.direction else None,
            up=_xyz(vp.up) if vp.up else None,
            aspect_ratio=vp.aspect_ratio,
        )
        if vp
        else None
    )
    row = service.create_in_3d(
        db.session,
        storage(),
        site_id,
        body.frame,
        _fields(body),
        position=_xyz(body.position) if body.position else None,
        ray=(_xyz(body.ray.origin), _xyz(body.ray.direction)) if body.ray else None,
        surface=body.surface,
        viewpoint=viewpoint,
        camera_id=body.camera_id,
        photo_id=body.photo_id,
        created_by=_by(),
    )
    return service.present(row, query.frame)


# ---- reading and life cycle -----------------------------------------------------------------


@bp.get("/sites/<int:site_id>/annotations")
@bp.auth_required(token_auth, **VIEW)
@bp.input(AnnotationQuery, location="query", arg_name="query")
@bp.output(AnnotationPage)
def list_annotations(site_id: int, query: AnnotationQuery) -> dict[str, Any]:
    """The site's pins with the viewpoint each was made from, in `frame` (VR clients)."""
    page = service.list_annotations(
        db.session, site_id, _filters(query), limit=query.limit, cursor=query.cursor
    )
    return {
        "items": [service.present(a, query.frame, comments=False) for a in page.items],
        "next_cursor": page.next_cursor,
    }


@bp.get("/annotations/<int:annotation_id>")
@bp.auth_required(token_auth, **VIEW)
@bp.input(FrameQuery, location="query", arg_name="query")
@bp.output(AnnotationOut)
def get_annotation(annotation_id: int, query: FrameQuery) -> dict[str, Any]:
    """One annotation with its comments and photos."""
    return service.present(service.get_annotation(db.session, annotation_id), query.frame)


@bp.patch("/annotations/<int:annotation_id>")
@bp.auth_required(token_auth, **EDIT)
@bp.input(FrameQuery, location="query", arg_name="query")
@bp.input(AnnotationPatch, location="json", arg_name="body")
@bp.output(AnnotationOut)
def update_annotation(annotation_id: int, query: FrameQuery, body: AnnotationPatch) -> dict:
    """Change label, severity, status (open, in_progress, resolved, verified), assignee, note."""
    changes = body.model_dump(exclude_unset=True)
    for key in ("label", "severity", "status"):
        if key in changes and changes[key] is None:
            changes.pop(key)
    row = service.update_annotation(db.session, annotation_id, changes, by=_by())
    return service.present(row, query.frame)


@bp.delete("/annotations/<int:annotation_id>")
@bp.auth_required(token_auth, **EDIT)
@bp.output({}, status_code=204)
def delete_annotation(annotation_id: int) -> tuple[str, int]:
    """Delete an annotation with its comments, photo links and history."""
    service.delete_annotation(db.session, annotation_id, by=_by())
    return "", 204


@bp.post("/annotations/<int:annotation_id>/comments")
@bp.auth_required(token_auth, **EDIT)
@bp.input(CommentIn, location="json", arg_name="body")
@bp.output(CommentOut, status_code=201)
def add_comment(annotation_id: int, body: CommentIn) -> dict[str, Any]:
    """Comment on an annotation (a BCF comment)."""
    return service.comment_dict(service.add_comment(db.session, annotation_id, body.text, by=_by()))


@bp.get("/annotations/<int:annotation_id>/comments")
@bp.auth_required(token_auth, **VIEW)
@bp.output(CommentList)
def list_comments(annotation_id: int) -> dict[str, Any]:
    """The annotation's comments, oldest first."""
    row = service.get_annotation(db.session, annotation_id)
    return {"items": [service.comment_dict(c) for c in row.comments]}


@bp.post("/annotations/<int:annotation_id>/photos")
@bp.auth_required(token_auth, **EDIT)
@bp.input(FrameQuery, location="query", arg_name="query")
@bp.input(AttachPhotoIn, location="json", arg_name="body")
@bp.output(AnnotationOut, status_code=201)
def attach_photo(annotation_id: int, query: FrameQuery, body: AttachPhotoIn) -> dict[str, Any]:
    """Attach a photo of the site to the annotation (e.g. a later shot of the defect)."""
    link = service.attach_photo(db.session, annotation_id, body.photo_id, by=_by())
    return service.present(link.annotation, query.frame)


@bp.get("/annotations/<int:annotation_id>/history")
@bp.auth_required(token_auth, **VIEW)
@bp.output(ChangeList)
def annotation_history(annotation_id: int) -> dict[str, Any]:
    """Every change: action, {field: [old, new]}, who and when."""
    return {"items": service.history(db.session, annotation_id)}


# ---- exchange ----------------------------------------------------------------------------


def _download(data: bytes | str, mimetype: str, filename: str) -> Response:
    response = Response(data, mimetype=mimetype)
    response.headers["Content-Disposition"] = f'attachment; filename="{filename}"'
    return response


@bp.get("/sites/<int:site_id>/annotations/export.bcf")
@bp.auth_required(token_auth, **VIEW)
@bp.input(BcfExportQuery, location="query", arg_name="query")
@bp.doc(responses={200: {"description": "BCF 3.0 archive", "content": {BCF_MIMETYPE: {}}}})
def export_bcf(site_id: int, query: BcfExportQuery) -> Response:
    """The site's annotations as BCF 3.0 (.bcfzip): topics, comments, viewpoints (WCS)."""
    data = bcf.export_bcf(db.session, storage(), site_id, _filters(query))
    return _download(data, BCF_MIMETYPE, f"site-{site_id}-annotations.bcfzip")


@bp.get("/sites/<int:site_id>/annotations/export.csv")
@bp.auth_required(token_auth, **VIEW)
@bp.input(ExportQuery, location="query", arg_name="query")
@bp.doc(responses={200: {"description": "CSV", "content": {"text/csv": {}}}})
def export_csv(site_id: int, query: ExportQuery) -> Response:
    """The site's annotations as CSV, positions in `frame` and in WCS."""
    text = exports.export_csv(db.session, site_id, query.frame, _filters(query))
    return _download(text, "text/csv", f"site-{site_id}-annotations-{query.frame}.csv")


@bp.get("/sites/<int:site_id>/annotations/export.json")
@bp.auth_required(token_auth, **VIEW)
@bp.input(ExportQuery, location="query", arg_name="query")
@bp.doc(responses={200: {"description": "JSON", "content": {"application/json": {}}}})
def export_json(site_id: int, query: ExportQuery) -> Response:
    """The site's annotations as one JSON document in `frame`."""
    text = exports.export_json(db.session, site_id, query.frame, _filters(query))
    return _download(text, "application/json", f"site-{site_id}-annotations-{query.frame}.json")


@bp.post("/sites/<int:site_id>/annotations/import")
@accepts_multipart
@_body_limit("BCF_MAX_BYTES", BCF_MAX_BYTES)
@bp.auth_required(token_auth, **EDIT)
@bp.input(FileIn, location="form_and_files", arg_name="body")
@bp.output(ImportOut)
@bp.doc(
    responses={
        413: "the file exceeds BCF_MAX_BYTES, a member unpacks past 64 MiB, all past 512 MiB",
        422: "field `file`, the detail naming the member and element: an unreadable archive "
        "or member (bad CRC, corrupt, truncated, encrypted), XML not well-formed or with a "
        "DTD, a NUL or a string longer than its column (Title 200, authors and AssignedTo "
        "120, Description and comments 20,000), a date with no UTC value, a number not "
        "finite or beyond ±1e9 m, a sidecar that is not strict JSON or holds values we do "
        "not write. Nothing is imported then.",
    }
)
def import_bcf(site_id: int, body: FileIn) -> dict[str, Any]:
    """Import a BCF 2.1/3.0 archive (multipart `file`): topics matched by GUID are updated,
    new ones created; topics without a pin are reported as skipped; `unchanged` when pin and
    viewpoint agree within 1e-9 m and 1e-12 per unit-vector component."""
    limit = _limit("BCF_MAX_BYTES", BCF_MAX_BYTES)
    data = _read_upload(body, limit)
    if len(data) > limit:
        raise PayloadTooLarge(f"the BCF file exceeds {limit:,} bytes", field="file")
    return bcf_import.import_bcf(db.session, storage(), site_id, data, by=_by())


# ---- pins on a camera's photos ------------------------------------------------------------


@bp.get("/cameras/<int:camera_id>/annotations")
@bp.auth_required(token_auth, **VIEW)
@bp.input(CameraAnnotationQuery, location="query", arg_name="query")
@bp.output(CameraAnnotationPage)
@bp.doc(responses={409: "the camera is not registered"})
def camera_annotations(camera_id: int, query: CameraAnnotationQuery) -> dict[str, Any]:
    """The pins of the camera's site with `pixel` reprojected through THIS camera's current
    registration (null behind it; `in_image` when on the photo; `occluded` when the site
    model hides it from this camera), to draw them on its photos."""
    filters = ListFilters(status=query.status, severity=query.severity, assignee=query.assignee)
    seen = service.reproject_on_camera(db.session, storage(), camera_id, filters)
    reg = seen.registration
    return {
        "camera_id": seen.camera.id,
        "site_id": seen.camera.asset.site_id,
        "registration_id": reg.id,
        "width": float(reg.intrinsics["width"]),
        "height": float(reg.intrinsics["height"]),
        "items": [service.present_on_camera(pin, query.frame) for pin in seen.items],
    }
