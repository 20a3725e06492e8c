"""Sites and their assets; an asset carries named model keypoints in world metres."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from sqlalchemy import CheckConstraint, Float, ForeignKey, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column, relationship

from models.base import Base, created_at_col, intpk, name_col

if TYPE_CHECKING:
    from models.camera import Camera

SITE_KINDS = ("substation", "tunnel", "building", "other")


class Site(Base):
    __tablename__ = "sites"
    __table_args__ = (
        UniqueConstraint("name"),
        CheckConstraint("kind IN ('substation', 'tunnel', 'building', 'other')", name="kind"),
    )

    id: Mapped[intpk]
    name: Mapped[name_col]
    kind: Mapped[str] = mapped_column(String(20), nullable=False)
    description: Mapped[str | None] = mapped_column(Text)
    timezone: Mapped[str] = mapped_column(String(64), nullable=False, default="UTC")
    # Engine frame: unity = S·w + o (DESIGN §4). None means the default swap of y and z.
    axis_mapping: Mapped[dict[str, Any] | None]
    created_at: Mapped[created_at_col]

    assets: Mapped[list[Asset]] = relationship(
        back_populates="site", cascade="all, delete-orphan", order_by="Asset.id"
    )


class Asset(Base):
    __tablename__ = "assets"
    __table_args__ = (UniqueConstraint("site_id", "name"),)

    id: Mapped[intpk]
    site_id: Mapped[int] = mapped_column(
        ForeignKey("sites.id", ondelete="CASCADE"), nullable=False, index=True
    )
    name: Mapped[name_col]
    kind: Mapped[str] = mapped_column(String(40), nullable=False)
    scada_tag: Mapped[str | None] = mapped_column(String(120), unique=True)
    created_at: Mapped[created_at_col]

    site: Mapped[Site] = relationship(back_populates="assets")
    model_keypoints: Mapped[list[ModelKeypoint]] = relationship(
        back_populates="asset", cascade="all, delete-orphan", order_by="ModelKeypoint.id"
    )
    cameras: Mapped[list[Camera]] = relationship(
        back_populates="asset", cascade="all, delete-orphan", order_by="Camera.id"
    )


class ModelKeypoint(Base):
    """A named 3D point of an asset's model, world frame (z up), metres."""

    __tablename__ = "model_keypoints"
    __table_args__ = (UniqueConstraint("asset_id", "name"),)

    id: Mapped[intpk]
    asset_id: Mapped[int] = mapped_column(
        ForeignKey("assets.id", ondelete="CASCADE"), nullable=False, index=True
    )
    name: Mapped[str] = mapped_column(String(64), nullable=False)
    x: Mapped[float] = mapped_column(Float, nullable=False)
    y: Mapped[float] = mapped_column(Float, nullable=False)
    z: Mapped[float] = mapped_column(Float, nullable=False)

    asset: Mapped[Asset] = relationship(back_populates="model_keypoints")


__all__ = ["SITE_KINDS", "Asset", "ModelKeypoint", "Site"]
