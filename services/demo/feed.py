"""The demo's living site: each registered camera of the demo site takes a fresh photo of the
field as it is now (`flask --app wsgi demo feed` uploads them through the real upload path).

A photo is rendered from what the server knows of the camera — its current registration
(K, R, t), its size and mode, and its asset's model keypoints — so it is the view the
registration predicts, not the scene's hidden truth. The disconnector is drawn in the
field's state, which the feed owns: every switch stands as the demo loaded it (closed) unless
the feed is told otherwise (`--field SS1.Q1=open`). The SCADA simulator's truth is what the
photos show (services/scada/simulator.py follows an asset's latest usable inference), so it
follows the feed; an injected discrepancy is SCADA disagreeing with the field, and the feed
never follows SCADA: the photos keep showing the field and the mismatch stands until the
simulator puts SCADA right.

The field is not read back from the inferred states: that is circular (a feed photo decides
the next feed photo) and races the worker — at start, before the loaded photos are all
inferred, the newest inference may be the loaded "open" or "half way" one, and the feed
would draw it, and keep drawing it.

Day and night follow the site's local time (`Site.timezone`): between DAY_START_HOUR and
DAY_END_HOUR colour cameras see daylight, else the generator's night light, too dark to
judge (paper 001 drops such photos); thermal cameras see the same by day and by night.
Everything here takes the clock as an argument, so tests can run hours of demo time without
sleeping.
"""

from __future__ import annotations

import datetime as dt
import zoneinfo
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, selectinload

from models import Asset, Camera, Photo, Site
from services.demo.load import DEMO_SITE_NAME
from services.errors import InvalidInput, NotFound
from services.inference.generator import render_photo
from services.photos.ingest import ingest_photo

DAY_START_HOUR = 7  # local time, inclusive
DAY_END_HOUR = 19  # local time, exclusive
DAY_LIGHT = 1.0
NIGHT_LIGHT = 0.03  # the generator's night: too dark for the state inference
LOADED_STATE = "closed"  # the demo's photos end with the switches closed
# The opening angle drawn for each state (the method's thresholds are 10° and 80°).
ANGLE_OF_STATE = {"closed": 0.0, "intermediate": 45.0, "open": 90.0}


def local_time(now: dt.datetime, timezone: str) -> dt.datetime:
    """`now` (aware) in the site's zone; an unknown zone is read as UTC, as ingest does."""
    try:
        zone = zoneinfo.ZoneInfo(timezone)
    except (zoneinfo.ZoneInfoNotFoundError, ValueError):
        zone = zoneinfo.ZoneInfo("UTC")
    return now.astimezone(zone)


def is_daytime(now: dt.datetime, timezone: str) -> bool:
    """Whether it is day at the site: DAY_START_HOUR ≤ local hour < DAY_END_HOUR."""
    return DAY_START_HOUR <= local_time(now, timezone).hour < DAY_END_HOUR


def field_states(
    session: Session, site_id: int, overrides: Mapping[str, str] | None = None
) -> dict[int, str]:
    """The state of each asset of the site in the field: LOADED_STATE, or the state
    `overrides` gives its SCADA tag or name (InvalidInput naming `field` otherwise)."""
    overrides = dict(overrides or {})
    out: dict[int, str] = {}
    for asset in session.scalars(select(Asset).where(Asset.site_id == site_id)):
        key = next((k for k in (asset.scada_tag, asset.name) if k in overrides), None)
        state = overrides.pop(key) if key is not None else LOADED_STATE
        if state not in ANGLE_OF_STATE:
            raise InvalidInput(
                f"{key}: the field state must be one of {', '.join(ANGLE_OF_STATE)}",
                field="field",
            )
        out[asset.id] = state
    if overrides:
        raise InvalidInput(
            f"no asset of site {site_id} has the tag or name {sorted(overrides)[0]!r}",
            field="field",
        )
    return out


@dataclass(frozen=True)
class Shot:
    """One fresh photo of one camera, ready to upload."""

    camera_id: int
    camera_name: str
    asset_id: int
    mode: str
    state: str
    daytime: bool
    captured_at: dt.datetime
    data: bytes
    content_type: str

    @property
    def filename(self) -> str:
        ext = "png" if self.content_type == "image/png" else "jpg"
        stamp = self.captured_at.strftime("%Y%m%dT%H%M%SZ")
        return f"{self.camera_name}-{stamp}.{ext}"


