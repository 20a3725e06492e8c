"""Photos in from the field: validate by decoding, store atomically, record, announce.

Order of a write (issue 3): bytes → temporary file → fsync → rename (storage.put) → row
flushed → the request commits. If the transaction rolls back, the file is removed again
unless a committed row uses it; a crash between rename and commit leaves an orphan file that
`flask photos sweep` removes.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import io
import logging
import zoneinfo
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from PIL import Image, UnidentifiedImageError
from sqlalchemy import and_, or_, select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from models import Camera, Photo
from services import uow
from services.catalog import get_camera
from services.errors import InvalidInput, PayloadTooLarge
from services.photos.storage import Storage, content_key

log = logging.getLogger(__name__)

# Pillow's own decompression-bomb check warns (or raises) from inside Image.open, based on a
# process-wide limit; we check the header's pixel count ourselves against the configured
# limit instead, which is thread-safe and gives a clear 422.
Image.MAX_IMAGE_PIXELS = None

# A capture time may run this far ahead of the server's clock (camera clocks drift); the
# app's PHOTO_MAX_CLOCK_SKEW_S overrides it.
DEFAULT_MAX_CLOCK_SKEW_S = 300.0

FORMATS = {
    "JPEG": ("image/jpeg", "jpg"),
    "PNG": ("image/png", "png"),
    "TIFF": ("image/tiff", "tif"),
}
_EXIF_IFD = 0x8769
_DATETIME_ORIGINAL = 36867
_OFFSET_TIME_ORIGINAL = 36881
_DATETIME = 306


@dataclass(frozen=True)
class DecodedImage:
    format: str
    content_type: str
    ext: str
    width: int
    height: int
    bit_depth: int
    channels: int
    exif_captured_at: dt.datetime | None  # aware if the EXIF carried an offset, else naive
    exif_tag: str | None = None  # the EXIF tag it came from: DateTimeOriginal or DateTime


def _bit_depth(img: Image.Image, data: bytes) -> int:
    if img.format == "PNG" and len(data) > 24:
        return int(data[24])  # IHDR bit depth: Pillow reports 16-bit RGB PNGs as "RGB"
    if img.format == "TIFF":
        bits = img.tag_v2.get(258)  # BitsPerSample
        if bits:
            return int(bits[0] if isinstance(bits, tuple) else bits)
    if img.mode.startswith("I;16"):
        return 16
    return {"1": 1, "I": 32, "F": 32}.get(img.mode, 8)


def _exif_time(img: Image.Image) -> tuple[dt.datetime | None, str | None]:
    """The EXIF capture time and the tag it came from (DateTimeOriginal, else DateTime)."""
    try:
        exif = img.getexif()
    except Exception:  # noqa: BLE001  (unreadable EXIF is no reason to refuse a photo)
        return None, None
    if not exif:
        return None, None
    ifd = exif.get_ifd(_EXIF_IFD)
    raw, tag = ifd.get(_DATETIME_ORIGINAL), "DateTimeOriginal"
    if not raw:
        raw, tag = exif.get(_DATETIME), "DateTime"
    if not raw or not isinstance(raw, str):
        return None, None
    try:
        when = dt.datetime.strptime(raw.strip().rstrip("\x00"), "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None, None
    offset = ifd.get(_OFFSET_TIME_ORIGINAL)
    if isinstance(offset, str):
        try:
            sign = -1 if offset.strip().startswith("-") else 1
            hh, mm = offset.strip().lstrip("+-").split(":")
            when = when.replace(
                tzinfo=dt.timezone(sign * dt.timedelta(hours=int(hh), minutes=int(mm)))
            )
        except ValueError:
            pass
    return when, tag


def inspect_image(
    data: bytes,
    *,
    max_pixels: int,
    check_size: Callable[[int, int], None] | None = None,
) -> DecodedImage:
    """Refuse what the header already condemns (format, pixel count, `check_size(width,
    height)`, which raises), then decode the whole image or refuse it with the reason.

    `Image.open` reads the header only; nothing is decoded before every header check passed,
    so an 8000×8000 16-bit PNG of the wrong size costs a header read, not 2 s and 210 MB."""
    if not data:
        raise InvalidInput("the file is empty", field="file")
    try:
        img = Image.open(io.BytesIO(data))
    except UnidentifiedImageError as exc:
        raise InvalidInput("the file is not an image Pillow can read", field="file") from exc
    except (OSError, ValueError, SyntaxError) as exc:
        raise InvalidInput(f"the image header is broken: {exc}", field="file") from exc
    with img:
        if img.format not in FORMATS:
            raise InvalidInput(
                f"{img.format} images are not accepted: send JPEG, PNG or TIFF", field="file"
            )
        width, height = img.size
        if width * height > max_pixels:
            raise InvalidInput(
                f"{width}×{height} = {width * height:,} pixels exceeds the limit of "
                f"{max_pixels:,} (a decompression bomb?)",
                field="file",
            )
        if check_size is not None:
            check_size(width, height)
        try:
            img.load()
        except (OSError, ValueError, SyntaxError, EOFError) as exc:
            raise InvalidInput(f"the image cannot be decoded: {exc}", field="file") from exc
        content_type, ext = FORMATS[img.format]
        exif_time, exif_tag = _exif_time(img)
        return DecodedImage(
            format=img.format,
            content_type=content_type,
            ext=ext,
            width=width,
            height=height,
            bit_depth=_bit_depth(img, data),
            channels=len(img.getbands()),
            exif_captured_at=exif_time,
            exif_tag=exif_tag,
        )


def exif_capture_time(data: bytes) -> dt.datetime | None:
    """The EXIF capture time of an image, read from its header alone (no pixel is decoded);
    None when there is none or the bytes are no image."""
    try:
        with Image.open(io.BytesIO(data)) as img:
            return _exif_time(img)[0]
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError, EOFError):
        return None


@dataclass(frozen=True)
class IngestResult:
    photo: Photo
    created: bool


def _aware(when: dt.datetime, tz_name: str, field: str) -> dt.datetime:
    """Camera clocks without an offset are read in the site's time zone."""
    try:
        if when.tzinfo is not None:
            return when.astimezone(dt.UTC)
        try:
            zone = zoneinfo.ZoneInfo(tz_name)
        except (zoneinfo.ZoneInfoNotFoundError, ValueError):
            zone = zoneinfo.ZoneInfo("UTC")
        return when.replace(tzinfo=zone).astimezone(dt.UTC)
    except OverflowError as exc:  # 9999-12-31T23:59-05:00 has no UTC time
        raise InvalidInput(f"{when.isoformat()} is out of range in UTC", field=field) from exc


