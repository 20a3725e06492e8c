"""Anomalies marked in 3D (paper 000, DESIGN §10): the pin in WCS, the surface it was found
on, the viewpoint it was marked from, its life cycle, comments, photos and history; and the
site's model mesh (glTF/GLB) the pins are cast onto."""

from __future__ import annotations

import datetime as dt
from typing import TYPE_CHECKING, Any

from sqlalchemy import (
    BigInteger,
    CheckConstraint,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import Mapped, mapped_column, relationship

from models.base import Base, UTCDateTime, created_at_col, intpk, utcnow

if TYPE_CHECKING:
    from models.photo import Photo
    from models.site import Site

ANNOTATION_STATUSES = ("open", "in_progress", "resolved", "verified")
ANNOTATION_SEVERITIES = ("low", "medium", "high", "critical")
ANNOTATION_SURFACES = ("mesh", "cylinder", "overlay", "manual")


class SiteModel(Base):
    """A site's 3D model as uploaded (GLB, or glTF with embedded buffers), bytes in storage
    under `models/<sha256>.<ext>`. Its coordinates are glTF's (y up): WCS = Gᵀ·g (DESIGN §4)."""

    __tablename__ = "site_models"

    id: Mapped[intpk]
    site_id: Mapped[int] = mapped_column(
        ForeignKey("sites.id", ondelete="CASCADE"), nullable=False, unique=True
    )
    storage_key: Mapped[str] = mapped_column(String(255), nullable=False)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False)
    format: Mapped[str] = mapped_column(String(4), nullable=False)  # glb | gltf
    content_type: Mapped[str] = mapped_column(String(40), nullable=False)
    filename: Mapped[str | None] = mapped_column(String(255))
    bytes: Mapped[int] = mapped_column(BigInteger, nullable=False)
    n_vertices: Mapped[int] = mapped_column(Integer, nullable=False)
    n_faces: Mapped[int] = mapped_column(Integer, nullable=False)
    bounds_wcs: Mapped[list[Any]]  # [[xmin, ymin, zmin], [xmax, ymax, zmax]]
    uploaded_by: Mapped[str | None] = mapped_column(String(120))
    uploaded_at: Mapped[created_at_col]


class Annotation(Base):
    """One anomaly, a BCF topic (`guid`). `x, y, z` is the pin in WCS metres; `viewpoint` the
    camera it was marked from in WCS: {position, direction, up, vertical_fov_deg,
    aspect_ratio} (BCF's PerspectiveCamera)."""

    __tablename__ = "annotations"
    __table_args__ = (
        UniqueConstraint("site_id", "guid"),
        CheckConstraint("status IN ('open', 'in_progress', 'resolved', 'verified')", name="status"),
        CheckConstraint("severity IN ('low', 'medium', 'high', 'critical')", name="severity"),
        CheckConstraint("surface IN ('mesh', 'cylinder', 'overlay', 'manual')", name="surface"),
        Index("ix_annotations_site_id_id", "site_id", "id"),
    )

    id: Mapped[intpk]
    guid: Mapped[str] = mapped_column(String(36), nullable=False)
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"), nullable=False)
    camera_id: Mapped[int | None] = mapped_column(
        ForeignKey("cameras.id", ondelete="SET NULL"), index=True
    )
    photo_id: Mapped[int | None] = mapped_column(ForeignKey("photos.id", ondelete="SET NULL"))
    # a tour pin's capture photo (issue 16 §2): a rig camera's photo is no `photos` row
    rig_photo_id: Mapped[int | None] = mapped_column(
        ForeignKey("rig_capture_photos.id", ondelete="SET NULL")
    )
    registration_id: Mapped[int | None] = mapped_column(
        ForeignKey("registrations.id", ondelete="SET NULL")
    )
    label: Mapped[str] = mapped_column(String(200), nullable=False)
    severity: Mapped[str] = mapped_column(String(10), nullable=False, default="medium")
    status: Mapped[str] = mapped_column(String(12), nullable=False, default="open")
    assignee: Mapped[str | None] = mapped_column(String(120))
    note: Mapped[str | None] = mapped_column(Text)
    x: Mapped[float] = mapped_column(Float, nullable=False)
    y: Mapped[float] = mapped_column(Float, nullable=False)
    z: Mapped[float] = mapped_column(Float, nullable=False)
    pixel_x: Mapped[float | None] = mapped_column(Float)
    pixel_y: Mapped[float | None] = mapped_column(Float)
    surface: Mapped[str] = mapped_column(String(10), nullable=False)
    # What was hit: {triangle, model_sha256} | {cylinder_fit_id, segment, chainage} | {u, v}
    surface_detail: Mapped[dict[str, Any]]
    normal: Mapped[list[Any] | None]  # unit (3,), WCS, facing the viewpoint
    distance: Mapped[float | None] = mapped_column(Float)  # metres along the pixel ray
    viewpoint: Mapped[dict[str, Any] | None]
    viewpoint_guid: Mapped[str | None] = mapped_column(String(36))
    created_by: Mapped[str | None] = mapped_column(String(120))
    created_at: Mapped[created_at_col]
    updated_by: Mapped[str | None] = mapped_column(String(120))
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, nullable=False, default=utcnow)

    site: Mapped[Site] = relationship()
    comments: Mapped[list[AnnotationComment]] = relationship(
        back_populates="annotation",
        cascade="all, delete-orphan",
        passive_deletes=True,
        order_by="AnnotationComment.id",
    )
    photos: Mapped[list[AnnotationPhoto]] = relationship(
        back_populates="annotation",
        cascade="all, delete-orphan",
        passive_deletes=True,
        order_by="AnnotationPhoto.id",
    )
    changes: Mapped[list[AnnotationChange]] = relationship(
        back_populates="annotation",
        cascade="all, delete-orphan",
        passive_deletes=True,
        order_by="AnnotationChange.id",
    )


