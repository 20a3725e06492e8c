"""The photos of a rig capture (issue 16): one per rig camera, uploaded after the capture is
registered, read back as images by dense reconstruction and the 360° tours.

An upload is checked like a camera photo (services/photos/ingest.py: size cap before
anything, the header's format, pixel count and the rig camera's size before decoding, then a
full decode) and stored atomically under `rig-captures/<capture id>/` by content; a new
photo for the same camera replaces the row, and the replaced file is removed once the
replacement committed (the rolled-back file once nothing committed uses it)."""

from __future__ import annotations

import hashlib
from typing import Any

import cv2
import numpy as np
from sqlalchemy.orm import Session

from models import RigCapture, RigCapturePhoto
from services import uow
from services.catalog import get_row
from services.errors import InvalidInput, NotFound, PayloadTooLarge
from services.photos.ingest import inspect_image, remove_unless_referenced
from services.photos.storage import Storage, content_key


def get_capture(session: Session, capture_id: int) -> RigCapture:
    capture = get_row(session, RigCapture, capture_id)
    if capture is None:
        raise NotFound(f"rig capture {capture_id} does not exist")
    return capture


def _rig_camera(capture: RigCapture, index: int) -> Any:
    cams = capture_rig_cameras(capture)
    if not 0 <= index < len(cams):
        raise NotFound(
            f"rig {capture.rig_id} has no camera {index} (its cameras are 0…{len(cams) - 1})"
        )
    return cams[index]


def capture_rig_cameras(capture: RigCapture) -> list[Any]:
    return list(capture.rig.cameras)


def put_capture_photo(
    session: Session,
    storage: Storage,
    capture_id: int,
    index: int,
    data: bytes,
    *,
    max_bytes: int,
    max_pixels: int,
    exposure: float | None = None,
    uploaded_by: str | None = None,
) -> tuple[RigCapturePhoto, bool]:
    """Store rig camera `index`'s photo of a capture; (row, created). The same bytes again
    answer the existing row (created False); other bytes replace it."""
    capture = get_capture(session, capture_id)
    cam = _rig_camera(capture, index)
    if len(data) > max_bytes:
        raise PayloadTooLarge(
            f"the photo has {len(data):,} bytes; the limit is {max_bytes:,}", field="file"
        )
    if exposure is not None and not (np.isfinite(exposure) and exposure > 0):
        raise InvalidInput("exposure must be a positive number", field="exposure")

    def check_size(width: int, height: int) -> None:
        if (width, height) != (cam.width, cam.height):
            raise InvalidInput(
                f"the photo is {width}×{height}; rig camera {index} ({cam.name}) takes "
                f"{cam.width}×{cam.height}",
                field="file",
            )

    sha = hashlib.sha256(data).hexdigest()
    existing = next((p for p in capture.photos if p.camera_index == index), None)
    if existing is not None and existing.sha256 == sha:
        if exposure is not None and exposure != existing.exposure:
            existing.exposure = exposure
            session.flush()
        return existing, False
    image = inspect_image(data, max_pixels=max_pixels, check_size=check_size)
    if _decode(data) is None:
        raise InvalidInput("OpenCV cannot decode this image", field="file")
    key = content_key(sha, image.ext, prefix=f"rig-captures/{capture.id}")
    already_stored = storage.exists(key)
    storage.put(key, data)  # atomic: temp file, fsync, rename
    if not already_stored:
        uow.on_rollback(
            session,
            lambda: remove_unless_referenced(session, storage, key, RigCapturePhoto.storage_key),
        )
    fields = {
        "storage_key": key,
        "content_type": image.content_type,
        "sha256": sha,
        "width": image.width,
        "height": image.height,
        "bytes": len(data),
        "exposure": exposure,
        "uploaded_by": uploaded_by,
    }
    if existing is None:
        photo = RigCapturePhoto(rig_capture_id=capture.id, camera_index=index, **fields)
        capture.photos.append(photo)
        created = True
    else:
        old_key = existing.storage_key
        for name, value in fields.items():
            setattr(existing, name, value)
        photo, created = existing, False
        if old_key != key:
            uow.after_commit(
                session,
                lambda: remove_unless_referenced(
                    session, storage, old_key, RigCapturePhoto.storage_key
                ),
            )
    session.flush()
    return photo, created


def get_capture_photo(session: Session, capture_id: int, index: int) -> RigCapturePhoto:
    capture = get_capture(session, capture_id)
    _rig_camera(capture, index)
    photo = next((p for p in capture.photos if p.camera_index == index), None)
    if photo is None:
        raise NotFound(f"rig capture {capture.id} has no photo from camera {index} yet")
    return photo


def _decode(data: bytes) -> np.ndarray | None:
    """BGR uint8 (16-bit scaled down, grey and alpha made BGR), or None."""
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        return None
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


def photo_image(storage: Storage, photo: RigCapturePhoto) -> np.ndarray:
    img = _decode(storage.get(photo.storage_key))
    if img is None:  # checked at upload: only a damaged store gets here
        raise InvalidInput(f"the stored photo {photo.storage_key} cannot be decoded")
    return img


def capture_images(
    session: Session, storage: Storage, capture_id: int, *, indices: list[int] | None = None
) -> list[np.ndarray]:
    """The capture's photos as BGR uint8 arrays in rig camera order (or `indices`' order);
    InvalidInput (field `photos`) names the cameras without a photo."""
    capture = get_capture(session, capture_id)
    n = len(capture_rig_cameras(capture))
    wanted = list(range(n)) if indices is None else list(indices)
    by_index = {p.camera_index: p for p in capture.photos}
    missing = [i for i in wanted if i not in by_index]
    if missing:
        raise InvalidInput(
            f"rig capture {capture.id} has no photo from camera(s) {missing}", field="photos"
        )
    return [photo_image(storage, by_index[i]) for i in wanted]


def photo_dict(photo: RigCapturePhoto) -> dict[str, Any]:
    return {
        "id": photo.id,
        "camera_index": photo.camera_index,
        "url": f"/api/v1/rig-captures/{photo.rig_capture_id}/photos/{photo.camera_index}",
        "sha256": photo.sha256,
        "content_type": photo.content_type,
        "width": photo.width,
        "height": photo.height,
        "bytes": photo.bytes,
        "exposure": photo.exposure,
        "uploaded_by": photo.uploaded_by,
        "created_at": photo.created_at,
    }
