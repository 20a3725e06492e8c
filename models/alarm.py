"""Alarms (ISA-18.2 / IEC 62682 / OPC UA Part 9, DESIGN §7), the condition each one stands
for, and the journal of every transition."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import (
    Boolean,
    CheckConstraint,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import Mapped, mapped_column, relationship

from models.base import Base, UTCDateTime, intpk

ALARM_CONDITIONS = ("position_mismatch", "stuck_intermediate", "scada_quality_bad", "image_stale")
ALARM_PRIORITIES = ("critical", "high", "medium", "low")
_CONDITIONS_SQL = ", ".join(f"'{c}'" for c in ALARM_CONDITIONS)


class AlarmCondition(Base):
    """The standing state of one condition of one asset. One row per (asset, type): it holds
    the on-delay timer and points at the alarm raised for the current standing condition,
    so a second alarm cannot be raised while it stands (paper 001 §5.3)."""

    __tablename__ = "alarm_conditions"
    __table_args__ = (
        UniqueConstraint("asset_id", "condition"),
        CheckConstraint(f"condition IN ({_CONDITIONS_SQL})", name="condition"),
    )

    id: Mapped[intpk]
    asset_id: Mapped[int] = mapped_column(
        ForeignKey("assets.id", ondelete="CASCADE"), nullable=False
    )
    condition: Mapped[str] = mapped_column(String(24), nullable=False)
    # Since when the condition has stood without a break (None: it does not stand).
    true_since: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    evaluated_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    alarm_id: Mapped[int | None] = mapped_column(ForeignKey("alarms.id", ondelete="SET NULL"))


class Alarm(Base):
    __tablename__ = "alarms"
    __table_args__ = (
        CheckConstraint(f"condition IN ({_CONDITIONS_SQL})", name="condition"),
        CheckConstraint("priority IN ('critical', 'high', 'medium', 'low')", name="priority"),
        Index("ix_alarms_asset_id_condition_raised_at", "asset_id", "condition", "raised_at"),
        Index("ix_alarms_active_acknowledged", "active", "acknowledged"),
    )

    id: Mapped[intpk]
    asset_id: Mapped[int] = mapped_column(
        ForeignKey("assets.id", ondelete="CASCADE"), nullable=False
    )
    site_id: Mapped[int] = mapped_column(
        ForeignKey("sites.id", ondelete="CASCADE"), nullable=False, index=True
    )
    condition: Mapped[str] = mapped_column(String(24), nullable=False)
    priority: Mapped[str] = mapped_column(String(10), nullable=False)
    severity: Mapped[int] = mapped_column(Integer, nullable=False)  # OPC UA 1..1000
    message: Mapped[str] = mapped_column(Text, nullable=False)
    active: Mapped[bool] = mapped_column(Boolean, nullable=False, default=True)
    acknowledged: Mapped[bool] = mapped_column(Boolean, nullable=False, default=False)
    confirmed: Mapped[bool] = mapped_column(Boolean, nullable=False, default=False)
    suppressed: Mapped[bool] = mapped_column(Boolean, nullable=False, default=False)
    shelved_until: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    condition_since: Mapped[dt.datetime] = mapped_column(UTCDateTime, nullable=False)
    raised_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, nullable=False)
    cleared_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    acknowledged_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    acknowledged_by: Mapped[str | None] = mapped_column(String(120))
    confirmed_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    confirmed_by: Mapped[str | None] = mapped_column(String(120))
    # The evidence at raise time: SCADA state and quality, inferred state, photo…
    details: Mapped[dict[str, Any]]

    journal: Mapped[list[AlarmEvent]] = relationship(
        back_populates="alarm",
        cascade="all, delete-orphan",
        order_by="AlarmEvent.id",
        passive_deletes=True,
    )


class AlarmEvent(Base):
    """One transition of one alarm: who, when, what, why."""

    __tablename__ = "alarm_events"

    id: Mapped[intpk]
    alarm_id: Mapped[int] = mapped_column(
        ForeignKey("alarms.id", ondelete="CASCADE"), nullable=False, index=True
    )
    at: Mapped[dt.datetime] = mapped_column(UTCDateTime, nullable=False)
    action: Mapped[str] = mapped_column(String(24), nullable=False)
    user: Mapped[str] = mapped_column(String(120), nullable=False)
    comment: Mapped[str | None] = mapped_column(Text)
    details: Mapped[dict[str, Any] | None]

    alarm: Mapped[Alarm] = relationship(back_populates="journal")


__all__ = ["ALARM_CONDITIONS", "ALARM_PRIORITIES", "Alarm", "AlarmCondition", "AlarmEvent"]
