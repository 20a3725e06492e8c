"""Small factories for alarm and SCADA tests: a tagged asset with a camera, photos and
inferred states written straight into the session."""

from __future__ import annotations

import datetime as dt
import itertools

from sqlalchemy.orm import Session

from models import Asset, Camera, InferredState, Site
from tests.support.inference_rows import store_inference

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
    return store_inference(
        session, asset.cameras[0], state, captured_at, usable=usable, angle_deg=angle_deg
    )
