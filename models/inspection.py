"""Inspection geometry (paper 000, DESIGN §9): point clouds and their cylinder fits, HDR
bracket sets and each camera's response curve, camera rigs and their captures."""

from __future__ import annotations

import datetime as dt
from typing import TYPE_CHECKING, Any

from sqlalchemy import BigInteger, Float, ForeignKey, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column, relationship

from models.base import Base, UTCDateTime, created_at_col, intpk, name_col

if TYPE_CHECKING:
    from models.site import Site

POINT_CLOUD_STATES = ("queued", "processing", "done", "failed")


class PointCloud(Base):
    """An uploaded PLY/LAS/LAZ cloud of a site; the file lives in storage under
    `pointclouds/<id>/`. Coordinates are read minus `offset_*` (float64, metres) so float32
    keeps millimetres."""

    __tablename__ = "point_clouds"

    id: Mapped[intpk]
    site_id: Mapped[int] = mapped_column(
        ForeignKey("sites.id", ondelete="CASCADE"), nullable=False, index=True
    )
    name: Mapped[str] = mapped_column(String(200), nullable=False)
    status: Mapped[str] = mapped_column(String(12), nullable=False, default="queued")
    format: Mapped[str] = mapped_column(String(4), nullable=False)
    source_key: Mapped[str] = mapped_column(String(255), nullable=False)
    bytes: Mapped[int] = mapped_column(BigInteger, nullable=False)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False)
    n_points: Mapped[int] = mapped_column(BigInteger, nullable=False)
    n_used: Mapped[int | None] = mapped_column(BigInteger)
    has_color: Mapped[bool] = mapped_column(nullable=False, default=False)
    has_confidence: Mapped[bool] = mapped_column(nullable=False, default=False)
    offset_x: Mapped[float | None] = mapped_column(Float)
    offset_y: Mapped[float | None] = mapped_column(Float)
    offset_z: Mapped[float | None] = mapped_column(Float)
    params: Mapped[dict[str, Any]]
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    error: Mapped[str | None] = mapped_column(Text)
    defects: Mapped[list[Any] | None]
    unrolled: Mapped[dict[str, Any] | None]  # grid meta and the PNG keys per layer
    export_key: Mapped[str | None] = mapped_column(String(255))
    timings: Mapped[dict[str, Any] | None]
    # Streamed clouds (issue 17): the E57 scans (name, pose, scanner origin), the grid plan
    # and tile jobs, and how many of the chainage tiles are done (one atomic UPDATE each).
    scans: Mapped[list[Any] | None]
    tiling: Mapped[dict[str, Any] | None]
    tiles_total: Mapped[int | None] = mapped_column(Integer)
    tiles_done: Mapped[int] = mapped_column(Integer, nullable=False, default=0, server_default="0")
    # ... and of the point ranges (the per-point work: deviation, export part, tile records),
    # which come before the tiles
    ranges_total: Mapped[int | None] = mapped_column(Integer)
    ranges_done: Mapped[int] = mapped_column(Integer, nullable=False, default=0, server_default="0")
    created_by: Mapped[str | None] = mapped_column(String(120))
    created_at: Mapped[created_at_col]
    processed_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)

    site: Mapped[Site] = relationship()
    fits: Mapped[list[CylinderFit]] = relationship(
        back_populates="point_cloud",
        cascade="all, delete-orphan",
        passive_deletes=True,
        order_by="CylinderFit.id",
    )


class CylinderFit(Base):
    """One fit of a point cloud (WCS): the axis at chainage 0, its direction, the radius, and
    per segment the same (chained segments for curved tunnels)."""

    __tablename__ = "cylinder_fits"

    id: Mapped[intpk]
    point_cloud_id: Mapped[int] = mapped_column(
        ForeignKey("point_clouds.id", ondelete="CASCADE"), nullable=False, index=True
    )
    mode: Mapped[str] = mapped_column(String(12), nullable=False)  # straight | piecewise
    axis_point: Mapped[list[Any]]
    axis_direction: Mapped[list[Any]]
    radius: Mapped[float] = mapped_column(Float, nullable=False)
    rms_mm: Mapped[float | None] = mapped_column(Float)
    inlier_ratio: Mapped[float] = mapped_column(Float, nullable=False)
    summary: Mapped[dict[str, Any]]  # the whole `fit` answer, segments included
    elapsed_ms: Mapped[float] = mapped_column(Float, nullable=False)
    created_at: Mapped[created_at_col]

    point_cloud: Mapped[PointCloud] = relationship(back_populates="fits")


