"""Schemas of the state-inference endpoints (pydantic 2)."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import Field

from app.api.schemas import Finite, In, Out


class PointIn(In):
    x: Finite
    y: Finite


class RoiIn(In):
    x: int = Field(..., ge=0)
    y: int = Field(..., ge=0)
    width: int = Field(..., gt=0)
    height: int = Field(..., gt=0)


class ThresholdsIn(In):
    closed_below_deg: Finite | None = Field(None, ge=0, le=90)
    open_above_deg: Finite | None = Field(None, ge=0, le=120)
    min_luminance: Finite | None = Field(None, ge=0, le=1)
    min_dynamic_range: Finite | None = Field(None, ge=0, le=1)
    min_thermal_range: Finite | None = Field(None, ge=0, le=1)
    min_sharpness: Finite | None = Field(None, ge=0)
    min_coverage: Finite | None = Field(None, ge=0, le=1)


class InferenceConfigIn(In):
    roi: RoiIn | None = None
    hinge: PointIn | None = None
    tip_closed: PointIn | None = None
    tip_open: PointIn | None = None
    thickness_px: Finite | None = Field(None, gt=0, le=200)
    thresholds: ThresholdsIn | None = None


class InferenceConfigOut(Out):
    camera_id: int
    registration_id: int | None
    override: dict[str, Any]
    effective: dict[str, Any] | None = Field(
        None, description="{source, roi, blades: [{name, hinge, tip_closed, tip_open, base}]}"
    )
    thresholds: dict[str, float]


class InferenceOut(Out):
    id: int
    asset_id: int
    camera_id: int
    photo_id: int
    state: str | None
    angle_deg: float | None
    confidence: float
    usable: bool
    reason: str | None
    captured_at: dt.datetime
    method: str
    details: dict[str, Any]
    created_at: dt.datetime
    photo_url: str


class AssetInferenceOut(InferenceOut):
    photo: dict[str, Any]
