"""Alarms: list, one alarm with its journal, operator actions, teleport, ISA-18.2 metrics."""

from __future__ import annotations

import datetime as dt
from typing import Any

from flask import current_app

from app.api import bp
from app.api.scada_schemas import (
    AlarmListQuery,
    AlarmOut,
    AlarmPage,
    CommentIn,
    MetricsOut,
    MetricsQuery,
    ShelveIn,
    TeleportOut,
    TeleportQuery,
)
from app.auth import current_principal, token_auth
from app.extensions import db
from services import alarms

VIEW = {"roles": ["viewer"]}
OPERATE = {"roles": ["operator"]}


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _split(value: str | None) -> list[str] | None:
    return [v.strip() for v in value.split(",") if v.strip()] if value else None


@bp.get("/alarms")
@bp.auth_required(token_auth, **VIEW)
@bp.input(AlarmListQuery, location="query", arg_name="query")
@bp.output(AlarmPage)
def list_alarms(query: AlarmListQuery) -> dict[str, Any]:
    """Alarms, newest first, filtered by state, priority, site, asset, condition, time."""
    now = _now()
    page = alarms.list_alarms(
        db.session,
        now=now,
        limit=query.limit,
        cursor=query.cursor,
        state=_split(query.state),
        priority=_split(query.priority),
        site_id=query.site_id,
        asset_id=query.asset_id,
        condition=query.condition,
        since=query.since,
        until=query.until,
    )
    return {
        "items": [alarms.alarm_dict(a, now=now) for a in page.items],
        "next_cursor": page.next_cursor,
    }


@bp.get("/alarms/metrics")
@bp.auth_required(token_auth, **VIEW)
@bp.input(MetricsQuery, location="query", arg_name="query")
@bp.output(MetricsOut)
def alarm_metrics(query: MetricsQuery) -> dict[str, Any]:
    """Alarm rates against the ISA-18.2 targets: per 10 minutes per operator, floods,
    chattering, stale alarms."""
    return alarms.alarm_metrics(
        db.session,
        now=_now(),
        window=dt.timedelta(hours=query.hours),
        operators=int(current_app.config["ALARM_OPERATORS"]),
        site_id=query.site_id,
    )


@bp.get("/alarms/<int:alarm_id>")
@bp.auth_required(token_auth, **VIEW)
@bp.output(AlarmOut)
def get_alarm(alarm_id: int) -> dict[str, Any]:
    """One alarm with its journal."""
    return alarms.alarm_dict(alarms.get_alarm(db.session, alarm_id))


@bp.post("/alarms/<int:alarm_id>/acknowledge")
@bp.auth_required(token_auth, **OPERATE)
@bp.input(CommentIn, location="json", arg_name="body")
@bp.output(AlarmOut)
def acknowledge_alarm(alarm_id: int, body: CommentIn) -> dict[str, Any]:
    """Acknowledge an alarm (409 if it already is)."""
    user = current_principal().name
    alarm = alarms.acknowledge(db.session, alarm_id, user=user, comment=body.comment, now=_now())
    return alarms.alarm_dict(alarm)


@bp.post("/alarms/<int:alarm_id>/confirm")
@bp.auth_required(token_auth, **OPERATE)
@bp.input(CommentIn, location="json", arg_name="body")
@bp.output(AlarmOut)
def confirm_alarm(alarm_id: int, body: CommentIn) -> dict[str, Any]:
    """Confirm an acknowledged alarm: its cause has been dealt with (OPC UA Part 9)."""
    user = current_principal().name
    alarm = alarms.confirm(db.session, alarm_id, user=user, comment=body.comment, now=_now())
    return alarms.alarm_dict(alarm)


@bp.post("/alarms/<int:alarm_id>/shelve")
@bp.auth_required(token_auth, **OPERATE)
@bp.input(ShelveIn, location="json", arg_name="body")
@bp.output(AlarmOut)
def shelve_alarm(alarm_id: int, body: ShelveIn) -> dict[str, Any]:
    """Shelve an active alarm for `minutes` (at most ALARM_SHELVE_MAX_MIN)."""
    alarm = alarms.shelve(
        db.session,
        alarm_id,
        minutes=body.minutes,
        user=current_principal().name,
        comment=body.comment,
        now=_now(),
    )
    return alarms.alarm_dict(alarm)


@bp.post("/alarms/<int:alarm_id>/unshelve")
@bp.auth_required(token_auth, **OPERATE)
@bp.input(CommentIn, location="json", arg_name="body")
@bp.output(AlarmOut)
def unshelve_alarm(alarm_id: int, body: CommentIn) -> dict[str, Any]:
    """Return a shelved alarm to view before its time is up."""
    user = current_principal().name
    alarm = alarms.unshelve(db.session, alarm_id, user=user, comment=body.comment, now=_now())
    return alarms.alarm_dict(alarm)


@bp.get("/alarms/<int:alarm_id>/teleport")
@bp.auth_required(token_auth, **VIEW)
@bp.input(TeleportQuery, location="query", arg_name="query")
@bp.output(TeleportOut)
def teleport(alarm_id: int, query: TeleportQuery) -> dict[str, Any]:
    """Where to put the VR camera for this alarm: the asset's best registered camera, posed
    exactly as its registration, and its latest photo."""
    return alarms.teleport(db.session, alarm_id, query.frame)
