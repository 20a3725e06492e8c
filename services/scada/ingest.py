"""Every SCADA feed (push, poll, OPC UA gateway, simulator) writes through `ingest_batch`.

Validation: a batch is all-or-nothing for push clients. If any item is bad, nothing of the
batch is stored, every bad item is recorded in the rejection log (`scada_rejections`) and the
caller answers 422 naming each bad field with its index (`[3].state`). Feeds without a client
to answer (poll, OPC UA) use `atomic=False`: good items go through, bad ones are recorded.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Asset, ScadaPoint, ScadaRejection, ScadaSample
from models.base import unstorable_reason, utcnow
from services import events
from services.scada.values import (
    ValueError_,
    effective_quality,
    normalise_quality,
    state_from_double_point,
)

STATES = ("open", "closed", "intermediate", "bad")
ITEM_FIELDS = {"tag", "state", "dbpos", "quality", "quality_kind", "source_time"}


@dataclass(frozen=True)
class ScadaLimits:
    """How far a source time may lie ahead of our clock, or behind it, before we refuse it."""

    future_skew_s: float = 5.0
    max_age_s: float = 3600.0
    batch_max: int = 1000


@dataclass(frozen=True)
class Reading:
    tag: str
    state: str
    quality: str
    source_time: dt.datetime | None
    raw: dict[str, Any]


@dataclass
class Problem:
    index: int | None
    field: str
    message: str
    payload: Any = None

    @property
    def path(self) -> str:
        return self.field if self.index is None else f"[{self.index}].{self.field}"


@dataclass
class BatchResult:
    samples: list[ScadaSample] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)


def _parse_time(value: Any) -> dt.datetime:
    if not isinstance(value, str):
        raise ValueError_("source_time must be an ISO 8601 string with a time zone", "source_time")
    try:
        parsed = dt.datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError:
        raise ValueError_(
            f"source_time is not an ISO 8601 time: {value!r}", "source_time"
        ) from None
    if parsed.tzinfo is None:
        raise ValueError_("source_time needs a time zone (e.g. Z or +00:00)", "source_time")
    return parsed.astimezone(dt.UTC)


def parse_item(
    item: Any, *, now: dt.datetime, limits: ScadaLimits, known_tags: set[str]
) -> Reading:
    """One pushed item → a Reading, or ValueError_ naming the bad field."""
    if not isinstance(item, dict):
        raise ValueError_(f"each item must be a JSON object, not {type(item).__name__}", "item")
    extra = sorted(set(item) - ITEM_FIELDS)
    if extra:
        raise ValueError_(f"unknown field {extra[0]!r}; allowed: {sorted(ITEM_FIELDS)}", extra[0])
    tag = item.get("tag")
    if not isinstance(tag, str) or not tag.strip():
        raise ValueError_("tag must be a non-empty string", "tag")
    if tag not in known_tags:
        raise ValueError_(f"unknown tag {tag!r}: no asset has this scada_tag", "tag")
    has_state, has_dbpos = "state" in item, "dbpos" in item
    if has_state == has_dbpos:
        raise ValueError_("give exactly one of state (a word) or dbpos (0..3)", "state")
    if has_dbpos:
        state = state_from_double_point(item["dbpos"])
    else:
        state = item["state"]
        if not isinstance(state, str) or state not in STATES:
            raise ValueError_(
                f"state must be one of {', '.join(STATES)} (or send dbpos 0..3), not {state!r}",
                "state",
            )
    kind = item.get("quality_kind")
    if kind not in (None, "opcua", "iec104"):
        raise ValueError_("quality_kind must be opcua or iec104", "quality_kind")
    quality = effective_quality(state, normalise_quality(item.get("quality"), kind=kind))
    source_time = None
    if item.get("source_time") is not None:
        source_time = _parse_time(item["source_time"])
        if source_time > now + dt.timedelta(seconds=limits.future_skew_s):
            raise ValueError_(
                f"source_time {source_time.isoformat()} lies more than "
                f"{limits.future_skew_s:g} s in the future (server time {now.isoformat()})",
                "source_time",
            )
        if source_time < now - dt.timedelta(seconds=limits.max_age_s):
            raise ValueError_(
                f"source_time {source_time.isoformat()} is stale: older than "
                f"{limits.max_age_s:g} s (server time {now.isoformat()})",
                "source_time",
            )
    return Reading(tag.strip(), state, quality, source_time, dict(item))


def _tags(session: Session) -> dict[str, int]:
    rows = session.execute(select(Asset.scada_tag, Asset.id).where(Asset.scada_tag.is_not(None)))
    return {tag: asset_id for tag, asset_id in rows}


def record_problems(
    session: Session,
    problems: list[Problem],
    *,
    source: str,
    principal: str | None,
    now: dt.datetime | None = None,
) -> None:
    at = now or utcnow()
    for p in problems:
        payload = p.payload if isinstance(p.payload, dict) else {"value": repr(p.payload)[:2000]}
        if unstorable_reason(payload):
            # A refused item is kept as evidence even when it could not be stored as sent
            # (a NUL, a non-finite number): as its repr, which every backend can hold.
            payload = {"value": repr(p.payload)[:2000]}
        session.add(
            ScadaRejection(
                received_at=at,
                source=source,
                principal=principal,
                item_index=p.index,
                field=p.path.replace("\x00", "\\u0000")[:120],
                message=p.message.replace("\x00", "\\u0000"),
                payload=payload if p.payload is not None else None,
            )
        )
    session.flush()


def ingest_batch(
    session: Session,
    items: Any,
    *,
    source: str,
    principal: str | None = None,
    now: dt.datetime | None = None,
    limits: ScadaLimits | None = None,
    atomic: bool = True,
) -> BatchResult:
    """Validate and store a batch of readings, then evaluate the alarms of each asset.

    Problems are recorded in the rejection log here; with `atomic`, a batch with any problem
    stores no sample. The caller commits (the rejection rows too, even when it answers 422).
    """
    from services import alarms

    now = now or utcnow()
    limits = limits or ScadaLimits()
    result = BatchResult()
    if not isinstance(items, list):
        result.problems.append(
            Problem(None, "body", "the body must be a JSON array of readings", items)
        )
    elif len(items) > limits.batch_max:
        result.problems.append(
            Problem(None, "body", f"at most {limits.batch_max} readings per batch", None)
        )
    readings: list[Reading] = []
    if not result.problems:
        tags = _tags(session)
        for i, item in enumerate(items):
            try:
                readings.append(parse_item(item, now=now, limits=limits, known_tags=set(tags)))
            except ValueError_ as exc:
                result.problems.append(Problem(i, exc.field, str(exc), item))
    if result.problems:
        record_problems(session, result.problems, source=source, principal=principal, now=now)
        if atomic:
            return result
    if not readings:
        return result
    tags = _tags(session)
    touched: dict[int, None] = {}
    for reading in readings:
        result.samples.append(_store(session, tags[reading.tag], reading, source, now))
        touched[tags[reading.tag]] = None
    session.flush()
    for asset_id in touched:
        alarms.evaluate_asset(session, asset_id, now)
    return result


def _store(
    session: Session, asset_id: int, reading: Reading, source: str, now: dt.datetime
) -> ScadaSample:
    point = session.scalar(select(ScadaPoint).where(ScadaPoint.asset_id == asset_id))
    if point is None or point.tag != reading.tag:
        if point is None:
            point = ScadaPoint(tag=reading.tag, asset_id=asset_id)
            session.add(point)
        else:  # the asset's tag was renamed
            point.tag = reading.tag
        session.flush()
    sample = ScadaSample(
        point_id=point.id,
        asset_id=asset_id,
        state=reading.state,
        quality=reading.quality,
        source_time=reading.source_time,
        received_at=now,
        source=source,
        raw=reading.raw,
    )
    session.add(sample)
    # Out-of-order samples are kept in the history but do not overwrite a newer value.
    newer = (
        point.source_time is not None
        and reading.source_time is not None
        and reading.source_time < point.source_time
    )
    if not newer:
        if point.state != reading.state:
            point.state_since = reading.source_time or now
        point.state = reading.state
        point.quality = reading.quality
        point.source_time = reading.source_time
        point.received_at = now
        point.source = source
        events.publish(
            session,
            "scada.state",
            {
                "asset_id": asset_id,
                "tag": reading.tag,
                "state": reading.state,
                "quality": reading.quality,
                "source_time": reading.source_time.isoformat() if reading.source_time else None,
                "received_at": now.isoformat(),
                "source": source,
            },
        )
    return sample


def list_rejections(
    session: Session, *, limit: int, cursor: str | None, since: dt.datetime | None = None
) -> Any:
    from services.pagination import paginate

    stmt = select(ScadaRejection)
    if since is not None:
        stmt = stmt.where(ScadaRejection.received_at >= since)
    return paginate(session, stmt, ScadaRejection.id, limit=limit, cursor=cursor, descending=True)


def rejection_dict(r: ScadaRejection) -> dict[str, Any]:
    return {
        "id": r.id,
        "received_at": r.received_at,
        "source": r.source,
        "principal": r.principal,
        "index": r.item_index,
        "field": r.field,
        "message": r.message,
        "payload": r.payload,
    }