def _plus_seconds(when: dt.datetime, seconds: float) -> dt.datetime:
    """`when + seconds`, saturating at the largest datetime (a skew set very large)."""
    try:
        return when + dt.timedelta(seconds=seconds)
    except OverflowError:
        return dt.datetime.max.replace(tzinfo=dt.UTC)


def photo_key(camera_id: int, sha256: str, ext: str) -> str:
    return content_key(sha256, ext, prefix=f"cameras/{camera_id}")


def ingest_photo(
    session: Session,
    storage: Storage,
    camera_id: int,
    data: bytes,
    *,
    captured_at: dt.datetime | None = None,
    uploaded_by: str | None = None,
    max_bytes: int,
    max_pixels: int,
    max_clock_skew_s: float = DEFAULT_MAX_CLOCK_SKEW_S,
    exposure_s: float | None = None,
    now: dt.datetime | None = None,
    queue: Any = None,
) -> IngestResult:
    """Store one photo of a camera. The same bytes again give the existing photo.

    A capture time (form or EXIF) later than `now + max_clock_skew_s` is refused: it would
    stay the camera's latest photo until the calendar caught up with it."""
    camera = get_camera(session, camera_id)
    if len(data) > max_bytes:
        raise PayloadTooLarge(
            f"the photo has {len(data):,} bytes; the limit is {max_bytes:,}", field="file"
        )
    sha = hashlib.sha256(data).hexdigest()
    existing = session.scalar(
        select(Photo).where(Photo.camera_id == camera.id, Photo.sha256 == sha)
    )
    if existing is not None:
        return IngestResult(existing, created=False)

    def check_size(width: int, height: int) -> None:
        if (width, height) != (camera.width, camera.height):
            raise InvalidInput(
                f"the photo is {width}×{height}; camera {camera.id} takes "
                f"{camera.width}×{camera.height}",
                field="file",
            )

    image = inspect_image(data, max_pixels=max_pixels, check_size=check_size)
    received = now or dt.datetime.now(dt.UTC)
    tz_name = camera.asset.site.timezone
    if captured_at is not None:
        field = "captured_at"
        when, source = _aware(captured_at, tz_name, field), "form"
    elif image.exif_captured_at is not None:
        field = f"file.exif.{image.exif_tag}"
        when, source = _aware(image.exif_captured_at, tz_name, field), "exif"
    else:
        when, source, field = received, "received", ""
    latest_allowed = _plus_seconds(received, max_clock_skew_s)
    if when > latest_allowed:
        raise InvalidInput(
            f"captured at {when.isoformat()} ({source}), later than the server's clock "
            f"{received.isoformat()} plus the allowed skew of {max_clock_skew_s:g} s "
            "(PHOTO_MAX_CLOCK_SKEW_S): is the camera's clock set?",
            field=field,
        )
    key = photo_key(camera.id, sha, image.ext)
    already_stored = storage.exists(key)
    storage.put(key, data)  # atomic: temp file, fsync, rename
    if not already_stored:
        uow.on_rollback(session, lambda: remove_if_orphan(session, storage, key))
    photo = Photo(
        camera_id=camera.id,
        storage_key=key,
        sha256=sha,
        content_type=image.content_type,
        width=image.width,
        height=image.height,
        bit_depth=image.bit_depth,
        channels=image.channels,
        bytes=len(data),
        captured_at=when,
        captured_at_source=source,
        received_at=received,
        exposure_s=exposure_s,
        uploaded_by=uploaded_by,
    )
    session.add(photo)
    session.flush()
    _advance_latest(session, camera, photo, future=latest_allowed)
    from services.events import publish

    publish(session, "photo.created", photo_event(photo, camera))
    if queue is not None:
        from services.inference.service import on_photo_created

        on_photo_created(session, queue, photo)
    return IngestResult(photo, created=True)


