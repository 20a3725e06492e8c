"""360° tours (paper 000, issue 16 §2): a series of rig captures of one site stitched into
equirectangular panoramas, one station per capture, ordered along the tunnel's chainage."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import Float, ForeignKey, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column, relationship

from models.base import Base, UTCDateTime, created_at_col, intpk, name_col

TOUR_STATES = ("queued", "processing", "done", "failed")


class Tour(Base):
    """A tour of a site built by one job from `capture_ids`; `params` are the stitch's
    (width, levels, method, sphere radius), `stats` the seams and timings of the run."""

    __tablename__ = "tours"

    id: Mapped[intpk]
    site_id: Mapped[int] = mapped_column(
        ForeignKey("sites.id", ondelete="CASCADE"), nullable=False, index=True
    )
    name: Mapped[name_col]
    status: Mapped[str] = mapped_column(String(12), nullable=False, default="queued")
    capture_ids: Mapped[list[Any]]
    params: Mapped[dict[str, Any]]
    stats: Mapped[dict[str, Any] | None]
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    error: Mapped[str | None] = mapped_column(Text)
    created_by: Mapped[str | None] = mapped_column(String(120))
    created_at: Mapped[created_at_col]
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)

    stations: Mapped[list[TourStation]] = relationship(
        back_populates="tour",
        cascade="all, delete-orphan",
        passive_deletes=True,
        order_by="TourStation.index",
    )


class TourStation(Base):
    """One stop of a tour: the rig capture, its centre and `R_world_from_rig` (WCS), its
    chainage along the fitted tunnel (metres; along the captures' path without a fit), and
    its panorama, stored once per level (`levels`: [{width, height, key, bytes}], level 0 the
    full size)."""

    __tablename__ = "tour_stations"
    __table_args__ = (UniqueConstraint("tour_id", "index"),)

    id: Mapped[intpk]
    tour_id: Mapped[int] = mapped_column(
        ForeignKey("tours.id", ondelete="CASCADE"), nullable=False, index=True
    )
    index: Mapped[int] = mapped_column(Integer, nullable=False)
    capture_id: Mapped[int | None] = mapped_column(
        ForeignKey("rig_captures.id", ondelete="SET NULL"), index=True
    )
    chainage_m: Mapped[float] = mapped_column(Float, nullable=False)
    position: Mapped[list[Any]]  # rig centre, WCS metres
    R_world_from_rig: Mapped[list[Any]]
    surface: Mapped[str] = mapped_column(String(10), nullable=False)  # cylinder | sphere
    surface_detail: Mapped[dict[str, Any]]
    levels: Mapped[list[Any]]
    photometry: Mapped[dict[str, Any]]  # {gains: per camera (B, G, R), vignetting: [c1, c2]}
    coverage: Mapped[float] = mapped_column(Float, nullable=False)
    seams: Mapped[dict[str, Any]]

    tour: Mapped[Tour] = relationship(back_populates="stations")