class AnnotationComment(Base):
    """A BCF comment (`guid`) on an annotation."""

    __tablename__ = "annotation_comments"
    __table_args__ = (UniqueConstraint("annotation_id", "guid"),)

    id: Mapped[intpk]
    annotation_id: Mapped[int] = mapped_column(
        ForeignKey("annotations.id", ondelete="CASCADE"), nullable=False, index=True
    )
    guid: Mapped[str] = mapped_column(String(36), nullable=False)
    author: Mapped[str | None] = mapped_column(String(120))
    text: Mapped[str] = mapped_column(Text, nullable=False)
    created_at: Mapped[created_at_col]
    modified_by: Mapped[str | None] = mapped_column(String(120))
    modified_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)

    annotation: Mapped[Annotation] = relationship(back_populates="comments")


class AnnotationPhoto(Base):
    """A photo attached to an annotation (the one it was marked on, or later ones)."""

    __tablename__ = "annotation_photos"
    __table_args__ = (UniqueConstraint("annotation_id", "photo_id"),)

    id: Mapped[intpk]
    annotation_id: Mapped[int] = mapped_column(
        ForeignKey("annotations.id", ondelete="CASCADE"), nullable=False, index=True
    )
    photo_id: Mapped[int] = mapped_column(
        ForeignKey("photos.id", ondelete="CASCADE"), nullable=False, index=True
    )
    attached_by: Mapped[str | None] = mapped_column(String(120))
    attached_at: Mapped[created_at_col]

    annotation: Mapped[Annotation] = relationship(back_populates="photos")
    photo: Mapped[Photo] = relationship()


class AnnotationChange(Base):
    """The history: one row per action, `changes` = {field: [old, new]}."""

    __tablename__ = "annotation_changes"

    id: Mapped[intpk]
    annotation_id: Mapped[int] = mapped_column(
        ForeignKey("annotations.id", ondelete="CASCADE"), nullable=False, index=True
    )
    action: Mapped[str] = mapped_column(String(20), nullable=False)
    changes: Mapped[dict[str, Any]]
    by: Mapped[str | None] = mapped_column(String(120))
    at: Mapped[created_at_col]

    annotation: Mapped[Annotation] = relationship(back_populates="changes")


__all__ = [
    "ANNOTATION_SEVERITIES",
    "ANNOTATION_STATUSES",
    "ANNOTATION_SURFACES",
    "Annotation",
    "AnnotationChange",
    "AnnotationComment",
    "AnnotationPhoto",
    "SiteModel",
]
