"""Cameras (one fixed view each; a PTZ preset is its own camera), their keypoints and
every registration run (the camera points at its current one)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from sqlalchemy import CheckConstraint, Float, ForeignKey, Integer, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column, relationship

from models.base import Base, created_at_col, intpk, name_col

if TYPE_CHECKING:
    from models.site import Asset

CAMERA_MODES = ("color", "thermal")


class Camera(Base):
    __tablename__ = "cameras"
    __table_args__ = (
        UniqueConstraint("asset_id", "name"),
        CheckConstraint("mode IN ('color', 'thermal')", name="mode"),
        CheckConstraint("width > 0 AND height > 0", name="size_positive"),
    )

    id: Mapped[intpk]
    asset_id: Mapped[int] = mapped_column(
        ForeignKey("assets.id", ondelete="CASCADE"), nullable=False, index=True
    )
    name: Mapped[name_col]
    mode: Mapped[str] = mapped_column(String(10), nullable=False)
    width: Mapped[int] = mapped_column(Integer, nullable=False)
    height: Mapped[int] = mapped_column(Integer, nullable=False)
    device: Mapped[str | None] = mapped_column(String(120))
    preset: Mapped[str | None] = mapped_column(String(64))
    # Known intrinsics {fx, fy, cx, cy} in pixels; None means "find f" (paper 001 §4).
    intrinsics: Mapped[dict[str, Any] | None]
    dav_threshold_px: Mapped[float] = mapped_column(Float, nullable=False, default=50.0)
    current_registration_id: Mapped[int | None] = mapped_column(
        ForeignKey("registrations.id", use_alter=True, ondelete="SET NULL")
    )
    # The newest photo by capture time, kept so the latest-photo request is one lookup.
    latest_photo_id: Mapped[int | None] = mapped_column(
        ForeignKey("photos.id", use_alter=True, ondelete="SET NULL")
    )
    created_at: Mapped[created_at_col]

    asset: Mapped[Asset] = relationship(back_populates="cameras")
    keypoints: Mapped[list[Keypoint]] = relationship(
        back_populates="camera", cascade="all, delete-orphan", order_by="Keypoint.id"
    )
    registrations: Mapped[list[Registration]] = relationship(
        back_populates="camera",
        cascade="all, delete-orphan",
        foreign_keys="Registration.camera_id",
        order_by="Registration.id",
        passive_deletes=True,
    )
    current_registration: Mapped[Registration | None] = relationship(
        foreign_keys=[current_registration_id], post_update=True
    )


class Keypoint(Base):
    """A named pixel of the camera's photo; the name matches a model keypoint of the asset."""

    __tablename__ = "keypoints"
    __table_args__ = (UniqueConstraint("camera_id", "name"),)

    id: Mapped[intpk]
    camera_id: Mapped[int] = mapped_column(
        ForeignKey("cameras.id", ondelete="CASCADE"), nullable=False, index=True
    )
    name: Mapped[str] = mapped_column(String(64), nullable=False)
    x: Mapped[float] = mapped_column(Float, nullable=False)
    y: Mapped[float] = mapped_column(Float, nullable=False)
    xn: Mapped[float] = mapped_column(Float, nullable=False)
    yn: Mapped[float] = mapped_column(Float, nullable=False)

    camera: Mapped[Camera] = relationship(back_populates="keypoints")


class Registration(Base):
    """One calibration run, stored in WCS; frames are converted on the way out."""

    __tablename__ = "registrations"

    id: Mapped[intpk]
    camera_id: Mapped[int] = mapped_column(
        ForeignKey("cameras.id", ondelete="CASCADE"), nullable=False, index=True
    )
    method: Mapped[str] = mapped_column(String(20), nullable=False)
    params: Mapped[dict[str, Any]]
    focal_length_scale: Mapped[float] = mapped_column(Float, nullable=False)
    # K as {fx, fy, cx, cy, width, height}
    intrinsics: Mapped[dict[str, Any]]
    R_cam_from_world: Mapped[list[Any]]  # 3×3, row-major
    t_cam_from_world: Mapped[list[Any]]  # 3
    d_pnp: Mapped[float] = mapped_column(Float, nullable=False)
    ex_pct: Mapped[float] = mapped_column(Float, nullable=False)
    ey_pct: Mapped[float] = mapped_column(Float, nullable=False)
    n_keypoints: Mapped[int] = mapped_column(Integer, nullable=False)
    # [{name, x, y, dx, dy, rejected}] for every matched keypoint
    residuals: Mapped[list[Any]]
    rejected_keypoints: Mapped[list[Any]]
    # {center: [3], width, height, distance} in WCS; rotation = the camera's
    overlay: Mapped[dict[str, Any]]
    search_trace: Mapped[list[Any]]  # [[f, d_pnp], ...]
    elapsed_ms: Mapped[float] = mapped_column(Float, nullable=False)
    created_by: Mapped[str | None] = mapped_column(String(120))
    created_at: Mapped[created_at_col]

    camera: Mapped[Camera] = relationship(back_populates="registrations", foreign_keys=[camera_id])


__all__ = ["CAMERA_MODES", "Camera", "Keypoint", "Registration"]
