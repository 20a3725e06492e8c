"""Photos: upload from camera servers, the latest photo for VR clients, history."""

from __future__ import annotations

from typing import Any

from flask import Response, current_app, request

from app.api import accepts_multipart, bp
from app.api.schemas import ImageQuery, PhotoListQuery, PhotoOut, PhotoPage, PhotoUploadIn
from app.auth import current_principal, token_auth
from app.extensions import db, jobs, photo_cache, storage
from services.photos import ingest, serving
from services.photos.serving import Blob
from services.photos.storage import LocalStorage, S3Storage

VIEW = {"roles": ["viewer"]}
UPLOAD = {"roles": ["uploader", "operator"]}

_IMAGE = {"schema": {"type": "string", "format": "binary"}}
_IMAGE_CONTENT = {"image/jpeg": _IMAGE, "image/png": _IMAGE, "image/tiff": _IMAGE}
_HEADERS = {
    "ETag": {"schema": {"type": "string"}, "description": "strong: the content's SHA-256"},
    "Last-Modified": {"schema": {"type": "string"}},
    "Cache-Control": {"schema": {"type": "string"}},
}
IMAGE_RESPONSES = {
    200: {"description": "the image bytes", "content": _IMAGE_CONTENT, "headers": _HEADERS},
    206: {"description": "the requested byte range", "content": _IMAGE_CONTENT},
    302: {
        "description": "`?redirect=true` with S3 storage: the bytes are at the presigned URL "
        "in Location (valid PHOTO_PRESIGN_TTL_S seconds)",
        "headers": _HEADERS,
    },
    304: {"description": "not modified (If-None-Match / If-Modified-Since)"},
    416: {"description": "range not satisfiable"},
}

# The latest photo changes: clients revalidate every time (cheap: a 304 reads no bytes).
LATEST_CACHE = "private, no-cache"
# A photo by id never changes: its URL names immutable content.
IMMUTABLE_CACHE = "private, max-age=31536000, immutable"


def _not_modified(blob: Blob) -> bool:
    if request.if_none_match:
        return request.if_none_match.contains(blob.sha256) or request.if_none_match.star_tag
    ims = request.if_modified_since
    return ims is not None and blob.last_modified.replace(microsecond=0) <= ims


def send_blob(blob: Blob, cache_control: str, *, redirect: bool = False) -> Response:
    """Answer with conditional-request and Range support (RFC 9110); a 304 reads no bytes.
    `redirect` (S3 storage): a 302 to a short-lived presigned URL instead of the bytes."""
    accel = current_app.config.get("PHOTO_ACCEL_REDIRECT")
    store = storage()
    if _not_modified(blob):
        response = Response(status=304)
    elif redirect and isinstance(store, S3Storage):
        ttl = int(current_app.config["PHOTO_PRESIGN_TTL_S"])
        response = Response(status=302)
        response.headers["Location"] = store.presigned_url(blob.storage_key, ttl, blob.content_type)
        cache_control = f"private, max-age={max(0, ttl - 5)}"  # not beyond the URL's life
    elif accel and isinstance(store, LocalStorage):
        # Behind nginx: it sends the file itself, Range included (deploy/nginx, issue 19)
        response = Response(status=200, mimetype=blob.content_type)
        response.headers["X-Accel-Redirect"] = accel + blob.storage_key  # nginx adds Accept-Ranges
    else:
        data = serving.read_bytes(storage(), photo_cache(), blob.storage_key)
        response = Response(data, mimetype=blob.content_type)
    response.set_etag(blob.sha256)
    response.last_modified = blob.last_modified
    response.headers["Cache-Control"] = cache_control
    response.headers["X-Photo-Id"] = str(blob.photo_id)
    response.headers["Content-Location"] = f"/api/v1/photos/{blob.photo_id}"
    if response.status_code in (302, 304) or "X-Accel-Redirect" in response.headers:
        return response
    return response.make_conditional(request, accept_ranges=True, complete_length=blob.size)


