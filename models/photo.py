"""Photos from field cameras, their kept thumbnails, and the durable event log."""

from __future__ import annotations

import datetime as dt
from typing import TYPE_CHECKING, Any

from sqlalchemy import BigInteger, Float, ForeignKey, Index, Integer, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column, relationship

from models.base import Base, UTCDateTime, created_at_col, intpk

if TYPE_CHECKING:
    from models.camera import Camera


class Photo(Base):
    """One image as the camera server sent it; the bytes live in storage under `storage_key`
    (content-addressed by `sha256`)."""

    __tablename__ = "photos"
    __table_args__ = (
        UniqueConstraint("camera_id", "sha256"),
        Index("ix_photos_camera_id_captured_at", "camera_id", "captured_at", "id"),
    )

    id: Mapped[intpk]
    camera_id: Mapped[int] = mapped_column(
        ForeignKey("cameras.id", ondelete="CASCADE"), nullable=False
    )
    storage_key: Mapped[str] = mapped_column(String(255), nullable=False)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False)
    content_type: Mapped[str] = mapped_column(String(40), nullable=False)
    width: Mapped[int] = mapped_column(Integer, nullable=False)
    height: Mapped[int] = mapped_column(Integer, nullable=False)
    bit_depth: Mapped[int] = mapped_column(Integer, nullable=False)
    channels: Mapped[int] = mapped_column(Integer, nullable=False)
    bytes: Mapped[int] = mapped_column(BigInteger, nullable=False)
    captured_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, nullable=False)
    captured_at_source: Mapped[str] = mapped_column(
        String(10), nullable=False
    )  # form|exif|received
    received_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, nullable=False)
    exposure_s: Mapped[float | None] = mapped_column(Float)
    uploaded_by: Mapped[str | None] = mapped_column(String(120))

    camera: Mapped[Camera] = relationship(foreign_keys=[camera_id])
    thumbnails: Mapped[list[Thumbnail]] = relationship(
        back_populates="photo", cascade="all, delete-orphan", passive_deletes=True
    )


class Thumbnail(Base):
    """A downscaled copy made once per (photo, max_side) and kept."""

    __tablename__ = "thumbnails"
    __table_args__ = (UniqueConstraint("photo_id", "max_side"),)

    id: Mapped[intpk]
    photo_id: Mapped[int] = mapped_column(
        ForeignKey("photos.id", ondelete="CASCADE"), nullable=False
    )
    max_side: Mapped[int] = mapped_column(Integer, nullable=False)
    storage_key: Mapped[str] = mapped_column(String(255), nullable=False)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False)
    content_type: Mapped[str] = mapped_column(String(40), nullable=False)
    width: Mapped[int] = mapped_column(Integer, nullable=False)
    height: Mapped[int] = mapped_column(Integer, nullable=False)
    bytes: Mapped[int] = mapped_column(BigInteger, nullable=False)
    created_at: Mapped[created_at_col]

    photo: Mapped[Photo] = relationship(back_populates="thumbnails")


class Event(Base):
    """The durable event log behind SSE and long-poll (DESIGN §6): ids only grow."""

    __tablename__ = "events"

    id: Mapped[int] = mapped_column(
        BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True
    )
    type: Mapped[str] = mapped_column(String(60), nullable=False, index=True)
    data: Mapped[dict[str, Any]]
    created_at: Mapped[created_at_col]
