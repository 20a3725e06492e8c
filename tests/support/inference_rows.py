"""A photo and the state inferred from it, written straight into a session: what the
inference job stores, for tests and benches of the alarm side that need a given state."""

from __future__ import annotations

import datetime as dt
import hashlib
import uuid

from sqlalchemy.orm import Session

from models import Camera, InferredState, Photo


def store_inference(
    session: Session,
    camera: Camera,
    state: str | None,
    captured_at: dt.datetime,
    *,
    usable: bool = True,
    angle_deg: float | None = None,
    confidence: float = 0.95,
    method: str = "test",
) -> InferredState:
    """A photo row (no bytes behind it) as the camera's latest, and its inferred state."""
    key = hashlib.sha256(uuid.uuid4().bytes).hexdigest()
    photo = Photo(
        camera_id=camera.id,
        storage_key=key,
        sha256=key,
        content_type="image/png",
        width=camera.width,
        height=camera.height,
        bit_depth=8,
        channels=3,
        bytes=1,
        captured_at=captured_at,
        captured_at_source="form",
        received_at=captured_at,
    )
    session.add(photo)
    session.flush()
    camera.latest_photo_id = photo.id
    inferred = InferredState(
        photo_id=photo.id,
        camera_id=camera.id,
        asset_id=camera.asset_id,
        captured_at=captured_at,
        state=state if usable else None,
        angle_deg=angle_deg if angle_deg is not None else (90.0 if state == "open" else 0.0),
        confidence=confidence if usable else 0.0,
        usable=usable,
        reason=None if usable else "too dark",
        method=method,
        details={},
    )
    session.add(inferred)
    session.flush()
    return inferred
