"""Photos out: the latest photo of a camera in one indexed lookup, immutable bytes cached in
memory by content hash, thumbnails made once and kept, history with a keyset cursor."""

from __future__ import annotations

import datetime as dt
import hashlib
import io
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from PIL import Image
from sqlalchemy import and_, or_, select, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from models import Photo, Thumbnail
from models.base import UTCDateTime
from services.catalog import MAX_ID, get_camera
from services.errors import InvalidInput, NotFound
from services.geometry.calibrated import distortion_vector, has_distortion, undistort_image
from services.photos.storage import Storage, StorageKeyNotFound, content_key


@dataclass(frozen=True)
class Blob:
    """What the web layer needs to answer for a stored image, without its bytes."""

    photo_id: int
    storage_key: str
    sha256: str
    content_type: str
    size: int
    last_modified: dt.datetime


_BLOB_COLUMNS = (
    Photo.id,
    Photo.storage_key,
    Photo.sha256,
    Photo.content_type,
    Photo.bytes,
    Photo.received_at,
)


# The hot path of every VR client: one primary-key join, as a plain statement (no ORM and no
# SQL compilation per call).
_LATEST_SQL = text(
    "SELECT p.id, p.storage_key, p.sha256, p.content_type, p.bytes, p.received_at "
    "FROM cameras c JOIN photos p ON p.id = c.latest_photo_id WHERE c.id = :camera_id"
)
_RECEIVED_AT = UTCDateTime()


def latest_blob(session: Session, camera_id: int) -> Blob:
    """The newest photo (by capture time) of a camera: one query on the hot path."""
    row = None
    if 0 < camera_id <= MAX_ID:
        row = session.connection().execute(_LATEST_SQL, {"camera_id": camera_id}).first()
    if row is None:
        get_camera(session, camera_id)  # 404 for an unknown camera
        raise NotFound(f"camera {camera_id} has no photo yet")
    pid, key, sha, ctype, size, received = row
    received = _RECEIVED_AT.process_result_value(_as_datetime(received), None)
    return Blob(pid, key, sha, ctype, size, received)


def _as_datetime(value: Any) -> dt.datetime:
    # SQLite hands back text for a plain statement; PostgreSQL a datetime.
    return value if isinstance(value, dt.datetime) else dt.datetime.fromisoformat(value)


def photo_blob(session: Session, photo_id: int) -> Blob:
    row = None
    if 0 < photo_id <= MAX_ID:
        row = session.execute(select(*_BLOB_COLUMNS).where(Photo.id == photo_id)).first()
    if row is None:
        raise NotFound(f"photo {photo_id} does not exist")
    return Blob(*row)


def get_photo(session: Session, photo_id: int) -> Photo:
    photo = session.get(Photo, photo_id) if 0 < photo_id <= MAX_ID else None
    if photo is None:
        raise NotFound(f"photo {photo_id} does not exist")
    return photo


