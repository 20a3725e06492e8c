"""Schemas of what the operators' pages need beyond the original API (issue 15 §2): a site's
point clouds, a decimated cloud preview, a point of the fitted surface at (chainage, angle),
the job list and retry, trajectory lists and per-frame pictures."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from app.api.inspection_schemas import PointCloudOut
from app.api.localize_schemas import TrajectoryOut
from app.api.schemas import In, JobOut, Out, PageQuery

Finite = Annotated[float, Field(allow_inf_nan=False)]


class PointCloudPage(Out):
    items: list[PointCloudOut]
    next_cursor: str | None


class PreviewQuery(In):
    max_points: int = Field(20_000, ge=1, le=200_000, description="at most this many points")


class PreviewOut(Out):
    point_cloud_id: int
    n_points: int = Field(description="points in the upload")
    n_lining: int = Field(
        description="points within max_deviation_mm of the fitted surface (and at least "
        "min_confidence, when the cloud was processed with one)"
    )
    n_returned: int
    step: int = Field(description="every step-th lining point is returned")
    origin: list[float] = Field(description="WCS metres; positions are relative to it")
    positions: list[float] = Field(description="x, y, z of each point, flat, metres")
    deviation_mm: list[float] = Field(description="+ outward (spall), − inward")
    chainage_m: list[float]
    angle_deg: list[float] = Field(description="from the crown, clockwise along the axis")
    colors: list[int] | None = Field(description="r, g, b (0–255) of each point, flat")


class SurfacePointQuery(In):
    chainage_m: Finite = Field(description="metres along the fitted axis, 0..length_m")
    angle_deg: Finite = Field(description="degrees from the crown, clockwise along the axis")


class SurfacePointOut(Out):
    point_cloud_id: int
    site_id: int
    chainage_m: float
    angle_deg: float = Field(description="normalised to [0, 360)")
    segment: int
    radius: float
    world: list[float] = Field(description="WCS metres, on the fitted cylinder")
    axis_point: list[float] = Field(description="WCS metres, the axis at this chainage")
    normal: list[float] = Field(description="unit, outward from the axis")


class JobListQuery(PageQuery):
    kind: str | None = Field(None, max_length=60, pattern=r"^[a-z0-9_.]+$")
    status: Literal["queued", "running", "done", "failed"] | None = None


class JobPage(Out):
    items: list[JobOut]
    next_cursor: str | None


class TrajectoryPage(Out):
    items: list[TrajectoryOut]
    next_cursor: str | None


class FrameViewQuery(In):
    view: Literal["image", "render", "render_corrected"] = Field(
        "image",
        description="the photo, the render at the drifted pose, or the render moved to the "
        "corrected pose (its XYZ map reprojected)",
    )
