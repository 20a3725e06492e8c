"""Request and response schemas (pydantic 2). Names are the API contract (DESIGN §6)."""

from __future__ import annotations

import datetime as dt
import zoneinfo
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, RootModel, StringConstraints, field_validator

from services.geometry.calibrated import DISTORTION_LIMITS

# Names must hold something besides white space (they are stripped).
Name = Annotated[
    str, StringConstraints(strip_whitespace=True, min_length=1, max_length=120, pattern=r"\S")
]
KeypointName = Annotated[
    str, StringConstraints(strip_whitespace=True, min_length=1, max_length=64, pattern=r"\S")
]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Frame = Literal["unity", "gltf", "wcs"]
SiteKind = Literal["substation", "tunnel", "building", "other"]
CameraMode = Literal["color", "thermal"]
Role = Literal["viewer", "operator", "admin", "uploader", "scada"]


def _has_nul(value: Any) -> bool:
    if isinstance(value, str):
        return "\x00" in value
    if isinstance(value, (list, tuple)):
        return any(_has_nul(v) for v in value)
    if isinstance(value, dict):
        return any(_has_nul(k) or _has_nul(v) for k, v in value.items())
    return False


class In(BaseModel):
    """Every request schema: unknown fields refused, numbers finite (1e999 is `inf` after
    parsing, and a 422 naming its field here), no NUL in any text (PostgreSQL cannot store
    it, SQLite would; both backends answer the same 422)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_nul(cls, value: Any) -> Any:
        if _has_nul(value):
            raise ValueError("text must not contain NUL (\\u0000) characters")
        return value


class Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


# ---- query strings ----------------------------------------------------------------------


class PageQuery(In):
    limit: int = Field(50, ge=1, le=500, description="page size")
    cursor: str | None = Field(
        None, pattern=r"^[0-9]{1,10}$", description="next_cursor of the previous page"
    )


class CameraListQuery(PageQuery):
    asset_id: int | None = Field(None, ge=1, le=2**31 - 1)
    site_id: int | None = Field(None, ge=1, le=2**31 - 1)


class FrameQuery(In):
    frame: Frame = Field("unity", description="unity (default), gltf or wcs (DESIGN §4)")


class FramePageQuery(PageQuery):
    frame: Frame = "unity"


# ---- sites and assets --------------------------------------------------------------------


class AxisMappingIn(In):
    matrix: list[list[int]] = Field(
        ..., description="S, a signed 3×3 permutation with det(S) = −1: unity = S·w + o"
    )
    offset: list[Finite] = Field(default_factory=lambda: [0.0, 0.0, 0.0])

    @field_validator("matrix")
    @classmethod
    def _shape(cls, v: list[list[int]]) -> list[list[int]]:
        if len(v) != 3 or any(len(row) != 3 for row in v):
            raise ValueError("matrix must be 3×3")
        return v

    @field_validator("offset")
    @classmethod
    def _offset(cls, v: list[float]) -> list[float]:
        if len(v) != 3:
            raise ValueError("offset must have 3 numbers")
        return v


def _check_tz(v: str | None) -> str | None:
    if v is None:
        return v
    try:
        zoneinfo.ZoneInfo(v)
    except (zoneinfo.ZoneInfoNotFoundError, ValueError) as exc:
        raise ValueError("unknown IANA time zone") from exc
    return v


class SiteIn(In):
    name: Name
    kind: SiteKind
    description: str | None = Field(None, max_length=4000)
    timezone: str = Field("UTC", min_length=1, max_length=64)
    axis_mapping: AxisMappingIn | None = None

    _tz = field_validator("timezone")(classmethod(lambda cls, v: _check_tz(v)))


class SitePatch(In):
    name: Name | None = None
    kind: SiteKind | None = None
    description: str | None = Field(None, max_length=4000)
    timezone: str | None = Field(None, min_length=1, max_length=64)
    axis_mapping: AxisMappingIn | None = None

    _tz = field_validator("timezone")(classmethod(lambda cls, v: _check_tz(v)))


class SiteOut(Out):
    id: int
    name: str
    kind: str
    description: str | None
    timezone: str
    axis_mapping: str = Field(description="the engine mapping in words, e.g. unity = (x, z, y)")
    axis_mapping_matrix: dict[str, Any]
    created_at: dt.datetime


class SitePage(Out):
    items: list[SiteOut]
    next_cursor: str | None


class AssetIn(In):
    name: Name
    kind: Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=40)]
    scada_tag: (
        Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=120)]
        | None
    ) = None


class AssetOut(Out):
    id: int
    site_id: int
    name: str
    kind: str
    scada_tag: str | None
    n_model_keypoints: int
    created_at: dt.datetime


class AssetPage(Out):
    items: list[AssetOut]
    next_cursor: str | None


class ModelKeypointIn(In):
    name: KeypointName
    x: Finite
    y: Finite
    z: Finite


class ModelKeypointsIn(RootModel[list[ModelKeypointIn]]):
    root: list[ModelKeypointIn] = Field(max_length=20000)


class ModelKeypointOut(Out):
    name: str
    x: float
    y: float
    z: float


class ModelKeypointList(Out):
    items: list[ModelKeypointOut]


# ---- cameras -------------------------------------------------------------------------------


def _distortion(name: str, what: str) -> Any:
    limit = DISTORTION_LIMITS[name]
    return Field(
        None,
        ge=-limit,
        le=limit,
        allow_inf_nan=False,
        description=f"OpenCV distortion {what} (on normalised coordinates); omit for 0",
    )


class IntrinsicsIn(In):
    fx: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    fy: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    cx: Finite
    cy: Finite
    k1: float | None = _distortion("k1", "radial r² coefficient")
    k2: float | None = _distortion("k2", "radial r⁴ coefficient")
    p1: float | None = _distortion("p1", "tangential coefficient p1")
    p2: float | None = _distortion("p2", "tangential coefficient p2")
    k3: float | None = _distortion("k3", "radial r⁶ coefficient")


PixelSize = Annotated[int, Field(ge=1, le=65535)]


class CameraIn(In):
    name: Name
    mode: CameraMode
    width: PixelSize
    height: PixelSize
    device: str | None = Field(None, max_length=120)
    preset: str | None = Field(None, max_length=64)
    intrinsics: IntrinsicsIn | None = Field(
        None, description="known intrinsics in pixels; omit to find f (paper 001 §4)"
    )
    dav_threshold_px: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None


class CameraPatch(In):
    name: Name | None = None
    mode: CameraMode | None = None
    width: PixelSize | None = None
    height: PixelSize | None = None
    device: str | None = Field(None, max_length=120)
    preset: str | None = Field(None, max_length=64)
    intrinsics: IntrinsicsIn | None = None
    dav_threshold_px: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None


class CameraOut(Out):
    id: int
    asset_id: int
    site_id: int
    name: str
    mode: str
    width: int
    height: int
    device: str | None
    preset: str | None
    intrinsics: dict[str, float] | None
    dav_threshold_px: float
    n_keypoints: int
    current_registration_id: int | None
    created_at: dt.datetime


class CameraPage(Out):
    items: list[CameraOut]
    next_cursor: str | None


class KeypointIn(In):
    name: KeypointName
    x: Finite = Field(description="pixels from the left edge of the image")
    y: Finite = Field(description="pixels from the top edge of the image")


class KeypointsIn(RootModel[list[KeypointIn]]):
    root: list[KeypointIn] = Field(max_length=20000)


class KeypointOut(Out):
    name: str
    x: float
    y: float
    xn: float
    yn: float


class KeypointList(Out):
    items: list[KeypointOut]


# ---- registration --------------------------------------------------------------------------


class CalibrateIn(In):
    method: Literal["auto", "ternary"] = Field(
        "auto", description="ternary: paper 001 Algorithm 1; auto: faster and robust to outliers"
    )
    f_min: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = 0.4
    f_max: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = 4.0
    max_iterations: int = Field(50, ge=1, le=1000)
    epsilon: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = 1e-5
    overlay_width: Annotated[float, Field(gt=0, le=1e5, allow_inf_nan=False)] | None = Field(
        None, description="metres; default puts the overlay at the keypoints' median depth"
    )
    principal_point: Literal["auto", "centred"] = Field(
        "auto",
        description="auto (method auto, unknown intrinsics): estimate the principal point with "
        "f where the keypoints carry it (≥ 100 inliers spread in depth, well determined, off "
        "centre by ≥ 0.6 % of the width); centred: the paper's camera",
    )
    estimate_k1: bool = Field(
        False,
        description="with principal_point auto: also estimate radial distortion k1 (kept "
        "with the principal point, and only then)",
    )


class Vec3(Out):
    x: float
    y: float
    z: float


class Quat(Out):
    x: float
    y: float
    z: float
    w: float


class Vec2(Out):
    x: float
    y: float


class IntrinsicsOut(Out):
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    k1: float | None = Field(None, description="lens distortion (OpenCV), when the camera has it")
    k2: float | None = None
    p1: float | None = None
    p2: float | None = None
    k3: float | None = None


class ResidualOut(Out):
    name: str
    x: float
    y: float
    dx: float = Field(description="reprojected − observed, px")
    dy: float
    rejected: bool


class PosedCameraOut(Out):
    position: Vec3
    rotation: Quat
    rotation_matrix: list[list[float]]
    vertical_fov_deg: float
    horizontal_fov_deg: float
    lens_shift: Vec2
    axis_mapping: str


class PosedOverlayOut(Out):
    position: Vec3
    rotation: Quat
    rotation_matrix: list[list[float]]
    width: float
    height: float
    distance: float
    corners: list[Vec3]


class WcsPoseOut(Out):
    R_cam_from_world: list[list[float]]
    t_cam_from_world: list[float]
    camera_center: list[float]


class IntrinsicsEstimationOut(Out):
    principal_point_estimated: bool = Field(
        description="true: intrinsics.cx, cy (and k1) were estimated; false: centred model"
    )
    reason: str
    sigma: dict[str, float] = Field(
        description="1-σ uncertainties from (JᵀJ)⁻¹σ̂²: f_px, and cx_px, cy_px (k1) when estimated"
    )


class RegistrationOut(Out):
    id: int
    camera_id: int
    method: str
    created_at: dt.datetime
    created_by: str | None
    current: bool
    elapsed_ms: float
    focal_length_scale: float
    intrinsics: IntrinsicsOut
    d_pnp: float
    ex_pct: float
    ey_pct: float
    n_keypoints: int
    n_inliers: int
    residuals: list[ResidualOut]
    rejected_keypoints: list[str]
    unmatched_keypoints: list[str]
    params: dict[str, Any]
    search_trace: list[list[float]]
    intrinsics_estimation: IntrinsicsEstimationOut | None = Field(
        None, description="method auto: the principal-point step (null when not tried)"
    )
    frame: Frame
    axis_mapping: str
    camera: PosedCameraOut
    overlay: PosedOverlayOut
    wcs: WcsPoseOut


class RegistrationPage(Out):
    items: list[RegistrationOut]
    next_cursor: str | None


class Vec3In(In):
    x: Finite
    y: Finite
    z: Finite


class QuatIn(In):
    x: Finite
    y: Finite
    z: Finite
    w: Finite


class ViewportIn(In):
    width: PixelSize
    height: PixelSize


class ViewerIn(In):
    position: Vec3In
    rotation: QuatIn
    vertical_fov_deg: Annotated[float, Field(gt=0, lt=180, allow_inf_nan=False)]
    viewport: ViewportIn


class QualityIn(In):
    frame: Frame = "unity"
    viewer: ViewerIn


class QualityPointOut(Out):
    name: str | None
    model: Vec2 | None = Field(description="viewport pixels; null when behind the viewer")
    overlay: Vec2 | None
    visible: bool


class QualityOut(Out):
    camera_id: int
    registration_id: int
    frame: Frame
    d_av: float
    dx_pct: float
    dy_pct: float
    n_visible: int
    dav_threshold_px: float
    overlay_visible: bool
    points: list[QualityPointOut]


# ---- tokens ------------------------------------------------------------------------------


class TokenIn(In):
    name: Name
    role: Role


class TokenOut(Out):
    id: int
    name: str
    role: str
    prefix: str
    created_at: dt.datetime
    last_used_at: dt.datetime | None
    revoked_at: dt.datetime | None


class TokenCreatedOut(TokenOut):
    token: str = Field(description="shown once; only its SHA-256 is stored")


class TokenList(Out):
    items: list[TokenOut]


class ApiLinks(Out):
    openapi: str
    openapi_30: str = Field(description="the same spec as OpenAPI 3.0.3, for older generators")
    docs: str
    health: str
    sites: str
    cameras: str
    alarms: str
    scada_report: str
    events: str
    event_stream: str


class ApiIndexOut(Out):
    name: str
    version: str
    auth: str = Field(description="how to authenticate the collections' requests")
    links: ApiLinks = Field(description="paths on this server")


class UserSessionOut(Out):
    id: int
    created_at: dt.datetime
    last_seen_at: dt.datetime = Field(description="updated at most once a minute")
    expires_at: dt.datetime
    user_agent: str = Field(description="the browser's User-Agent at sign-in; binds the session")
    address: str | None = Field(description="the client address at sign-in")
    active: bool
    revoked_at: dt.datetime | None
    end_reason: str | None = Field(
        description="signed out, password changed, role changed, ended by an admin, "
        "user agent changed or address changed"
    )


class UserSessionsQuery(In):
    include_ended: bool = Field(False, description="also the revoked and expired sessions")


class UserSessionList(Out):
    items: list[UserSessionOut]


class SessionsEndedOut(Out):
    username: str
    ended: int = Field(description="how many live sessions were ended")


class HealthOut(Out):
    status: Literal["ok", "degraded"]
    database: Literal["ok", "unavailable"]
    rate_limit: str = Field(
        description='where sign-in attempts are counted: "ok", or "degraded: …" when Redis '
        "does not answer and the database counts instead (status stays 200)"
    )
    version: str


# ---- photos ------------------------------------------------------------------------------

from apiflask.fields import UploadFile  # noqa: E402


class PhotoUploadIn(In):
    file: UploadFile = Field(
        description="JPEG, PNG or TIFF, 8 or 16 bit, the camera's size (checked from the "
        "header, before decoding), at most PHOTO_MAX_BYTES and PHOTO_MAX_PIXELS"
    )
    captured_at: dt.datetime | None = Field(
        None,
        description="camera clock, ISO 8601; without an offset: the site's time zone. Without "
        "it, the EXIF DateTimeOriginal (else DateTime), else the receive time. Either is "
        "refused (422) when later than the server's clock plus PHOTO_MAX_CLOCK_SKEW_S",
    )
    exposure_s: Annotated[float, Field(gt=0, le=3600, allow_inf_nan=False)] | None = None


class PhotoOut(Out):
    id: int
    camera_id: int
    sha256: str
    content_type: str
    width: int
    height: int
    bit_depth: int
    channels: int
    bytes: int
    captured_at: dt.datetime
    captured_at_source: Literal["form", "exif", "received"]
    received_at: dt.datetime
    exposure_s: float | None
    uploaded_by: str | None
    url: str
    thumbnails: list[int]


class PhotoPage(Out):
    items: list[PhotoOut]
    next_cursor: str | None


class PhotoListQuery(In):
    since: dt.datetime | None = Field(None, description="captured_at ≥ since")
    until: dt.datetime | None = Field(None, description="captured_at < until")
    limit: int = Field(50, ge=1, le=500)
    cursor: str | None = Field(None, pattern=r"^[0-9]{1,20}_[0-9]{1,10}$")


class ImageQuery(In):
    max_side: int | None = Field(
        None, ge=16, le=8192, description="a thumbnail whose longer side is this, kept once made"
    )
    undistorted: bool = Field(
        False,
        description="the photo with its camera's lens distortion removed (same K as the "
        "registration, so a pinhole Unity / three.js camera lines it up), kept once made; "
        "the photo itself when the camera has no distortion; not with max_side",
    )
    redirect: bool = Field(
        False,
        description="with S3 storage: answer 302 to a presigned URL of the bytes, valid "
        "PHOTO_PRESIGN_TTL_S seconds (the client fetches them from S3); ignored for file "
        "storage. A matching If-None-Match still answers 304.",
    )


class JobOut(Out):
    id: int
    kind: str
    status: Literal["queued", "running", "done", "failed"]
    progress: float
    stage: str | None = Field(None, description="what the job is doing now, e.g. frame 12/40")
    attempts: int = Field(description="runs started; a run whose worker died counts")
    max_attempts: int
    heartbeat_at: dt.datetime | None = Field(
        None, description="the running worker's last sign of life"
    )
    result: dict[str, Any] | None
    error: str | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    url: str


class SelftestIn(In):
    echo: str | None = Field(None, max_length=200)
    fail: bool = False
    sleep_s: float = Field(
        0.0,
        ge=0.0,
        le=120.0,
        description="stay busy this long, reporting progress (to watch leases and retries)",
    )