class CameraResponse(Base):
    """A camera's inverse response curve (Debevec & Malik), calibrated once from a bracket set
    and kept for its later merges: `curve` is 256 × channels log-free radiance factors."""

    __tablename__ = "camera_responses"

    id: Mapped[intpk]
    camera_id: Mapped[int] = mapped_column(
        ForeignKey("cameras.id", ondelete="CASCADE"), nullable=False, unique=True
    )
    curve: Mapped[list[Any]]
    hdr_set_id: Mapped[int | None] = mapped_column(
        ForeignKey("hdr_sets.id", ondelete="SET NULL", use_alter=True)
    )
    created_at: Mapped[created_at_col]


class HdrSet(Base):
    """A bracket set merged into one photo; the brackets are kept as photos with their
    exposure times, the merge as a 16-bit and an 8-bit photo of the same camera."""

    __tablename__ = "hdr_sets"

    id: Mapped[intpk]
    camera_id: Mapped[int] = mapped_column(
        ForeignKey("cameras.id", ondelete="CASCADE"), nullable=False, index=True
    )
    method: Mapped[str] = mapped_column(String(12), nullable=False)  # debevec | mertens
    exposures_s: Mapped[list[Any]]
    bracket_photo_ids: Mapped[list[Any]]
    shifts_px: Mapped[list[Any]]  # MTB alignment shift of each bracket, [dx, dy]
    photo_id: Mapped[int | None] = mapped_column(ForeignKey("photos.id", ondelete="SET NULL"))
    photo16_id: Mapped[int | None] = mapped_column(ForeignKey("photos.id", ondelete="SET NULL"))
    response_calibrated: Mapped[bool] = mapped_column(nullable=False, default=False)
    stats: Mapped[dict[str, Any]]
    created_by: Mapped[str | None] = mapped_column(String(120))
    created_at: Mapped[created_at_col]


class Rig(Base):
    """Cameras with constant relative poses (paper 000 assumption 3), e.g. TunnelCAM's 7."""

    __tablename__ = "rigs"
    __table_args__ = (UniqueConstraint("site_id", "name"),)

    id: Mapped[intpk]
    site_id: Mapped[int] = mapped_column(
        ForeignKey("sites.id", ondelete="CASCADE"), nullable=False, index=True
    )
    name: Mapped[name_col]
    created_at: Mapped[created_at_col]

    cameras: Mapped[list[RigCamera]] = relationship(
        back_populates="rig",
        cascade="all, delete-orphan",
        passive_deletes=True,
        order_by="RigCamera.index",
    )


class RigCamera(Base):
    """One camera of a rig: pinhole intrinsics (px) and `cam_from_rig` (x_cam = R·x_rig + t)."""

    __tablename__ = "rig_cameras"
    __table_args__ = (UniqueConstraint("rig_id", "name"), UniqueConstraint("rig_id", "index"))

    id: Mapped[intpk]
    rig_id: Mapped[int] = mapped_column(
        ForeignKey("rigs.id", ondelete="CASCADE"), nullable=False, index=True
    )
    index: Mapped[int] = mapped_column(Integer, nullable=False)
    name: Mapped[str] = mapped_column(String(64), nullable=False)
    camera_id: Mapped[int | None] = mapped_column(ForeignKey("cameras.id", ondelete="SET NULL"))
    width: Mapped[int] = mapped_column(Integer, nullable=False)
    height: Mapped[int] = mapped_column(Integer, nullable=False)
    fx: Mapped[float] = mapped_column(Float, nullable=False)
    fy: Mapped[float] = mapped_column(Float, nullable=False)
    cx: Mapped[float] = mapped_column(Float, nullable=False)
    cy: Mapped[float] = mapped_column(Float, nullable=False)
    R_cam_from_rig: Mapped[list[Any]]
    t_cam_from_rig: Mapped[list[Any]]

    rig: Mapped[Rig] = relationship(back_populates="cameras")


