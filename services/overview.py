"""The overview wall (issue 15 §1): what an operator keeps open all shift, in one read.

- the camera wall: every camera's latest photo (its age), its registration quality (d_pnp,
  paper 001 eq. 15) and the state inferred from that photo; a stale photo (older than the
  alarm settings' `image_stale_s`, the same limit the image-stale alarm uses) or an
  unusable one (the inference's reason) is marked and says why;
- the asset state board per site: SCADA state, inferred state, agreement, last change and
  the asset's most urgent open alarm;
- the alarm summary by priority and ISA-18.2 state;
- health: database, storage, the worker (alive while it holds one of its periodic-task
  leases), queue depth, event log head, SCADA source ages — the facts `/health` and
  `/metrics` serve.

Every function takes `now` (the caller's clock) so ages are testable."""

from __future__ import annotations

import datetime as dt
from collections import defaultdict
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from models import Alarm, Asset, Camera, InferredState, Photo, ScadaPoint, Site
from models.camera import Registration
from models.job import Job, Lease
from models.photo import Event
from services.scada.report import consistent, latest_usable_inference

PRIORITIES = ("critical", "high", "medium", "low")
PRIORITY_RANK = {p: i for i, p in enumerate(PRIORITIES)}
ALARM_STATES = ("active_unacknowledged", "active_acknowledged", "cleared_unacknowledged")
WORKER_LEASES = ("alarms.tick", "jobs.reaper")  # app/worker.py: held while a worker runs


def _aware(value: dt.datetime | None) -> dt.datetime | None:
    if value is None:
        return None
    return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value


def _age(now: dt.datetime, then: dt.datetime | None) -> float | None:
    then = _aware(then)
    return None if then is None else max((now - then).total_seconds(), 0.0)


def alarm_state(alarm: Alarm) -> str:
    if alarm.active:
        return "active_acknowledged" if alarm.acknowledged else "active_unacknowledged"
    return "normal" if alarm.acknowledged else "cleared_unacknowledged"


def _open_alarms(session: Session, now: dt.datetime) -> list[Alarm]:
    """Alarms not back to normal (active, or cleared and waiting for an acknowledgement)."""
    stmt = select(Alarm).where(Alarm.active.is_(True) | Alarm.acknowledged.is_(False))
    return list(session.scalars(stmt.order_by(Alarm.raised_at.desc(), Alarm.id.desc())))


def _alarm_brief(alarm: Alarm, now: dt.datetime) -> dict[str, Any]:
    shelved = alarm.shelved_until is not None and _aware(alarm.shelved_until) > now  # type: ignore[operator]
    return {
        "id": alarm.id,
        "priority": alarm.priority,
        "condition": alarm.condition,
        "message": alarm.message,
        "state": alarm_state(alarm),
        "shelved": shelved,
        "suppressed": alarm.suppressed,
        "raised_at": _aware(alarm.raised_at),
    }


def _worst(alarms: list[Alarm]) -> Alarm | None:
    """The alarm to show beside an asset: unshelved first, then priority, then newest."""
    if not alarms:
        return None
    return min(
        alarms,
        key=lambda a: (
            a.suppressed,
            PRIORITY_RANK.get(a.priority, 9),
            not a.active,
            a.acknowledged,
            -a.id,
        ),
    )


def camera_wall(session: Session, *, now: dt.datetime, stale_s: float) -> list[dict[str, Any]]:
    rows = session.execute(
        select(Camera, Asset, Site, Photo, Registration)
        .join(Asset, Asset.id == Camera.asset_id)
        .join(Site, Site.id == Asset.site_id)
        .outerjoin(Photo, Photo.id == Camera.latest_photo_id)
        .outerjoin(Registration, Registration.id == Camera.current_registration_id)
        .order_by(Site.name, Asset.name, Camera.name, Camera.id)
    ).all()
    photo_ids = [p.id for _, _, _, p, _ in rows if p is not None]
    inferred: dict[int, InferredState] = {}
    if photo_ids:
        for row in session.scalars(
            select(InferredState)
            .where(InferredState.photo_id.in_(photo_ids))
            .order_by(InferredState.id)
        ):
            inferred[row.photo_id] = row  # the newest inference of each photo wins
    out = []
    for camera, asset, site, photo, reg in rows:
        age = _age(now, photo.captured_at) if photo is not None else None
        inf = inferred.get(photo.id) if photo is not None else None
        problems = []
        if photo is None:
            problems.append("no photo yet")
        elif age is not None and age > stale_s:
            problems.append(f"stale: no photo for {age / 60:.0f} min (limit {stale_s / 60:g} min)")
        if inf is not None and not inf.usable:
            problems.append(f"unusable: {inf.reason or 'no reason given'}")
        if reg is None:
            problems.append("not registered")
        out.append(
            {
                "id": camera.id,
                "name": camera.name,
                "mode": camera.mode,
                "asset_id": asset.id,
                "asset_name": asset.name,
                "site_id": site.id,
                "site_name": site.name,
                "timezone": site.timezone,
                "photo": None
                if photo is None
                else {
                    "id": photo.id,
                    "captured_at": _aware(photo.captured_at),
                    "age_s": age,
                    "width": photo.width,
                    "height": photo.height,
                },
                "registration": None
                if reg is None
                else {
                    "id": reg.id,
                    "d_pnp": reg.d_pnp,
                    "focal_length_scale": reg.focal_length_scale,
                    "rejected": len(reg.rejected_keypoints or []),
                },
                "inferred": None
                if inf is None
                else {
                    "state": inf.state,
                    "usable": inf.usable,
                    "reason": inf.reason,
                    "confidence": inf.confidence,
                },
                "stale": photo is None or (age is not None and age > stale_s),
                "unusable": inf is not None and not inf.usable,
                "problems": problems,
            }
        )
    return out


