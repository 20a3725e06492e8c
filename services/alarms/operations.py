"""What operators do with alarms, and what clients read about them."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import func, or_, select
from sqlalchemy.orm import Session

from models import Alarm, Camera, Photo, Registration
from services.alarms.engine import transition
from services.alarms.settings import settings_for
from services.catalog import get_row
from services.errors import Conflict, InvalidInput, NotFound
from services.pagination import Page, paginate
from services.registration import present_registration

STATE_FILTERS = (
    "active",
    "cleared",
    "unacknowledged",
    "acknowledged",
    "confirmed",
    "shelved",
    "suppressed",
    "open",  # anything but normal
    "normal",
    "active_unacknowledged",
    "active_acknowledged",
    "cleared_unacknowledged",
)


def get_alarm(session: Session, alarm_id: int) -> Alarm:
    alarm = get_row(session, Alarm, alarm_id)
    if alarm is None:
        raise NotFound(f"alarm {alarm_id} does not exist")
    return alarm


def _state_clause(state: str, now: dt.datetime) -> Any:
    normal = (~Alarm.active) & Alarm.acknowledged
    shelved = Alarm.shelved_until.is_not(None) & (Alarm.shelved_until > now)
    return {
        "active": Alarm.active,
        "cleared": ~Alarm.active,
        "unacknowledged": ~Alarm.acknowledged,
        "acknowledged": Alarm.acknowledged,
        "confirmed": Alarm.confirmed,
        "shelved": shelved,
        "suppressed": Alarm.suppressed,
        "open": ~normal,
        "normal": normal,
        "active_unacknowledged": Alarm.active & ~Alarm.acknowledged,
        "active_acknowledged": Alarm.active & Alarm.acknowledged,
        "cleared_unacknowledged": ~Alarm.active & ~Alarm.acknowledged,
    }[state]


def list_alarms(
    session: Session,
    *,
    now: dt.datetime,
    limit: int,
    cursor: str | None,
    state: list[str] | None = None,
    priority: list[str] | None = None,
    site_id: int | None = None,
    asset_id: int | None = None,
    condition: str | None = None,
    since: dt.datetime | None = None,
    until: dt.datetime | None = None,
) -> Page[Alarm]:
    """Newest first. Several `state` values are OR-ed (`state=active,unacknowledged`).
    `since`: raised or cleared at or after it; `until`: raised at or before it (together, the
    alarms with a transition of theirs inside the window or spanning it)."""
    stmt = select(Alarm)
    if state:
        for s in state:
            if s not in STATE_FILTERS:
                raise InvalidInput(
                    f"state must be one of {', '.join(STATE_FILTERS)}, not {s!r}", field="state"
                )
        stmt = stmt.where(or_(*(_state_clause(s, now) for s in state)))
    if priority:
        stmt = stmt.where(Alarm.priority.in_(priority))
    if site_id is not None:
        stmt = stmt.where(Alarm.site_id == site_id)
    if asset_id is not None:
        stmt = stmt.where(Alarm.asset_id == asset_id)
    if condition is not None:
        stmt = stmt.where(Alarm.condition == condition)
    if since is not None:
        stmt = stmt.where(or_(Alarm.raised_at >= since, Alarm.cleared_at >= since))
    if until is not None:
        stmt = stmt.where(Alarm.raised_at <= until)
    return paginate(session, stmt, Alarm.id, limit=limit, cursor=cursor, descending=True)


def unacknowledged_count(session: Session, *, now: dt.datetime) -> int:
    """Alarms waiting for an operator: unacknowledged, neither shelved nor suppressed (what
    the control room's banner counts and its horn sounds for)."""
    shelved = _state_clause("shelved", now)
    stmt = select(func.count(Alarm.id)).where(~Alarm.acknowledged, ~Alarm.suppressed, ~shelved)
    return int(session.scalar(stmt) or 0)


def acknowledge(
    session: Session, alarm_id: int, *, user: str, comment: str | None, now: dt.datetime
) -> Alarm:
    alarm = get_alarm(session, alarm_id)
    if alarm.acknowledged:
        raise Conflict(f"alarm {alarm_id} is already acknowledged (by {alarm.acknowledged_by})")
    alarm.acknowledged = True
    alarm.acknowledged_at = now
    alarm.acknowledged_by = user
    transition(session, alarm, "acknowledged", user=user, now=now, comment=comment)
    return alarm


def confirm(
    session: Session, alarm_id: int, *, user: str, comment: str | None, now: dt.datetime
) -> Alarm:
    """OPC UA Part 9 Confirm: the operator has dealt with the cause; needs the ack first."""
    alarm = get_alarm(session, alarm_id)
    if not alarm.acknowledged:
        raise Conflict(f"alarm {alarm_id} must be acknowledged before it is confirmed")
    if alarm.confirmed:
        raise Conflict(f"alarm {alarm_id} is already confirmed (by {alarm.confirmed_by})")
    alarm.confirmed = True
    alarm.confirmed_at = now
    alarm.confirmed_by = user
    transition(session, alarm, "confirmed", user=user, now=now, comment=comment)
    return alarm


def shelve(
    session: Session,
    alarm_id: int,
    *,
    minutes: float,
    user: str,
    comment: str | None,
    now: dt.datetime,
) -> Alarm:
    """Timed shelving (ISA-18.2 §4.3): hidden until `now + minutes`, at most the maximum."""
    limit = settings_for(session).shelve_max_min
    if not 0 < minutes <= limit:
        raise InvalidInput(f"minutes must be > 0 and at most {limit:g}", field="minutes")
    alarm = get_alarm(session, alarm_id)
    if not alarm.active:
        raise Conflict(f"alarm {alarm_id} is cleared; only active alarms can be shelved")
    alarm.shelved_until = now + dt.timedelta(minutes=minutes)
    transition(
        session,
        alarm,
        "shelved",
        user=user,
        now=now,
        comment=comment,
        details={"minutes": minutes, "until": alarm.shelved_until.isoformat()},
    )
    return alarm


def unshelve(
    session: Session, alarm_id: int, *, user: str, comment: str | None, now: dt.datetime
) -> Alarm:
    alarm = get_alarm(session, alarm_id)
    if alarm.shelved_until is None or alarm.shelved_until <= now:
        raise Conflict(f"alarm {alarm_id} is not shelved")
    alarm.shelved_until = None
    transition(session, alarm, "unshelved", user=user, now=now, comment=comment)
    return alarm


def best_camera(session: Session, asset_id: int) -> Camera:
    """The registered camera of the asset with the lowest d_pnp; a tie goes to the newest
    latest photo."""
    rows = session.execute(
        select(Camera, Registration.d_pnp, Photo.captured_at)
        .join(Registration, Camera.current_registration_id == Registration.id)
        .outerjoin(Photo, Camera.latest_photo_id == Photo.id)
        .where(Camera.asset_id == asset_id)
    ).all()
    if not rows:
        raise NotFound(f"asset {asset_id} has no camera with a registration to teleport to")
    floor = dt.datetime.min.replace(tzinfo=dt.UTC)

    def key(row: Any) -> tuple[float, float, int]:
        captured = row[2] or floor
        if captured.tzinfo is None:
            captured = captured.replace(tzinfo=dt.UTC)
        return (round(float(row[1]), 9), -(captured - floor).total_seconds(), row[0].id)

    return min(rows, key=key)[0]


def teleport(session: Session, alarm_id: int, frame: str) -> dict[str, Any]:
    alarm = get_alarm(session, alarm_id)
    camera = best_camera(session, alarm.asset_id)
    reg = camera.current_registration
    if reg is None:  # checked by the query; keeps the type checker honest
        raise NotFound(f"camera {camera.id} has no registration")
    posed = present_registration(reg, frame)
    photo_id = camera.latest_photo_id
    return {
        "alarm_id": alarm.id,
        "asset_id": alarm.asset_id,
        "camera_id": camera.id,
        "registration_id": reg.id,
        "d_pnp": reg.d_pnp,
        "frame": posed["frame"],
        "axis_mapping": posed["axis_mapping"],
        "camera": posed["camera"],
        "overlay": posed["overlay"],
        "photo_id": photo_id,
        "photo_url": f"/api/v1/photos/{photo_id}" if photo_id else None,
        "latest_photo_url": f"/api/v1/cameras/{camera.id}/photos/latest",
    }