def demo_site_id(session: Session, site_id: int | None = None) -> int:
    """The site to feed: `site_id`, else the demo site (NotFound when it is not loaded)."""
    if site_id is not None:
        if session.get(Site, site_id) is None:
            raise NotFound(f"site {site_id} does not exist", field="site_id")
        return site_id
    found = session.scalar(select(Site.id).where(Site.name == DEMO_SITE_NAME))
    if found is None:
        raise NotFound(
            f"the demo site {DEMO_SITE_NAME!r} is not loaded: run `flask --app wsgi demo`",
            field="site_id",
        )
    return int(found)


def feed_cameras(session: Session, site_id: int) -> list[Camera]:
    """The site's cameras that can be rendered: registered, on an asset with keypoints."""
    cameras = session.scalars(
        select(Camera)
        .join(Asset, Camera.asset_id == Asset.id)
        .where(Asset.site_id == site_id, Camera.current_registration_id.is_not(None))
        .options(selectinload(Camera.asset).selectinload(Asset.model_keypoints))
        .order_by(Camera.id)
    )
    return [c for c in cameras if c.asset.model_keypoints]


def _seed(camera_id: int, now: dt.datetime) -> int:
    # A different sensor noise per camera and second: no two shots have the same bytes (the
    # upload path answers a repeated photo with the one it has, which would go stale).
    return (camera_id * 1_000_003 + int(now.timestamp() * 1000)) % 2**32


def render_shot(
    session: Session, camera: Camera, now: dt.datetime, state: str = LOADED_STATE
) -> Shot:
    """The camera's photo at `now`: its registration's view of its switch in `state`, by day
    or night at the site's local time."""
    reg = camera.current_registration
    if reg is None:
        raise NotFound(f"camera {camera.id} has no registration to render from", field="camera")
    asset = camera.asset
    if state not in ANGLE_OF_STATE:
        raise InvalidInput(f"unknown switch state {state!r}", field="state")
    daytime = is_daytime(now, asset.site.timezone)
    k = reg.intrinsics
    K = np.array([[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]])
    photo = render_photo(
        {p.name: (p.x, p.y, p.z) for p in asset.model_keypoints},
        K,
        np.asarray(reg.R_cam_from_world, float),
        np.asarray(reg.t_cam_from_world, float),
        camera.width,
        camera.height,
        camera.mode,
        ANGLE_OF_STATE[state],
        light=DAY_LIGHT if daytime or camera.mode == "thermal" else NIGHT_LIGHT,
        seed=_seed(camera.id, now),
    )
    return Shot(
        camera_id=camera.id,
        camera_name=camera.name,
        asset_id=asset.id,
        mode=camera.mode,
        state=state,
        daytime=daytime,
        captured_at=now.astimezone(dt.UTC).replace(microsecond=0),
        data=photo.encode(),
        content_type="image/png" if camera.mode == "thermal" else "image/jpeg",
    )


def feed_round(
    session: Session, site_id: int, now: dt.datetime, field: Mapping[int, str] | None = None
) -> list[Shot]:
    """One photo of every feedable camera of the site at `now`, its switch in the state
    `field` gives its asset (default LOADED_STATE); reads, writes nothing."""
    field = field or {}
    return [
        render_shot(session, camera, now, field.get(camera.asset_id, LOADED_STATE))
        for camera in feed_cameras(session, site_id)
    ]


def ingest_round(
    session: Session,
    storage: Any,
    site_id: int,
    now: dt.datetime,
    *,
    limits: tuple[int, int],
    queue: Any = None,
    field: Mapping[int, str] | None = None,
    uploaded_by: str = "demo feed",
) -> list[Photo]:
    """A round of shots stored in-process through the upload path's service (what
    `demo feed` sends over HTTP): for a demo that starts again after a pause, and tests."""
    photos = []
    for shot in feed_round(session, site_id, now, field):
        result = ingest_photo(
            session,
            storage,
            shot.camera_id,
            shot.data,
            captured_at=shot.captured_at,
            uploaded_by=uploaded_by,
            max_bytes=limits[0],
            max_pixels=limits[1],
            queue=queue,
            now=now,
        )
        photos.append(result.photo)
    return photos
