"""The demo's SCADA simulator (`flask scada simulate`): switching with travel time and
injected discrepancies, written through the push service (`ingest_batch`, source
"simulator"). Assets whose photos are inferred follow the photo, so that only the injected
discrepancies alarm; assets without inference switch freely."""

from __future__ import annotations

import datetime as dt
import random
from dataclasses import dataclass, field

from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Asset, ScadaPoint
from services.scada.ingest import ingest_batch
from services.scada.report import latest_usable_inference

OPPOSITE = {"open": "closed", "closed": "open", "intermediate": "closed"}


@dataclass
class Simulator:
    rng: random.Random
    travel_s: float = 2.0
    hold_s: float = 20.0
    discrepancy_every: int = 4
    actions: int = 0
    # (due time, tag, state) pushes still to make: travel ends, discrepancies put right
    _due: list[tuple[dt.datetime, str, str]] = field(default_factory=list)

    def pending(self) -> bool:
        return bool(self._due)

    def _push(self, session: Session, tag: str, state: str, now: dt.datetime) -> None:
        ingest_batch(
            session,
            [{"tag": tag, "state": state, "source_time": now.isoformat()}],
            source="simulator",
            principal="simulator",
            now=now,
            atomic=True,
        )

    def tags(self, session: Session, site_id: int | None) -> list[str]:
        stmt = select(Asset.scada_tag).where(Asset.scada_tag.is_not(None))
        if site_id is not None:
            stmt = stmt.where(Asset.site_id == site_id)
        return [str(t) for t in session.scalars(stmt)]

    def act(self, session: Session, now: dt.datetime, *, site_id: int | None = None) -> str:
        stmt = select(Asset).where(Asset.scada_tag.is_not(None)).order_by(Asset.id)
        if site_id is not None:
            stmt = stmt.where(Asset.site_id == site_id)
        busy = {tag for _, tag, _ in self._due}
        assets = [a for a in session.scalars(stmt) if a.scada_tag not in busy]
        if not assets:
            return ""
        asset = self.rng.choice(assets)
        tag = str(asset.scada_tag)
        self.actions += 1
        inferred = latest_usable_inference(session, asset.id)
        point = session.scalar(select(ScadaPoint).where(ScadaPoint.asset_id == asset.id))
        current = point.state if point and point.state else "closed"
        if inferred is not None and inferred.state:
            truth = inferred.state
            if self.discrepancy_every and self.actions % self.discrepancy_every == 0:
                wrong = OPPOSITE.get(truth, "open")
                self._push(session, tag, wrong, now)
                self._due.append((now + dt.timedelta(seconds=self.hold_s), tag, truth))
                return f"{tag}: injected discrepancy, SCADA {wrong} vs photo {truth}"
            self._push(session, tag, "intermediate", now)
            self._due.append((now + dt.timedelta(seconds=self.travel_s), tag, truth))
            return f"{tag}: travels to {truth} (follows its photo)"
        target = OPPOSITE.get(current, "open")
        self._push(session, tag, "intermediate", now)
        self._due.append((now + dt.timedelta(seconds=self.travel_s), tag, target))
        return f"{tag}: switches {current} → {target}"

    def flush_due(self, session: Session, now: dt.datetime) -> None:
        due = [d for d in self._due if d[0] <= now]
        self._due = [d for d in self._due if d[0] > now]
        for _, tag, state in due:
            self._push(session, tag, state, now)
