"""Request and response schemas of inspection geometry (issue 7, DESIGN §9). Names binding:
`fit` {axis_point, axis_direction, radius, rms_mm, inlier_ratio, segments}, defects
{chainage_m, angle_deg, length_m, width_deg, area_m2, peak_mm}."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from apiflask.fields import UploadFile
from pydantic import Field, field_validator, model_validator

from app.api.schemas import Finite, In, JobOut, KeypointName, Name, Out, PhotoOut, QuatIn

Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]

# ---- point clouds ------------------------------------------------------------------------


class PointCloudUploadIn(In):
    file: UploadFile = Field(description="PLY (binary or ASCII), LAS, LAZ or E57")
    name: str | None = Field(None, max_length=200)
    tolerance_mm: Annotated[float, Field(gt=0, le=1000, allow_inf_nan=False)] = Field(
        15.0, description="defects are regions deviating more than this, mm"
    )
    min_confidence: Finite | None = Field(
        None, description="points with a lower confidence are left out (paper 000)"
    )
    axis: Literal["auto", "straight", "piecewise"] = Field(
        "auto", description="straight cylinder, chained segments (curved tunnels), or auto"
    )
    segment_length_m: Annotated[float, Field(gt=0, le=10000, allow_inf_nan=False)] = 10.0
    cell_m: Annotated[float, Field(ge=0.001, le=10, allow_inf_nan=False)] | None = Field(
        None, description="unrolled image cell along the axis, m (default: ~6 points a cell)"
    )
    max_deviation_mm: Annotated[float, Field(gt=0, le=10000, allow_inf_nan=False)] = Field(
        150.0, description="points further from the lining are not lining (outliers)"
    )
    pipeline: Literal["auto", "memory", "tiles"] = Field(
        "auto",
        description="memory: the whole cloud at once; tiles: streamed in chunks, the unrolled "
        "grid in chainage tiles that any worker takes; auto: tiles above 5 M points",
    )
    tile_length_m: Annotated[float, Field(gt=0, le=10000, allow_inf_nan=False)] | None = Field(
        None, description="chainage tile length (pipeline=tiles), m (default 25)"
    )
    range_points: Annotated[int, Field(ge=50_000, le=10**9)] | None = Field(
        None,
        description="pipeline=tiles: points per range job (the per-point work; rounded up to "
        "whole 50,000-point LAZ chunks; default 8,000,000)",
    )
    export_format: Literal["las", "laz"] = Field(
        "las",
        description="the export with deviation_mm, chainage_m and angle_deg: LAS 1.4 "
        "(…/export.las) or LAZ (…/export.laz)",
    )


class ScanOut(Out):
    index: int
    name: str
    n_points: int
    coordinates: Literal["cartesian", "spherical"]
    structured: bool
    has_color: bool
    has_intensity: bool
    rotation_wxyz: list[float] = Field(description="the scan's pose: its frame to the file's")
    origin: list[float] = Field(description="the scanner's position, file frame, metres")


class TilesOut(Out):
    total: int
    done: int


class SegmentOut(Out):
    index: int
    chainage_start_m: float
    chainage_end_m: float
    axis_point: list[float] = Field(description="WCS, the segment's axis at its start")
    axis_direction: list[float]
    radius: float
    rms_mm: float | None
    inlier_ratio: float
    noise_mm: float
    n_points: int
    n_inliers: int
    gap_mm: float = Field(description="distance to the previous segment's axis end")


class FitOut(Out):
    mode: Literal["straight", "piecewise"]
    axis_point: list[float] = Field(description="WCS, the axis point at chainage 0")
    axis_direction: list[float] = Field(description="unit, from chainage 0 to the other end")
    radius: float = Field(description="metres")
    rms_mm: float | None = Field(description="rms distance of the inliers to the cylinder")
    inlier_ratio: float
    noise_mm: float
    length_m: float
    n_points: int
    n_inliers: int
    segment_length_m: float | None
    straightness_mm: float
    elapsed_ms: float
    segments: list[SegmentOut]


class DefectOut(Out):
    chainage_m: float
    angle_deg: float = Field(description="from the crown, clockwise looking along the axis")
    length_m: float
    width_deg: float
    area_m2: float
    peak_mm: float = Field(description="signed: + outward (spall), − inward (bulge, deposit)")
    kind: Literal["spall", "bulge"]
    n_points: int


class UnrolledOut(Out):
    cell_m: float
    cell_deg: float
    width_px: int
    height_px: int
    length_m: float
    tolerance_mm: float
    urls: dict[str, str]


class PointCloudOut(Out):
    id: int
    site_id: int
    name: str
    status: Literal["queued", "processing", "done", "failed"]
    error: str | None
    format: Literal["ply", "las", "laz", "e57"]
    bytes: int
    sha256: str
    n_points: int
    n_used: int | None
    has_color: bool
    has_confidence: bool
    offset: list[float] | None = Field(description="subtracted before float32, metres")
    params: dict[str, Any]
    job_id: int | None
    fit: FitOut | None
    defects: list[DefectOut] | None
    unrolled: UnrolledOut | None
    export_url: str | None
    timings: dict[str, float] | None
    scans: list[ScanOut] | None = Field(description="E57: the file's scans")
    tiles: TilesOut | None = Field(description="pipeline=tiles: chainage tiles done")
    ranges: TilesOut | None = Field(
        description="pipeline=tiles: point ranges done (the per-point work, before the tiles)"
    )
    created_by: str | None
    created_at: dt.datetime
    processed_at: dt.datetime | None
    url: str


class PointCloudAccepted(Out):
    point_cloud: PointCloudOut
    job: JobOut


class UnrolledQuery(In):
    layer: Literal["deviation", "rgb"] = "deviation"


# ---- control points ------------------------------------------------------------------------


class XYZIn(In):
    x: Finite
    y: Finite
    z: Finite


class ControlPointIn(In):
    label: KeypointName
    model: XYZIn = Field(description="the point in the reconstruction, metres")
    reference: XYZIn = Field(description="the surveyed point (e.g. LiDAR/GNSS), metres")
    image_error_px: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = Field(
        None, description="mean reprojection error in the images that saw it"
    )
    n_images: int | None = Field(None, ge=0, le=10**7)


class ControlPointReportIn(In):
    points: list[ControlPointIn] = Field(min_length=1, max_length=10000)

    @field_validator("points")
    @classmethod
    def _unique(cls, v: list[ControlPointIn]) -> list[ControlPointIn]:
        seen: set[str] = set()
        for p in v:
            if p.label in seen:
                raise ValueError(f"label {p.label!r} appears twice")
            seen.add(p.label)
        return v


class ReportQuery(In):
    format: Literal["json", "csv"] | None = None


class ControlPointRowOut(Out):
    label: str
    x_error_m: float
    y_error_m: float
    z_error_m: float
    total_m: float
    image_error_px: float | None
    n_images: int | None


class ControlPointTotalOut(Out):
    x_error_m: float
    y_error_m: float
    z_error_m: float
    total_m: float
    image_error_px: float | None
    n_images: int | None


class ControlPointReportOut(Out):
    site_id: int
    convention: str
    points: list[ControlPointRowOut]
    rms: ControlPointTotalOut
    mean: dict[str, float]
    max_total_m: float


# ---- HDR ----------------------------------------------------------------------------------


class HdrUploadIn(In):
    file: list[UploadFile] = Field(description="the brackets, one `file` part each (≥ 2)")
    exposure_s: str = Field(
        description="exposure times in seconds, one per file, in file order: comma-separated "
        "or repeated fields"
    )
    method: Literal["debevec", "mertens"] = Field(
        "debevec", description="Debevec radiance + bilateral tone mapping, or Mertens fusion"
    )
    align: bool = Field(True, description="align the brackets (median threshold bitmaps)")
    recalibrate: bool = Field(False, description="calibrate the camera's response again")
    captured_at: dt.datetime | None = None


class HdrBracketOut(Out):
    photo_id: int
    exposure_s: float
    shift_px: list[int]


class HdrSetOut(Out):
    id: int
    camera_id: int
    method: str
    exposures_s: list[float]
    brackets: list[HdrBracketOut]
    photo: PhotoOut = Field(description="the merged photo, 8 bits per channel")
    photo_16bit: PhotoOut
    response_calibrated: bool = Field(description="the response curve was calibrated now")
    stats: dict[str, Any]
    created_at: dt.datetime


# ---- rigs ---------------------------------------------------------------------------------


class RigPoseIn(In):
    rotation: QuatIn | None = Field(None, description="unit quaternion {x, y, z, w}")
    rotation_matrix: list[list[Finite]] | None = Field(None, description="3×3 rows")
    translation: list[Finite] = Field(description="metres, 3 numbers")

    @model_validator(mode="after")
    def _one_rotation(self) -> RigPoseIn:
        if (self.rotation is None) == (self.rotation_matrix is None):
            raise ValueError("give exactly one of rotation (quaternion) or rotation_matrix")
        if len(self.translation) != 3:
            raise ValueError("translation must have 3 numbers")
        if self.rotation_matrix is not None and (
            len(self.rotation_matrix) != 3 or any(len(r) != 3 for r in self.rotation_matrix)
        ):
            raise ValueError("rotation_matrix must be 3×3")
        return self


class RigIntrinsicsIn(In):
    fx: Positive
    fy: Positive
    cx: Finite
    cy: Finite
    width: int = Field(ge=1, le=65535)
    height: int = Field(ge=1, le=65535)


class RigCameraIn(In):
    name: KeypointName
    intrinsics: RigIntrinsicsIn
    cam_from_rig: RigPoseIn = Field(description="x_cam = R·x_rig + t (OpenCV camera axes)")
    camera_id: int | None = Field(None, ge=1, le=2**31 - 1)


class RigIn(In):
    name: Name
    cameras: list[RigCameraIn] = Field(min_length=1, max_length=64)


class RigCameraOut(Out):
    index: int
    name: str
    camera_id: int | None
    intrinsics: dict[str, float]
    cam_from_rig: dict[str, Any]


class RigOut(Out):
    id: int
    site_id: int
    name: str
    cameras: list[RigCameraOut]
    created_at: dt.datetime


class ObservationIn(In):
    camera: KeypointName = Field(description="the rig camera's name")
    x: Finite = Field(description="pixels")
    y: Finite
    X: Finite = Field(description="world metres")
    Y: Finite
    Z: Finite


class RigCaptureIn(In):
    observations: list[ObservationIn] = Field(min_length=1, max_length=100000)
    initial_world_from_rig: RigPoseIn | None = Field(
        None, description="a VIO pose to start from (paper 000: RealSense T265)"
    )
    max_error_px: Annotated[float, Field(gt=0, le=1000, allow_inf_nan=False)] = 4.0
    captured_at: dt.datetime | None = None


class RigCapturePhotoIn(In):
    file: UploadFile = Field(
        description="JPEG, PNG or TIFF of the rig camera's size (checked from the header "
        "before decoding), at most PHOTO_MAX_BYTES and PHOTO_MAX_PIXELS"
    )
    exposure: Annotated[float, Field(gt=0, le=1e6, allow_inf_nan=False)] | None = Field(
        None, description="the camera's exposure (seconds or relative), for compensation"
    )


class RigCapturePhotoOut(Out):
    id: int = Field(description="the rig photo's id (a tour pin's `rig_photo_id`)")
    camera_index: int
    url: str
    sha256: str
    content_type: str
    width: int
    height: int
    bytes: int
    exposure: float | None
    uploaded_by: str | None
    created_at: dt.datetime


class RigCaptureOut(Out):
    id: int
    rig_id: int
    photos: list[RigCapturePhotoOut] = Field(
        default_factory=list, description="the photo of each rig camera uploaded so far"
    )
    method: str
    initialised_from: str
    rig: dict[str, Any]
    cameras: list[dict[str, Any]]
    n_observations: int
    n_inliers: int
    rms_px: float
    single_camera: list[dict[str, Any]]
    frame: str
    captured_at: dt.datetime | None
    created_at: dt.datetime


# ---- dense reconstruction (issue 16) -------------------------------------------------------


class SgbmParamsIn(In):
    num_disparities: int | None = Field(
        None, ge=0, le=1024, multiple_of=16, description="0: from min_depth_m…max_depth_m"
    )
    min_depth_m: Positive | None = None
    max_depth_m: Positive | None = None
    max_disparities: int | None = Field(None, ge=16, le=1024)
    block_size: int | None = Field(None, ge=1, le=31)
    p1: int | None = Field(None, ge=0, le=100000)
    p2: int | None = Field(None, ge=1, le=100000)
    uniqueness_ratio: int | None = Field(None, ge=0, le=100, description="%; 0 = off")
    speckle_window: int | None = Field(None, ge=0, le=100000, description="px; 0 = off")
    speckle_range: int | None = Field(None, ge=1, le=64)
    pre_filter_cap: int | None = Field(None, ge=1, le=63)
    mode: Literal["sgbm", "hh", "3way"] | None = None
    lr_check: bool | None = None
    lr_max_diff_px: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] | None = None
    score_window: int | None = Field(None, ge=3, le=31)
    min_score: Annotated[float, Field(ge=-1, le=1, allow_inf_nan=False)] | None = None
    refine_iterations: int | None = Field(None, ge=0, le=10, description="0: SGBM's parabola")
    normalise_window: int | None = Field(
        None, ge=0, le=63, description="px, odd: SGBM on locally normalised images; 0 = off"
    )


class DenseParamsIn(In):
    pairs: Literal["sequential", "neighbours", "both"] | None = Field(
        None, description="sequential: each camera with the previous capture (paper 000)"
    )
    min_overlap: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] | None = None
    min_baseline_m: Positive | None = None
    max_angle_deg: Annotated[float, Field(gt=0, le=120, allow_inf_nan=False)] | None = None
    depth_guess_m: Positive | None = None
    voxel_m: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] | None = None
    min_confidence: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)] | None = None
    sequential_steps: list[Annotated[int, Field(ge=1, le=4, strict=True)]] | None = Field(
        None, min_length=1, max_length=4,
        description="captures back a sequential pair reaches: [1] the paper's, [1, 2] also "
        "the one before (twice the baseline)",
    )  # fmt: skip
    fusion: Literal["consistent", "confidence", "precision"] | None = Field(
        None,
        description="consistent (default): points other pairs' depths agree with, averaged "
        "by precision; confidence / precision: every point, a voxel keeping the best "
        "confidence (× disparity)",
    )
    consistency_tolerance: Annotated[float, Field(gt=0, le=0.5, allow_inf_nan=False)] | None = (
        Field(None, description="relative depth within which two pairs agree (0.01)")
    )
    min_consistent: int | None = Field(
        None, ge=0, le=20, description="other pairs that must agree with a point (2; 0 = off)"
    )
    consistency_captures: int | None = Field(
        None, ge=0, le=4, description="captures apart two pairs' reference views may be (2)"
    )
    disparity_sigma_px: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] | None = Field(
        None, description="the matcher's disparity error, px, for the precision (0.15)"
    )
    min_defect_area_m2: (
        Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)] | Literal["auto"] | None
    ) = Field(
        None,
        description="the cloud job's smallest defect, m² (0: every region); auto (default): "
        "4 matcher blocks at the pairs' ground sample (counts.ground_sample_mm)",
    )
    cell_m: (
        Annotated[float, Field(ge=0.005, le=1, allow_inf_nan=False)] | Literal["auto"] | None
    ) = Field(None, description="the cloud job's grid cell, m (0.05); auto: its own")
    sgbm: SgbmParamsIn | None = None


class DenseIn(In):
    capture_ids: list[Annotated[int, Field(ge=1, le=2**31 - 1)]] | None = Field(
        None, min_length=1, max_length=1000, description="default: every complete capture"
    )
    params: DenseParamsIn | None = None


class DenseOut(Out):
    id: int
    rig_id: int
    capture_ids: list[int]
    params: dict[str, Any]
    status: Literal["queued", "processing", "done", "failed"]
    error: str | None
    job: JobOut | None
    point_cloud_id: int | None
    point_cloud_url: str | None
    point_cloud_status: str | None
    pairs: list[dict[str, Any]]
    counts: dict[str, Any] | None
    depth_png_unit_mm: float
    confidence_png_scale: float
    created_by: str | None
    created_at: dt.datetime
    finished_at: dt.datetime | None