class BytesCache:
    """A small LRU of immutable, content-addressed objects (key → bytes), thread-safe.
    Photos never change under a key, so nothing here can go stale."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[str, bytes] = OrderedDict()
        self._size = 0
        self._lock = threading.Lock()

    def get(self, key: str) -> bytes | None:
        with self._lock:
            data = self._items.get(key)
            if data is not None:
                self._items.move_to_end(key)
            return data

    def put(self, key: str, data: bytes) -> None:
        if len(data) > self.max_bytes // 4:
            return  # one huge object must not evict everything
        with self._lock:
            if key in self._items:
                return
            self._items[key] = data
            self._size += len(data)
            while self._size > self.max_bytes and self._items:
                _, old = self._items.popitem(last=False)
                self._size -= len(old)


def read_bytes(storage: Storage, cache: BytesCache | None, key: str) -> bytes:
    data = cache.get(key) if cache is not None else None
    if data is None:
        try:
            data = storage.get(key)
        except StorageKeyNotFound as exc:
            raise NotFound(
                "the photo's file is missing from storage (run `flask photos sweep`)"
            ) from exc
        if cache is not None:
            cache.put(key, data)
    return data


# ---- thumbnails --------------------------------------------------------------------------

THUMB_MIN, THUMB_MAX = 16, 8192


def _to_8bit(img: Image.Image) -> Image.Image:
    """A display version: 16-bit (thermal) images are stretched between the 0.5th and 99.5th
    percentiles, colour stays colour."""
    if img.mode in ("RGB", "L"):
        return img
    if img.mode in ("RGBA", "P", "LA", "CMYK", "YCbCr"):
        return img.convert("RGB")
    arr = np.asarray(img, dtype=np.float64)
    lo, hi = np.percentile(arr, [0.5, 99.5])
    scaled = np.clip((arr - lo) / max(hi - lo, 1e-9) * 255.0, 0, 255).astype(np.uint8)
    return Image.fromarray(scaled, mode="L")


def make_thumbnail(data: bytes, max_side: int) -> tuple[bytes, int, int]:
    with Image.open(io.BytesIO(data)) as img:
        img.load()
        small = _to_8bit(img)
        small.thumbnail((max_side, max_side), Image.Resampling.LANCZOS)
        out = io.BytesIO()
        small.save(out, format="JPEG", quality=85, optimize=True)
        return out.getvalue(), small.width, small.height


def thumbnail_blob(
    session: Session, storage: Storage, cache: BytesCache | None, blob: Blob, max_side: int
) -> Blob:
    """The photo scaled so its longer side is `max_side`, made once and kept; the photo itself
    when it is no larger."""
    if not THUMB_MIN <= max_side <= THUMB_MAX:
        raise InvalidInput(
            f"max_side must lie in [{THUMB_MIN}, {THUMB_MAX}]", field="query.max_side"
        )
    photo = session.get(Photo, blob.photo_id)
    if photo is None:
        raise NotFound(f"photo {blob.photo_id} does not exist")
    if max_side >= max(photo.width, photo.height):
        return blob
    thumb = session.scalar(
        select(Thumbnail).where(Thumbnail.photo_id == photo.id, Thumbnail.max_side == max_side)
    )
    if thumb is None:
        data, w, h = make_thumbnail(read_bytes(storage, cache, blob.storage_key), max_side)
        sha = hashlib.sha256(data).hexdigest()
        key = content_key(sha, "jpg", prefix=f"thumbnails/{photo.camera_id}")
        storage.put(key, data)
        try:
            with session.begin_nested():
                thumb = Thumbnail(
                    photo_id=photo.id,
                    max_side=max_side,
                    storage_key=key,
                    sha256=sha,
                    content_type="image/jpeg",
                    width=w,
                    height=h,
                    bytes=len(data),
                )
                session.add(thumb)
        except IntegrityError:  # another request made it first: use theirs
            thumb = session.scalar(
                select(Thumbnail).where(
                    Thumbnail.photo_id == photo.id, Thumbnail.max_side == max_side
                )
            )
            if thumb is None:
                raise
    return Blob(
        photo.id,
        thumb.storage_key,
        thumb.sha256,
        thumb.content_type,
        thumb.bytes,
        photo.received_at,
    )


# ---- undistorted photos ------------------------------------------------------------------

UNDISTORT_VERSION = "1"  # bump when the undistortion or its encoding changes
_ENCODINGS = {
    "image/jpeg": (".jpg", "jpg", [cv2.IMWRITE_JPEG_QUALITY, 95]),
    "image/png": (".png", "png", []),
    "image/tiff": (".tiff", "tiff", []),
}


def lens_of(photo: Photo) -> tuple[np.ndarray, np.ndarray, int, int] | None:
    """(K, distortion (5,), width, height) the photo's overlay is posed with: the camera's
    current registration's intrinsics, else the camera's known intrinsics; None without
    distortion (the photo is already a pinhole image)."""
    camera = photo.camera
    reg = camera.current_registration
    intr = reg.intrinsics if reg is not None else camera.intrinsics
    if not intr:
        return None
    dist = distortion_vector(intr)
    if not has_distortion(dist):
        return None
    K = np.array([[intr["fx"], 0.0, intr["cx"]], [0.0, intr["fy"], intr["cy"]], [0.0, 0.0, 1.0]])
    return K, dist, int(intr.get("width", camera.width)), int(intr.get("height", camera.height))


def undistorted_blob(
    session: Session, storage: Storage, cache: BytesCache | None, blob: Blob
) -> Blob:
    """The photo undistorted with its camera's lens (`undistort_image`), made once and kept
    under a key derived from the photo's hash and the lens; the photo itself when the camera
    has no distortion. Its ETag is that derived hash, so it differs from the photo's."""
    photo = session.get(Photo, blob.photo_id)
    if photo is None:
        raise NotFound(f"photo {blob.photo_id} does not exist")
    lens = lens_of(photo)
    if lens is None:
        return blob
    K, dist, width, height = lens
    if (photo.width, photo.height) != (width, height):
        raise InvalidInput(
            f"the photo is {photo.width}×{photo.height} but its camera's intrinsics are for "
            f"{width}×{height}",
            field="query.undistorted",
        )
    ext, suffix, params = _ENCODINGS.get(photo.content_type, (".png", "png", []))
    content_type = photo.content_type if photo.content_type in _ENCODINGS else "image/png"
    lens_text = ",".join(repr(float(v)) for v in (*K[:2].ravel(), *dist))
    digest = hashlib.sha256(
        f"undistorted v{UNDISTORT_VERSION}|{photo.sha256}|{lens_text}".encode()
    ).hexdigest()
    key = content_key(digest, suffix, prefix=f"undistorted/{photo.camera_id}")
    if storage.exists(key):
        size = storage.size(key)
    else:
        source = read_bytes(storage, cache, blob.storage_key)
        image = cv2.imdecode(np.frombuffer(source, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise InvalidInput("the stored photo cannot be decoded", field="query.undistorted")
        ok, encoded = cv2.imencode(ext, undistort_image(image, K, dist), params)
        if not ok:
            raise InvalidInput("the undistorted photo cannot be encoded", field="query.undistorted")
        data = encoded.tobytes()
        storage.put(key, data)  # atomic; a concurrent request writes the same bytes
        size = len(data)
    return Blob(photo.id, key, digest, content_type, size, photo.received_at)


def image_blob(
    session: Session,
    storage: Storage,
    cache: BytesCache | None,
    blob: Blob,
    *,
    max_side: int | None,
    undistorted: bool,
) -> Blob:
    """The photo, a kept thumbnail of it (`max_side`) or its undistorted version."""
    if undistorted and max_side:
        raise InvalidInput("max_side cannot be combined with undistorted", field="query.max_side")
    if undistorted:
        return undistorted_blob(session, storage, cache, blob)
    if max_side:
        return thumbnail_blob(session, storage, cache, blob, max_side)
    return blob


# ---- history -----------------------------------------------------------------------------


_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)


def _encode(photo: Photo) -> str:
    micros = (photo.captured_at - _EPOCH) // dt.timedelta(microseconds=1)
    return f"{micros}_{photo.id}"


def _decode(cursor: str) -> tuple[dt.datetime, int]:
    micros, _, pid = cursor.partition("_")
    if not (micros.isdigit() and pid.isdigit()):
        raise InvalidInput("cursor must be the next_cursor of a previous page", field="cursor")
    return _EPOCH + dt.timedelta(microseconds=int(micros)), int(pid)


def _utc(when: dt.datetime) -> dt.datetime:
    return when.replace(tzinfo=dt.UTC) if when.tzinfo is None else when.astimezone(dt.UTC)


def list_photos(
    session: Session,
    camera_id: int,
    *,
    since: dt.datetime | None,
    until: dt.datetime | None,
    limit: int,
    cursor: str | None,
) -> tuple[list[Photo], str | None]:
    """Photos of a camera, newest capture first; `since` ≤ captured_at < `until`."""
    get_camera(session, camera_id)
    stmt = select(Photo).where(Photo.camera_id == camera_id)
    if since is not None:
        stmt = stmt.where(Photo.captured_at >= _utc(since))
    if until is not None:
        stmt = stmt.where(Photo.captured_at < _utc(until))
    if since is not None and until is not None and _utc(since) >= _utc(until):
        raise InvalidInput("since must be earlier than until", field="query.since")
    if cursor:
        at, pid = _decode(cursor)
        stmt = stmt.where(
            or_(Photo.captured_at < at, and_(Photo.captured_at == at, Photo.id < pid))
        )
    rows = list(
        session.scalars(stmt.order_by(Photo.captured_at.desc(), Photo.id.desc()).limit(limit + 1))
    )
    more = len(rows) > limit
    rows = rows[:limit]
    return rows, (_encode(rows[-1]) if more and rows else None)


def photo_meta(photo: Photo) -> dict[str, Any]:
    return {
        "id": photo.id,
        "camera_id": photo.camera_id,
        "sha256": photo.sha256,
        "content_type": photo.content_type,
        "width": photo.width,
        "height": photo.height,
        "bit_depth": photo.bit_depth,
        "channels": photo.channels,
        "bytes": photo.bytes,
        "captured_at": photo.captured_at,
        "captured_at_source": photo.captured_at_source,
        "received_at": photo.received_at,
        "exposure_s": photo.exposure_s,
        "uploaded_by": photo.uploaded_by,
        "url": f"/api/v1/photos/{photo.id}",
        "thumbnails": sorted(t.max_side for t in photo.thumbnails),
    }
