"""SCADA vs inferred state per asset (`GET /scada/report`), for middleware and VR clients."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Asset, InferredState, ScadaPoint
from services.pagination import Page, paginate


def latest_usable_inference(session: Session, asset_id: int) -> InferredState | None:
    return session.scalar(
        select(InferredState)
        .where(InferredState.asset_id == asset_id, InferredState.usable.is_(True))
        .order_by(InferredState.captured_at.desc(), InferredState.id.desc())
        .limit(1)
    )


def consistent(point: ScadaPoint | None, inferred: InferredState | None) -> bool | None:
    """True/False when both sides can be compared; None when one is missing, SCADA quality is
    bad, or SCADA reports the switch travelling (intermediate)."""
    if point is None or inferred is None or inferred.state is None or point.state is None:
        return None
    if point.quality == "bad" or point.state in ("bad", "intermediate"):
        return None
    return point.state == inferred.state


def report_item(session: Session, asset: Asset) -> dict[str, Any]:
    point = session.scalar(select(ScadaPoint).where(ScadaPoint.asset_id == asset.id))
    inferred = latest_usable_inference(session, asset.id)
    return {
        "asset_id": asset.id,
        "asset_name": asset.name,
        "site_id": asset.site_id,
        "scada_tag": asset.scada_tag,
        "scada_state": point.state if point else None,
        "scada_quality": point.quality if point else None,
        "scada_source_time": point.source_time if point else None,
        "scada_received_at": point.received_at if point else None,
        "inferred_state": inferred.state if inferred else None,
        "angle_deg": inferred.angle_deg if inferred else None,
        "confidence": inferred.confidence if inferred else None,
        "photo_id": inferred.photo_id if inferred else None,
        "camera_id": inferred.camera_id if inferred else None,
        "captured_at": inferred.captured_at if inferred else None,
        "consistent": consistent(point, inferred),
    }


def scada_report(
    session: Session, *, site_id: int | None, limit: int, cursor: str | None
) -> Page[dict[str, Any]]:
    """Every asset with a SCADA tag, by id."""
    stmt = select(Asset).where(Asset.scada_tag.is_not(None))
    if site_id is not None:
        stmt = stmt.where(Asset.site_id == site_id)
    page = paginate(session, stmt, Asset.id, limit=limit, cursor=cursor)
    return Page([report_item(session, a) for a in page.items], page.next_cursor)
