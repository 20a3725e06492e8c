"""SCADA points (tag → asset), every sample they report, and every message we refused.

States follow IEC 61850 Dbpos / IEC 60870-5-104 double points (DESIGN §7): intermediate (00),
open (01), closed (10), bad (11). Quality is `good | uncertain | bad` (OPC UA severity)."""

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
from sqlalchemy.orm import Mapped, mapped_column

from models.base import Base, UTCDateTime, created_at_col, intpk, utcnow

SCADA_STATES = ("open", "closed", "intermediate", "bad")
SCADA_QUALITIES = ("good", "uncertain", "bad")
SCADA_SOURCES = ("push", "poll", "opcua", "iec104", "simulator")


class ScadaPoint(Base):
    """One SCADA point; it mirrors the newest sample so the report is one read per asset."""

    __tablename__ = "scada_points"
    __table_args__ = (
        CheckConstraint(
            "state IS NULL OR state IN ('open', 'closed', 'intermediate', 'bad')", name="state"
        ),
        CheckConstraint(
            "quality IS NULL OR quality IN ('good', 'uncertain', 'bad')", name="quality"
        ),
    )

    id: Mapped[intpk]
    tag: Mapped[str] = mapped_column(String(120), nullable=False, unique=True)
    asset_id: Mapped[int] = mapped_column(
        ForeignKey("assets.id", ondelete="CASCADE"), nullable=False, unique=True
    )
    state: Mapped[str | None] = mapped_column(String(12))
    quality: Mapped[str | None] = mapped_column(String(10))
    source_time: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    received_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    # When the reported state last changed (travel and stuck timers start here).
    state_since: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    source: Mapped[str | None] = mapped_column(String(12))


class ScadaSample(Base):
    __tablename__ = "scada_samples"
    __table_args__ = (
        CheckConstraint("state IN ('open', 'closed', 'intermediate', 'bad')", name="state"),
        CheckConstraint("quality IN ('good', 'uncertain', 'bad')", name="quality"),
        Index("ix_scada_samples_point_id_received_at", "point_id", "received_at", "id"),
    )

    id: Mapped[intpk]
    point_id: Mapped[int] = mapped_column(
        ForeignKey("scada_points.id", ondelete="CASCADE"), nullable=False
    )
    asset_id: Mapped[int] = mapped_column(
        ForeignKey("assets.id", ondelete="CASCADE"), nullable=False, index=True
    )
    state: Mapped[str] = mapped_column(String(12), nullable=False)
    quality: Mapped[str] = mapped_column(String(10), nullable=False)
    source_time: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    received_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, nullable=False)
    source: Mapped[str] = mapped_column(String(12), nullable=False)
    # The raw value as it arrived (dbpos integer, OPC UA status code…), for the record.
    raw: Mapped[dict[str, Any] | None]


class ScadaRejection(Base):
    """A message (or one item of it) we refused, kept for operators to read."""

    __tablename__ = "scada_rejections"

    id: Mapped[intpk]
    received_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, nullable=False, index=True)
    source: Mapped[str] = mapped_column(String(12), nullable=False)
    principal: Mapped[str | None] = mapped_column(String(120))
    item_index: Mapped[int | None] = mapped_column(Integer)
    field: Mapped[str] = mapped_column(String(120), nullable=False)
    message: Mapped[str] = mapped_column(Text, nullable=False)
    # The offending item (or the first bytes of an unparseable body, as a string).
    payload: Mapped[dict[str, Any] | None]


class ScadaIec104Link(Base):
    """A site's IEC 60870-5-104 link to an RTU or gateway (services/scada/iec104.py): where
    to connect and which double points, by common address and IOA, are which asset tags.
    `points` is `[{common_address, ioa, tag}]`, validated by services/scada/links.py."""

    __tablename__ = "scada_iec104_links"
    __table_args__ = (
        UniqueConstraint("host", "port"),
        CheckConstraint("port BETWEEN 1 AND 65535", name="port"),
    )

    id: Mapped[intpk]
    site_id: Mapped[int] = mapped_column(
        ForeignKey("sites.id", ondelete="CASCADE"), nullable=False, index=True
    )
    host: Mapped[str] = mapped_column(String(253), nullable=False)
    port: Mapped[int] = mapped_column(Integer, nullable=False)
    points: Mapped[list[Any]] = mapped_column(nullable=False)
    enabled: Mapped[bool] = mapped_column(Boolean, nullable=False, default=True)
    created_at: Mapped[created_at_col]
    updated_at: Mapped[dt.datetime] = mapped_column(
        UTCDateTime, nullable=False, default=utcnow, onupdate=utcnow
    )


__all__ = [
    "SCADA_QUALITIES",
    "SCADA_SOURCES",
    "SCADA_STATES",
    "ScadaIec104Link",
    "ScadaPoint",
    "ScadaRejection",
    "ScadaSample",
]
