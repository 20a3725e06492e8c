"""Schemas of drift correction (paper 002; DESIGN §8): /localize, trajectories, device
alignments. Multipart parts carry JSON in `params` / `pairs` text fields."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from apiflask.fields import UploadFile
from pydantic import Field, Json, ValidationError

from app.api.schemas import Finite, In, JobOut, Out
from services.errors import InvalidInput
from services.localization.adapters import ADAPTERS
from services.localization.matching import DETECTORS
from services.localization.pose import ESTIMATORS

Detector = Literal[DETECTORS]  # type: ignore[valid-type]
AdapterName = Literal[ADAPTERS]  # type: ignore[valid-type]
Estimator = Literal[ESTIMATORS]  # type: ignore[valid-type]
Row3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Matrix3 = Annotated[list[Row3], Field(min_length=3, max_length=3)]
Vector3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]


class PoseIn(In):
    R: Matrix3 = Field(description="rotation, 3×3 rows (OpenCV: x_cam = R·X + t)")
    t: Vector3 = Field(description="translation, metres")


class MatchingOptions(In):
    detector: Detector | None = Field(
        None,
        description="auto (default: template, then edges when template refuses a frame it "
        "could not match for the appearance gap), edges (model silhouette and crease edges "
        "aligned with the photo's), template (render edges found in the photo by NCC in "
        "windows around their predicted places, weighted robust pose fit), or descriptors: "
        "kaze (paper 002), sift, orb, akaze",
    )
    adapter: AdapterName | None = Field(
        None,
        description="none, grey, clahe, flatten, gradient, edges, onnx (LOCALIZE_ONNX_MODEL); "
        "default none for edges and template, gradient for the descriptor detectors",
    )
    estimator: Estimator | None = Field(
        None,
        description="p3p (RANSAC), usac, magsac, pycolmap; descriptor detectors only (template "
        "fits its own weighted pose)",
    )
    ransac_threshold_px: Annotated[float, Field(gt=0, le=50, allow_inf_nan=False)] = 2.0
    max_iterations: int = Field(2000, ge=1, le=100_000)
    confidence: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] = 0.99
    min_inliers: int = Field(10, ge=4, le=100_000)
    search_radius_px: Annotated[float, Field(gt=0, le=10_000, allow_inf_nan=False)] | None = Field(
        None, description="how far (px) a match may move: the drift's bound (default 200)"
    )
    max_rotation_std_deg: Annotated[float, Field(gt=0, le=180, allow_inf_nan=False)] | None = Field(
        None,
        description="edges and template: refuse a fit whose rotation uncertainty for 1 px of "
        "matching noise exceeds this (default 0.25°): the visible edges do not fix the pose",
    )
    min_edge_share: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] | None = Field(
        None,
        description="edges: refuse when fewer than this share of the model edge points in view "
        "have a photo edge of their orientation within 1 px along their normal at the answer "
        "(default 0.225)",
    )
    min_share_margin: Annotated[float, Field(ge=-1, le=1, allow_inf_nan=False)] | None = Field(
        None,
        description="edges: refuse when a hypothesis ending more than 6 px away scores within "
        "this share of the best (default 0.01): the scene does not tell the poses apart",
    )
    debug_edges: bool | None = Field(
        None,
        description="edges: add `edges` to the answer, the edge overlay before and after "
        "correction (default false)",
    )
    min_inlier_share: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] | None = Field(
        None,
        description="template: refuse a fit with which fewer than this share of the fine "
        "matches agree (default 0.75)",
    )


def matching_options(spec: Any, field: str) -> dict[str, Any]:
    """`spec` (a trajectory manifest's `params`) validated as POST /localize's options:
    the options it sets, or InvalidInput naming the first bad one (`manifest.params.x`)."""
    try:
        options = MatchingOptions.model_validate(spec)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(part) for part in first["loc"])
        raise InvalidInput(
            f"{loc or 'params'}: {first['msg']}", field=f"{field}.{loc}" if loc else field
        ) from exc
    return options.model_dump(exclude_unset=True, exclude_none=True)


class LocalizeParams(MatchingOptions):
    K: Matrix3 = Field(description="intrinsics, 3×3 rows, pixels (origin: top-left corner)")
    cam_from_world: PoseIn = Field(description="the drifted (tracked) pose")


class LocalizeIn(In):
    image: UploadFile = Field(description="the real photo, PNG or JPEG")
    render: UploadFile = Field(description="the model rendered at the drifted pose, same size")
    xyz: UploadFile = Field(description=".npy float32 H×W×3 world metres, NaN where empty")
    params: Json[LocalizeParams] = Field(description="JSON: K, cam_from_world and options")


class PoseOut(Out):
    R: list[list[float]]
    t: list[float]


class UnityPoseOut(Out):
    position: dict[str, float]
    rotation: dict[str, float]
    vertical_fov_deg: float
    axis_mapping: str


class EdgeOverlayOut(Out):
    """The model edge points (px, origin at the top-left corner) drawn over the photo: where
    the drifted pose puts each, where the answer puts it, the photo edge point it is matched
    with at the answer (null: none within 2 px) and whether it is a silhouette (else a
    crease). The same index across the four lists is the same point; null where a point
    leaves the image plane."""

    model_before: list[list[float] | None]
    model_after: list[list[float] | None]
    photo_match: list[list[float] | None]
    silhouette: list[bool]


class LocalizeOut(Out):
    status: Literal["ok", "insufficient_matches"]
    method: str | None = Field(
        None, description="the matcher that answered (auto: template or edges)"
    )
    cam_from_world: PoseOut
    unity: UnityPoseOut
    rmse_before_px: float | None
    rmse_after_px: float | None
    inliers: int
    matches: int
    keypoints_photo: int
    keypoints_render: int
    lifted: int
    elapsed_ms: float
    timings_ms: dict[str, float]
    rotation_std_deg: float | None = Field(
        None, description="template: the fit's rotation uncertainty (°) for 1 px of noise"
    )
    alignment_score: float | None = Field(
        None,
        description="template: mean NCC (0–1) of the render's edge patches with the photo's "
        "where the answered pose puts them",
    )
    edge_share: float | None = Field(
        None,
        description="edges: share (0–1) of the model edge points in view within 2 px of a "
        "photo edge of their orientation at the best pose found",
    )
    edge_margin: float | None = Field(
        None, description="edges: that share minus the best hypothesis ending elsewhere's"
    )
    edges: EdgeOverlayOut | None = Field(
        None, description="edges with debug_edges: the edge overlay before and after correction"
    )


class TrajectoryIn(In):
    file: UploadFile = Field(description="zip: manifest.json + images, renders, .npy maps")
    name: str | None = Field(None, max_length=120)
    alignment_id: int | None = Field(None, ge=1, le=2**31 - 1)
    params: Json[MatchingOptions] | None = Field(None, description="JSON options for all frames")


class TrajectoryOut(Out):
    id: int
    name: str | None
    status: Literal["queued", "running", "done", "failed"]
    n_frames: int
    alignment_id: int | None
    params: dict[str, Any]
    summary: dict[str, Any] | None
    job: JobOut | None
    created_at: dt.datetime
    created_by: str | None
    links: dict[str, str]


class TrajectoryFramesOut(Out):
    items: list[dict[str, Any]]


class PointPair(In):
    device: Vector3
    model: Vector3


class AlignmentIn(In):
    pairs: Json[Annotated[list[PointPair], Field(min_length=3, max_length=10_000)]] = Field(
        description='JSON: [{"device": [x, y, z], "model": [x, y, z]}, …], ≥ 3 picked pairs'
    )
    device_cloud: UploadFile | None = Field(None, description=".npy (n, 3) or PLY, device frame")
    model_cloud: UploadFile | None = Field(None, description=".npy (n, 3) or PLY, model frame")
    with_scale: bool = Field(True, description="similarity (true) or rigid (false) fit")
    name: str | None = Field(None, max_length=120)


class AlignmentOut(Out):
    id: int
    site_id: int
    name: str | None
    model_from_device: list[list[float]]
    scale: float
    coarse_rmse_m: float
    rmse_m: float
    n_pairs: int
    n_cloud_points: int
    icp_iterations: int
    details: dict[str, Any]
    created_at: dt.datetime