def _advance_latest(session: Session, camera: Camera, photo: Photo, *, future: dt.datetime) -> None:
    """Point the camera at this photo if it is the newest by capture time (atomic UPDATE, so
    concurrent uploads cannot move it backwards). A latest photo captured after `future`
    (now plus the allowed skew: stored before such times were refused) gives way too, so it
    cannot pin "latest" forever."""
    newer = select(Photo.captured_at).where(Photo.id == Camera.latest_photo_id).scalar_subquery()
    session.execute(
        update(Camera)
        .where(
            Camera.id == camera.id,
            or_(
                Camera.latest_photo_id.is_(None),
                and_(newer <= photo.captured_at),
                and_(newer > future),
            ),
        )
        .values(latest_photo_id=photo.id)
        .execution_options(synchronize_session=False)
    )
    session.expire(camera, ["latest_photo_id"])


def recompute_latest(session: Session, camera_id: int) -> None:
    """Point the camera at its newest remaining photo (after photos were removed)."""
    newest = session.scalar(
        select(Photo.id)
        .where(Photo.camera_id == camera_id)
        .order_by(Photo.captured_at.desc(), Photo.id.desc())
        .limit(1)
    )
    session.execute(
        update(Camera)
        .where(Camera.id == camera_id)
        .values(latest_photo_id=newest)
        .execution_options(synchronize_session=False)
    )


def photo_event(photo: Photo, camera: Camera) -> dict[str, object]:
    return {
        "photo_id": photo.id,
        "camera_id": camera.id,
        "asset_id": camera.asset_id,
        "site_id": camera.asset.site_id,
        "sha256": photo.sha256,
        "captured_at": photo.captured_at.isoformat(),
        "received_at": photo.received_at.isoformat(),
        "url": f"/api/v1/photos/{photo.id}",
    }


def remove_if_orphan(session: Session, storage: Storage, key: str) -> None:
    """After a rollback: delete the file unless a committed row refers to it.

    The question is asked on a fresh connection, since the session's own may be the one
    that broke. When the database cannot answer at all (the outage that made the commit
    fail), the file is deleted anyway: the transaction that wrote it is known to have rolled
    back, and the only committed row that could share this content-addressed key is a
    concurrent upload of the same bytes to the same camera that also found no file before
    writing. A COMMIT whose reply was lost is the rare case this gets wrong; `flask photos
    sweep` reports such a row as a photo whose file is missing."""
    remove_unless_referenced(session, storage, key, Photo.storage_key)


def remove_unless_referenced(session: Session, storage: Storage, key: str, column: Any) -> None:
    """Delete `key` from storage unless a committed row has `column == key` (see
    `remove_if_orphan`); a database that cannot be asked does not keep the file."""
    try:
        bind = session.get_bind()
        with bind.connect() as conn:
            used = conn.execute(select(column).where(column == key).limit(1)).first()
    except SQLAlchemyError as exc:
        log.warning("cannot check whether %s is still used (%s); removing it", key, exc)
        used = None
    if used is None:
        storage.delete(key)
        log.info("removed %s: its row was rolled back", key)
