"""Small factories for alarm and SCADA tests: a tagged asset with a camera, photos and
inferred states written straight into the session."""

from __future__ import annotations

import datetime as dt
import hashlib
import itertools

from sqlalchemy.orm import Session

from models import Asset, Camera, InferredState, Photo, Site

T0 = dt.datetime(2026, 6, 1, 12, 0, 0, tzinfo=dt.UTC)
_n = itertools.count(1)


def at(seconds: float) -> dt.datetime:
    return T0 + dt.timedelta(seconds=seconds)


def tagged_asset(session: Session, tag: str = "Q1", *, camera: bool = True) -> Asset:
    site = Site(name=f"S{next(_n)}", kind="substation")
    asset = Asset(site=site, name=f"disconnector {tag}", kind="disconnector", scada_tag=tag)
    session.add_all([site, asset])
    session.flush()
    if camera:
        cam = Camera(asset_id=asset.id, name="C1", mode="color", width=640, height=480)
        cam.created_at = T0
        session.add(cam)
        session.flush()
    return asset


def photo_with_state(
    session: Session,
    asset: Asset,
    state: str | None,
    captured_at: dt.datetime,
    *,
    usable: bool = True,
    angle_deg: float | None = None,
) -> InferredState:
    cam = asset.cameras[0]
    n = next(_n)
    photo = Photo(
        camera_id=cam.id,
        storage_key=f"k{n}",
        sha256=hashlib.sha256(str(n).encode()).hexdigest(),
        content_type="image/png",
        width=cam.width,
        height=cam.height,
        bit_depth=8,
        channels=3,
        bytes=100,
        captured_at=captured_at,
        captured_at_source="form",
        received_at=captured_at,
    )
    session.add(photo)
    session.flush()
    cam.latest_photo_id = photo.id
    inferred = InferredState(
        photo_id=photo.id,
        camera_id=cam.id,
        asset_id=asset.id,
        captured_at=captured_at,
        state=state if usable else None,
        angle_deg=angle_deg if angle_deg is not None else (90.0 if state == "open" else 0.0),
        confidence=0.95 if usable else 0.0,
        usable=usable,
        reason=None if usable else "too dark",
        method="test",
        details={},
    )
    session.add(inferred)
    session.flush()
    return inferred
