"""States of switches inferred from photos (paper 001 §2: the deflection-angle method)."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import Boolean, CheckConstraint, Float, ForeignKey, Index, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from models.base import Base, UTCDateTime, created_at_col, intpk

SWITCH_STATES = ("open", "closed", "intermediate")


class InferredState(Base):
    """One inference on one photo. `usable` False (too dark, too blurred, no registration…)
    means the row is kept for the record but never drives an alarm on its own; `reason` says
    why."""

    __tablename__ = "inferred_states"
    __table_args__ = (
        CheckConstraint(
            "state IS NULL OR state IN ('open', 'closed', 'intermediate')", name="state"
        ),
        Index("ix_inferred_states_asset_id_captured_at", "asset_id", "captured_at", "id"),
    )

    id: Mapped[intpk]
    photo_id: Mapped[int] = mapped_column(
        ForeignKey("photos.id", ondelete="CASCADE"), nullable=False, index=True
    )
    camera_id: Mapped[int] = mapped_column(
        ForeignKey("cameras.id", ondelete="CASCADE"), nullable=False
    )
    asset_id: Mapped[int] = mapped_column(
        ForeignKey("assets.id", ondelete="CASCADE"), nullable=False
    )
    captured_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, nullable=False)
    state: Mapped[str | None] = mapped_column(String(12))  # None when not usable
    angle_deg: Mapped[float | None] = mapped_column(Float)
    confidence: Mapped[float] = mapped_column(Float, nullable=False, default=0.0)
    usable: Mapped[bool] = mapped_column(Boolean, nullable=False)
    reason: Mapped[str | None] = mapped_column(Text)
    method: Mapped[str] = mapped_column(String(40), nullable=False)
    # region, blade line, thermal hottest point {x, y, value}, timings…
    details: Mapped[dict[str, Any]]
    created_at: Mapped[created_at_col]


class InferenceConfig(Base):
    """An operator's overrides of a camera's inference geometry and thresholds:
    {roi?: {x, y, width, height}, hinge?, tip_closed?, tip_open?: {x, y}, thresholds?: {…}}
    (pixels, DESIGN §4). Without a row the geometry comes from the registration alone."""

    __tablename__ = "inference_configs"

    id: Mapped[intpk]
    camera_id: Mapped[int] = mapped_column(
        ForeignKey("cameras.id", ondelete="CASCADE"), nullable=False, unique=True
    )
    config: Mapped[dict[str, Any]]
    updated_by: Mapped[str | None] = mapped_column(String(120))
    created_at: Mapped[created_at_col]