@bp.post("/cameras/<int:camera_id>/photos")
@accepts_multipart
@bp.auth_required(token_auth, **UPLOAD)
@bp.input(PhotoUploadIn, location="form_and_files", arg_name="body")
@bp.output(PhotoOut, status_code=201)
@bp.doc(
    responses={
        200: "the same bytes were uploaded before: the existing photo",
        201: "stored",
        413: "more than PHOTO_MAX_BYTES",
        422: "not an accepted image, the wrong size, too many pixels, or a capture time "
        "beyond now + PHOTO_MAX_CLOCK_SKEW_S (the field names form or EXIF)",
    }
)
def upload_photo(camera_id: int, body: PhotoUploadIn) -> tuple[dict[str, Any], int, dict[str, str]]:
    """Upload a photo (multipart `file`, optional `captured_at`); idempotent by content."""
    limit = current_app.config["PHOTO_MAX_BYTES"]
    try:
        data = body.file.read(limit + 1)
    finally:
        body.file.close()  # werkzeug spools parts over 500 kB to a temporary file
    result = ingest.ingest_photo(
        db.session,
        storage(),
        camera_id,
        data,
        captured_at=body.captured_at,
        exposure_s=body.exposure_s,
        uploaded_by=current_principal().name,
        max_bytes=limit,
        max_pixels=current_app.config["PHOTO_MAX_PIXELS"],
        max_clock_skew_s=float(current_app.config["PHOTO_MAX_CLOCK_SKEW_S"]),
        queue=jobs(),
    )
    meta = serving.photo_meta(result.photo)
    return meta, 201 if result.created else 200, {"Location": meta["url"]}


@bp.get("/cameras/<int:camera_id>/photos/latest")
@bp.auth_required(token_auth, **VIEW)
@bp.input(ImageQuery, location="query", arg_name="query")
@bp.doc(responses=IMAGE_RESPONSES)
def latest_photo(camera_id: int, query: ImageQuery) -> Response:
    """The camera's newest photo (by capture time); `?max_side=N` for a kept thumbnail,
    `?undistorted=true` for it without lens distortion."""
    blob = serving.latest_blob(db.session, camera_id)
    blob = serving.image_blob(
        db.session,
        storage(),
        photo_cache(),
        blob,
        max_side=query.max_side,
        undistorted=query.undistorted,
    )
    return send_blob(blob, LATEST_CACHE, redirect=query.redirect)


@bp.get("/photos/<int:photo_id>")
@bp.auth_required(token_auth, **VIEW)
@bp.input(ImageQuery, location="query", arg_name="query")
@bp.doc(responses=IMAGE_RESPONSES)
def get_photo(photo_id: int, query: ImageQuery) -> Response:
    """A photo's bytes (immutable); `?max_side=N` for a kept thumbnail, `?undistorted=true`
    for it without lens distortion (revalidated: it changes with the camera's lens)."""
    blob = serving.photo_blob(db.session, photo_id)
    blob = serving.image_blob(
        db.session,
        storage(),
        photo_cache(),
        blob,
        max_side=query.max_side,
        undistorted=query.undistorted,
    )
    return send_blob(
        blob, LATEST_CACHE if query.undistorted else IMMUTABLE_CACHE, redirect=query.redirect
    )


@bp.get("/photos/<int:photo_id>/meta")
@bp.auth_required(token_auth, **VIEW)
@bp.output(PhotoOut)
def photo_meta(photo_id: int) -> dict[str, Any]:
    """A photo's metadata: size, bit depth, both times, hash."""
    return serving.photo_meta(serving.get_photo(db.session, photo_id))


@bp.get("/cameras/<int:camera_id>/photos")
@bp.auth_required(token_auth, **VIEW)
@bp.input(PhotoListQuery, location="query", arg_name="query")
@bp.output(PhotoPage)
def list_photos(camera_id: int, query: PhotoListQuery) -> dict[str, Any]:
    """A camera's photos, newest capture first, `since` ≤ captured_at < `until`."""
    rows, cursor = serving.list_photos(
        db.session,
        camera_id,
        since=query.since,
        until=query.until,
        limit=query.limit,
        cursor=query.cursor,
    )
    return {"items": [serving.photo_meta(p) for p in rows], "next_cursor": cursor}