class RigCapture(Base):
    """One synchronised capture of a rig registered jointly (generalized absolute pose)."""

    __tablename__ = "rig_captures"

    id: Mapped[intpk]
    rig_id: Mapped[int] = mapped_column(
        ForeignKey("rigs.id", ondelete="CASCADE"), nullable=False, index=True
    )
    captured_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    R_rig_from_world: Mapped[list[Any]]
    t_rig_from_world: Mapped[list[Any]]
    result: Mapped[dict[str, Any]]
    created_by: Mapped[str | None] = mapped_column(String(120))
    created_at: Mapped[created_at_col]

    rig: Mapped[Rig] = relationship()
    photos: Mapped[list[RigCapturePhoto]] = relationship(
        back_populates="capture",
        cascade="all, delete-orphan",
        passive_deletes=True,
        order_by="RigCapturePhoto.camera_index",
    )


class RigCapturePhoto(Base):
    """The photo one rig camera took in a capture (issue 16): the bytes in storage under
    `rig-captures/<capture id>/`, one per camera index (a new upload replaces it)."""

    __tablename__ = "rig_capture_photos"
    __table_args__ = (UniqueConstraint("rig_capture_id", "camera_index"),)

    id: Mapped[intpk]
    rig_capture_id: Mapped[int] = mapped_column(
        ForeignKey("rig_captures.id", ondelete="CASCADE"), nullable=False, index=True
    )
    camera_index: Mapped[int] = mapped_column(Integer, nullable=False)
    storage_key: Mapped[str] = mapped_column(String(255), nullable=False)
    content_type: Mapped[str] = mapped_column(String(40), nullable=False)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False)
    width: Mapped[int] = mapped_column(Integer, nullable=False)
    height: Mapped[int] = mapped_column(Integer, nullable=False)
    bytes: Mapped[int] = mapped_column(BigInteger, nullable=False)
    exposure: Mapped[float | None] = mapped_column(Float)  # relative or seconds, as uploaded
    hdr_set_id: Mapped[int | None] = mapped_column(ForeignKey("hdr_sets.id", ondelete="SET NULL"))
    uploaded_by: Mapped[str | None] = mapped_column(String(120))
    created_at: Mapped[created_at_col]

    capture: Mapped[RigCapture] = relationship(back_populates="photos")


DENSE_STATES = ("queued", "processing", "done", "failed")


class DenseReconstruction(Base):
    """A dense reconstruction of rig captures (issue 16 §1): stereo pairs rectified from the
    rig's calibration, SGBM, filtered and fused into one site cloud (`point_cloud_id`) that
    the ordinary fit/deviation job processes. `pairs` lists every pair with its counts and
    the storage keys of its depth and confidence PNGs."""

    __tablename__ = "dense_reconstructions"

    id: Mapped[intpk]
    rig_id: Mapped[int] = mapped_column(
        ForeignKey("rigs.id", ondelete="CASCADE"), nullable=False, index=True
    )
    capture_ids: Mapped[list[Any]]
    params: Mapped[dict[str, Any]]
    status: Mapped[str] = mapped_column(String(12), nullable=False, default="queued")
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    point_cloud_id: Mapped[int | None] = mapped_column(
        ForeignKey("point_clouds.id", ondelete="SET NULL")
    )
    pairs: Mapped[list[Any] | None]
    counts: Mapped[dict[str, Any] | None]
    error: Mapped[str | None] = mapped_column(Text)
    created_by: Mapped[str | None] = mapped_column(String(120))
    created_at: Mapped[created_at_col]
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
