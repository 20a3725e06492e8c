"""Drift correction (paper 002): trajectory uploads with their per-frame results, and the
device-to-model transforms that turn a headset's tracked poses into initial poses."""

from __future__ import annotations

from typing import Any

from sqlalchemy import Float, ForeignKey, Integer, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column, relationship

from models.base import Base, created_at_col, intpk


class DeviceAlignment(Base):
    """`model_from_device` (4×4, similarity: s·R, t) found from picked point pairs + ICP
    (paper 002 §4.2 did it by hand in CloudCompare, RMSE 0.024 m)."""

    __tablename__ = "device_alignments"

    id: Mapped[intpk]
    site_id: Mapped[int] = mapped_column(ForeignKey("sites.id", ondelete="CASCADE"), index=True)
    name: Mapped[str | None] = mapped_column(String(120))
    model_from_device: Mapped[list[Any]]  # 4×4 rows
    scale: Mapped[float] = mapped_column(Float, nullable=False)
    coarse_rmse_m: Mapped[float] = mapped_column(Float, nullable=False)
    rmse_m: Mapped[float] = mapped_column(Float, nullable=False)
    n_pairs: Mapped[int] = mapped_column(Integer, nullable=False)
    n_cloud_points: Mapped[int] = mapped_column(Integer, nullable=False, default=0)
    icp_iterations: Mapped[int] = mapped_column(Integer, nullable=False, default=0)
    details: Mapped[dict[str, Any]]
    created_by: Mapped[str | None] = mapped_column(String(120))
    created_at: Mapped[created_at_col]


class Trajectory(Base):
    """An uploaded sequence (zip + manifest) localised frame by frame in a background job;
    its status is its job's."""

    __tablename__ = "trajectories"

    id: Mapped[intpk]
    name: Mapped[str | None] = mapped_column(String(120))
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    alignment_id: Mapped[int | None] = mapped_column(
        ForeignKey("device_alignments.id", ondelete="SET NULL")
    )
    storage_key: Mapped[str] = mapped_column(String(300), nullable=False)
    n_frames: Mapped[int] = mapped_column(Integer, nullable=False)
    params: Mapped[dict[str, Any]]
    summary: Mapped[dict[str, Any] | None]
    created_by: Mapped[str | None] = mapped_column(String(120))
    created_at: Mapped[created_at_col]

    frames: Mapped[list[TrajectoryFrame]] = relationship(
        back_populates="trajectory", order_by="TrajectoryFrame.index", cascade="all, delete-orphan"
    )


class TrajectoryFrame(Base):
    __tablename__ = "trajectory_frames"
    __table_args__ = (UniqueConstraint("trajectory_id", "index"),)

    id: Mapped[intpk]
    trajectory_id: Mapped[int] = mapped_column(
        ForeignKey("trajectories.id", ondelete="CASCADE"), index=True
    )
    index: Mapped[int] = mapped_column(Integer, nullable=False)
    name: Mapped[str] = mapped_column(String(200), nullable=False)
    status: Mapped[str] = mapped_column(String(30), nullable=False)
    result: Mapped[dict[str, Any]]

    trajectory: Mapped[Trajectory] = relationship(back_populates="frames")
