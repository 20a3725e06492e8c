"""Alarm evaluation: conditions per (asset, type), on-delays, one alarm per standing
condition, suppression while SCADA quality is bad, shelving expiry (ISA-18.2 / IEC 62682 /
OPC UA Part 9 AlarmConditionType semantics, DESIGN §7, paper 001 §5.3).

Lifecycle of one alarm: raised (active, unacknowledged) → acknowledged and/or cleared, in
either order → normal once cleared and acknowledged. Confirm (OPC UA Part 9) follows the
acknowledgement. A condition that stands again after its alarm cleared raises a new alarm.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from models import (
    ALARM_CONDITIONS,
    Alarm,
    AlarmCondition,
    AlarmEvent,
    Asset,
    Camera,
    InferredState,
    Photo,
    ScadaPoint,
)
from services import events
from services.alarms.settings import SEVERITY, AlarmSettings, settings_for
from services.scada.report import latest_usable_inference

SYSTEM = "system"


@dataclass(frozen=True)
class Verdict:
    """What one evaluation found for one condition: `stands`, or `suppressed` (not
    evaluable: SCADA quality is bad), with the time it started standing when known."""

    stands: bool
    suppressed: bool = False
    since: dt.datetime | None = None
    message: str = ""
    details: dict[str, Any] | None = None


def _iso(t: dt.datetime | None) -> str | None:
    return t.isoformat() if t else None


def _newest_image_time(session: Session, asset_id: int) -> tuple[bool, dt.datetime | None]:
    cameras = list(session.scalars(select(Camera.created_at).where(Camera.asset_id == asset_id)))
    if not cameras:
        return False, None
    newest = session.scalar(
        select(func.max(Photo.captured_at))
        .join(Camera, Photo.camera_id == Camera.id)
        .where(Camera.asset_id == asset_id)
    )
    if newest is not None and newest.tzinfo is None:
        newest = newest.replace(tzinfo=dt.UTC)
    return True, newest or min(c if c.tzinfo else c.replace(tzinfo=dt.UTC) for c in cameras)


def verdicts(
    session: Session, asset: Asset, now: dt.datetime, s: AlarmSettings
) -> dict[str, Verdict]:
    point = session.scalar(select(ScadaPoint).where(ScadaPoint.asset_id == asset.id))
    inferred = latest_usable_inference(session, asset.id)
    has_cameras, newest_image = _newest_image_time(session, asset.id)
    quality_bad = point is not None and (point.quality == "bad" or point.state == "bad")
    fresh = inferred is not None and (now - inferred.captured_at).total_seconds() <= s.image_stale_s
    evidence = {
        "scada_state": point.state if point else None,
        "scada_quality": point.quality if point else None,
        "scada_source_time": _iso(point.source_time) if point else None,
        "inferred_state": inferred.state if inferred else None,
        "angle_deg": inferred.angle_deg if inferred else None,
        "confidence": inferred.confidence if inferred else None,
        "photo_id": inferred.photo_id if inferred else None,
        "camera_id": inferred.camera_id if inferred else None,
    }
    out: dict[str, Verdict] = {}
    out["scada_quality_bad"] = Verdict(
        quality_bad,
        since=point.received_at if quality_bad and point else None,
        message=f"SCADA quality of {asset.scada_tag or asset.name} is bad",
        details=evidence,
    )
    mismatch = (
        point is not None
        and point.state in ("open", "closed")
        and inferred is not None
        and fresh
        and inferred.state != point.state
    )
    out["position_mismatch"] = Verdict(
        bool(mismatch) and not quality_bad,
        suppressed=quality_bad,
        message=(
            f"{asset.name}: SCADA reports {evidence['scada_state']}, the photo shows "
            f"{evidence['inferred_state']}"
        ),
        details=evidence,
    )
    stuck = point is not None and point.state == "intermediate"
    out["stuck_intermediate"] = Verdict(
        stuck and not quality_bad,
        suppressed=quality_bad,
        since=point.state_since if stuck and point else None,
        message=f"{asset.name} has been in an intermediate position too long",
        details=evidence,
    )
    stale = (
        has_cameras
        and newest_image is not None
        and (now - newest_image).total_seconds() > s.image_stale_s
    )
    out["image_stale"] = Verdict(
        bool(stale),
        since=newest_image + dt.timedelta(seconds=s.image_stale_s)
        if stale and newest_image
        else None,
        message=f"{asset.name}: no photo for more than {s.image_stale_s:g} s",
        details={"newest_photo_at": _iso(newest_image)},
    )
    return out


def _condition_row(session: Session, asset_id: int, condition: str) -> AlarmCondition:
    stmt = select(AlarmCondition).where(
        AlarmCondition.asset_id == asset_id, AlarmCondition.condition == condition
    )
    if session.get_bind().dialect.name == "postgresql":
        stmt = stmt.with_for_update()
    row = session.scalar(stmt)
    if row is not None:
        return row
    try:
        with session.begin_nested():
            row = AlarmCondition(asset_id=asset_id, condition=condition)
            session.add(row)
    except IntegrityError:  # another process created it first
        row = session.scalar(stmt)
        if row is None:
            raise
    return row


def alarm_dict(
    alarm: Alarm, *, now: dt.datetime | None = None, journal: bool = True
) -> dict[str, Any]:
    now = now or dt.datetime.now(dt.UTC)
    shelved = alarm.shelved_until is not None and alarm.shelved_until > now
    if alarm.active:
        state = "active_acknowledged" if alarm.acknowledged else "active_unacknowledged"
    else:
        state = "normal" if alarm.acknowledged else "cleared_unacknowledged"
    out: dict[str, Any] = {
        "id": alarm.id,
        "asset_id": alarm.asset_id,
        "site_id": alarm.site_id,
        "condition": alarm.condition,
        "message": alarm.message,
        "state": state,
        "active": alarm.active,
        "acknowledged": alarm.acknowledged,
        "confirmed": alarm.confirmed,
        "shelved": shelved,
        "shelved_until": alarm.shelved_until if shelved else None,
        "suppressed": alarm.suppressed,
        "priority": alarm.priority,
        "severity": alarm.severity,
        "condition_since": alarm.condition_since,
        "raised_at": alarm.raised_at,
        "cleared_at": alarm.cleared_at,
        "acknowledged_at": alarm.acknowledged_at,
        "acknowledged_by": alarm.acknowledged_by,
        "confirmed_at": alarm.confirmed_at,
        "confirmed_by": alarm.confirmed_by,
        "details": alarm.details,
    }
    if journal:
        out["journal"] = [
            {
                "id": e.id,
                "at": e.at,
                "action": e.action,
                "user": e.user,
                "comment": e.comment,
                "details": e.details,
            }
            for e in alarm.journal
        ]
    return out


def _event_data(alarm: Alarm, action: str, now: dt.datetime) -> dict[str, Any]:
    data = alarm_dict(alarm, now=now, journal=False)
    data["action"] = action
    return {k: (v.isoformat() if isinstance(v, dt.datetime) else v) for k, v in data.items()}


def transition(
    session: Session,
    alarm: Alarm,
    action: str,
    *,
    user: str,
    now: dt.datetime,
    comment: str | None = None,
    details: dict[str, Any] | None = None,
) -> None:
    """Journal one transition and announce it on the event stream."""
    alarm.journal.append(
        AlarmEvent(at=now, action=action, user=user, comment=comment, details=details)
    )
    session.flush()
    kind = {"raised": "alarm.raised", "cleared": "alarm.cleared"}.get(action, "alarm.changed")
    events.publish(session, kind, _event_data(alarm, action, now))


def _raise(
    session: Session,
    asset: Asset,
    condition: str,
    verdict: Verdict,
    since: dt.datetime,
    now: dt.datetime,
    s: AlarmSettings,
) -> Alarm:
    priority = s.priorities.get(condition, "medium")
    alarm = Alarm(
        asset_id=asset.id,
        site_id=asset.site_id,
        condition=condition,
        priority=priority,
        severity=SEVERITY.get(priority, 500),
        message=verdict.message,
        active=True,
        acknowledged=False,
        confirmed=False,
        suppressed=False,
        condition_since=since,
        raised_at=now,
        details=verdict.details or {},
    )
    session.add(alarm)
    session.flush()
    transition(session, alarm, "raised", user=SYSTEM, now=now, details=verdict.details)
    return alarm


def _apply(
    session: Session,
    asset: Asset,
    condition: str,
    verdict: Verdict,
    now: dt.datetime,
    s: AlarmSettings,
) -> Alarm | None:
    row = _condition_row(session, asset.id, condition)
    row.evaluated_at = now
    alarm = session.get(Alarm, row.alarm_id) if row.alarm_id else None
    if verdict.suppressed:
        # Not evaluable while SCADA quality is bad: no new alarm, the timer starts afresh
        # once quality returns, and a standing alarm is suppressed (ISA-18.2 §4.4).
        row.true_since = None
        if alarm is not None and not alarm.suppressed:
            alarm.suppressed = True
            transition(
                session, alarm, "suppressed", user=SYSTEM, now=now, comment="SCADA quality is bad"
            )
        return None
    if alarm is not None and alarm.suppressed:
        alarm.suppressed = False
        transition(
            session,
            alarm,
            "unsuppressed",
            user=SYSTEM,
            now=now,
            comment="SCADA quality is good again",
        )
    if not verdict.stands:
        row.true_since = None
        if alarm is not None:
            alarm.active = False
            alarm.cleared_at = now
            row.alarm_id = None
            transition(session, alarm, "cleared", user=SYSTEM, now=now, details=verdict.details)
        return None
    if row.true_since is None:
        row.true_since = min(verdict.since, now) if verdict.since else now
    if alarm is None and (now - row.true_since).total_seconds() >= s.delay_for(condition):
        alarm = _raise(session, asset, condition, verdict, row.true_since, now, s)
        row.alarm_id = alarm.id
        return alarm
    return None


def evaluate_asset(
    session: Session, asset_id: int, now: dt.datetime, settings: AlarmSettings | None = None
) -> list[Alarm]:
    """Evaluate every condition of one asset at `now`; returns the alarms it raised."""
    s = settings or settings_for(session)
    asset = session.get(Asset, asset_id)
    if asset is None:
        return []
    raised = []
    for condition, verdict in verdicts(session, asset, now, s).items():
        if condition not in ALARM_CONDITIONS:
            continue
        alarm = _apply(session, asset, condition, verdict, now, s)
        if alarm is not None:
            raised.append(alarm)
    session.flush()
    return raised


def on_inferred_state(
    session: Session, inferred_state: InferredState, now: dt.datetime | None = None
) -> list[Alarm]:
    """Hook for the inference side: call after an InferredState is stored (same session)."""
    return evaluate_asset(session, inferred_state.asset_id, now or dt.datetime.now(dt.UTC))


def expire_shelving(session: Session, now: dt.datetime) -> int:
    due = list(
        session.scalars(
            select(Alarm).where(Alarm.shelved_until.is_not(None), Alarm.shelved_until <= now)
        )
    )
    for alarm in due:
        alarm.shelved_until = None
        transition(
            session, alarm, "unshelved", user=SYSTEM, now=now, comment="shelving time expired"
        )
    return len(due)


def tick(
    session: Session, now: dt.datetime, settings: AlarmSettings | None = None
) -> dict[str, int]:
    """The periodic evaluation for time-based conditions: on-delay expiry, stuck
    intermediate, image_stale, shelving expiry. Every asset with a SCADA tag, a camera, or a
    standing condition is evaluated."""
    s = settings or settings_for(session)
    unshelved = expire_shelving(session, now)
    ids = set(session.scalars(select(Asset.id).where(Asset.scada_tag.is_not(None))))
    ids |= set(session.scalars(select(Camera.asset_id).distinct()))
    ids |= set(session.scalars(select(AlarmCondition.asset_id).distinct()))
    raised = 0
    for asset_id in sorted(ids):
        raised += len(evaluate_asset(session, asset_id, now, s))
    return {"assets": len(ids), "raised": raised, "unshelved": unshelved}
