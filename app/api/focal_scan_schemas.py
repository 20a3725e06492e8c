"""Schemas of the focal-scan endpoint: d_pnp against the focal length scale (paper 001 Fig. 14)."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from app.api.schemas import In, Out

FocalScale = Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)]


class FocalScanQuery(In):
    f_min: FocalScale = Field(0.4, description="lowest focal length scale f = fx / height")
    f_max: FocalScale = Field(4.0, description="highest focal length scale; above f_min")
    n: int = Field(60, ge=2, le=400, description="grid points, evenly spaced, both ends included")
    registration_id: int | None = Field(
        None,
        ge=1,
        le=2**31 - 1,
        description="scan over the keypoints this registration of the camera kept (its "
        "rejected outliers left out); all saved keypoints when absent",
    )


class FocalScanPoint(Out):
    focal_length_scale: float
    d_pnp: float | None = Field(description="eq. 15, px; null where PnP found no pose")


class FocalScanOut(Out):
    camera_id: int
    f_min: float
    f_max: float
    n: int
    n_keypoints: int = Field(description="keypoints matched to model keypoints by name")
    registration_id: int | None = Field(
        description="the registration whose kept keypoints were used"
    )
    excluded_keypoints: list[str] = Field(
        description="keypoints left out: that registration's outliers"
    )
    height: int = Field(description="image height, px: fx = focal_length_scale · height")
    points: list[FocalScanPoint]
    best: FocalScanPoint = Field(description="the grid point with the lowest d_pnp")