def asset_board(session: Session, *, now: dt.datetime) -> list[dict[str, Any]]:
    """Per site, every asset with a SCADA tag or a camera: both states, agreement, the last
    change (the newer of the SCADA reading and the inferred photo) and its alarm."""
    sites = list(session.scalars(select(Site).order_by(Site.name, Site.id)))
    with_camera = set(session.scalars(select(Camera.asset_id).distinct()))
    assets = list(session.scalars(select(Asset).order_by(Asset.name, Asset.id)))
    points = {p.asset_id: p for p in session.scalars(select(ScadaPoint))}
    by_asset: dict[int, list[Alarm]] = defaultdict(list)
    for alarm in _open_alarms(session, now):
        by_asset[alarm.asset_id].append(alarm)
    registered = dict(
        session.execute(
            select(Camera.asset_id, func.min(Camera.id))
            .where(Camera.current_registration_id.is_not(None))
            .group_by(Camera.asset_id)
        ).all()
    )
    any_camera = dict(
        session.execute(
            select(Camera.asset_id, func.min(Camera.id)).group_by(Camera.asset_id)
        ).all()
    )
    per_site: dict[int, list[dict[str, Any]]] = defaultdict(list)
    for asset in assets:
        if asset.scada_tag is None and asset.id not in with_camera:
            continue
        point = points.get(asset.id)
        inf = latest_usable_inference(session, asset.id)
        changes = [
            t
            for t in (
                _aware(point.source_time or point.received_at) if point else None,
                _aware(inf.captured_at) if inf else None,
            )
            if t is not None
        ]
        worst = _worst(by_asset.get(asset.id, []))
        per_site[asset.site_id].append(
            {
                "id": asset.id,
                "name": asset.name,
                "kind": asset.kind,
                "scada_tag": asset.scada_tag,
                "scada_state": point.state if point else None,
                "scada_quality": point.quality if point else None,
                "inferred_state": inf.state if inf else None,
                "confidence": inf.confidence if inf else None,
                "consistent": consistent(point, inf),
                "last_change": max(changes) if changes else None,
                "camera_id": inf.camera_id if inf else any_camera.get(asset.id),
                "scene_camera_id": registered.get(asset.id),
                "alarm": _alarm_brief(worst, now) if worst else None,
                "open_alarms": len(by_asset.get(asset.id, [])),
            }
        )
    return [
        {
            "id": s.id,
            "name": s.name,
            "kind": s.kind,
            "timezone": s.timezone,
            "assets": per_site.get(s.id, []),
        }
        for s in sites
    ]


def alarm_summary(session: Session, *, now: dt.datetime) -> dict[str, Any]:
    """Open alarms counted by priority × ISA-18.2 state; shelved and suppressed apart."""
    counts = {p: dict.fromkeys(ALARM_STATES, 0) for p in PRIORITIES}
    shelved = suppressed = 0
    for alarm in _open_alarms(session, now):
        brief = _alarm_brief(alarm, now)
        if brief["shelved"]:
            shelved += 1
            continue
        if alarm.suppressed:
            suppressed += 1
            continue
        counts.setdefault(alarm.priority, dict.fromkeys(ALARM_STATES, 0))
        counts[alarm.priority][brief["state"]] += 1
    return {"by_priority": counts, "shelved": shelved, "suppressed": suppressed}


def health(
    session: Session,
    *,
    now: dt.datetime,
    database: str,
    storage: str,
    queue_pending: int | None,
    immediate_jobs: bool,
) -> dict[str, Any]:
    leases = list(session.scalars(select(Lease).where(Lease.name.in_(WORKER_LEASES))))
    alive = [lease for lease in leases if _aware(lease.expires_at) > now]  # type: ignore[operator]
    jobs = dict.fromkeys(("queued", "running", "failed"), 0)
    for status, n in session.execute(select(Job.status, func.count()).group_by(Job.status)):
        if status in jobs:
            jobs[status] = int(n)
    oldest = session.scalar(select(func.min(Job.created_at)).where(Job.status == "queued"))
    newest_event = session.execute(
        select(Event.id, Event.created_at).order_by(Event.id.desc()).limit(1)
    ).first()
    sources = session.execute(
        select(ScadaPoint.source, func.max(ScadaPoint.received_at))
        .where(ScadaPoint.source.is_not(None), ScadaPoint.received_at.is_not(None))
        .group_by(ScadaPoint.source)
        .order_by(ScadaPoint.source)
    ).all()
    return {
        "database": database,
        "storage": storage,
        "worker": {
            # JOBS_URL=immediate runs jobs in the web process: there is no worker to watch.
            "mode": "in-process" if immediate_jobs else "queue",
            "alive": True if immediate_jobs else bool(alive),
            "owners": sorted({lease.owner for lease in alive}),
        },
        "queue": {
            "pending": queue_pending,
            "queued": jobs["queued"],
            "running": jobs["running"],
            "failed": jobs["failed"],
            "oldest_queued_age_s": _age(now, oldest),
        },
        "events": {
            "last_id": newest_event[0] if newest_event else 0,
            "last_age_s": _age(now, newest_event[1]) if newest_event else None,
        },
        "scada_sources": [
            {"source": str(source), "age_s": _age(now, newest)} for source, newest in sources
        ],
    }
