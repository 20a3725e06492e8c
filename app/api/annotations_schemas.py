"""Schemas of annotations and site models (DESIGN §10). `world` is always WCS metres;
`position`, `viewpoint` and `normal` are in the answer's `frame`."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from apiflask.fields import UploadFile
from pydantic import Field, StringConstraints, model_validator

from app.api.schemas import Finite, Frame, In, Out, PageQuery, QuatIn, Vec3, Vec3In

Severity = Literal["low", "medium", "high", "critical"]
Status = Literal["open", "in_progress", "resolved", "verified"]
Surface = Literal["auto", "mesh", "cylinder", "overlay"]
Label = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=200)]
Person = Annotated[str, StringConstraints(strip_whitespace=True, max_length=120)]
Note = Annotated[str, StringConstraints(max_length=20000)]
Fov = Annotated[float, Field(gt=0, lt=180, allow_inf_nan=False)]
Aspect = Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)]


class AnnotationFields(In):
    label: Label = Field(description="what was found, e.g. 'crack' (BCF Title)")
    severity: Severity = "medium"
    note: Note | None = Field(None, description="free text (BCF Description)")
    assignee: Person | None = None


class PixelAnnotationIn(AnnotationFields):
    x: Finite = Field(description="pixels from the left edge of the photo")
    y: Finite = Field(description="pixels from the top edge of the photo")
    photo_id: int | None = Field(
        None, ge=1, le=2**31 - 1, description="the photo clicked on (default: the camera's view)"
    )
    surface: Surface = Field(
        "auto", description="auto: the site model, else the fitted cylinder, else the overlay"
    )


class ViewpointIn(In):
    position: Vec3In
    rotation: QuatIn | None = Field(None, description="camera rotation in the frame")
    direction: Vec3In | None = Field(None, description="view direction (instead of rotation)")
    up: Vec3In | None = None
    vertical_fov_deg: Fov
    aspect_ratio: Aspect | None = Field(None, description="width / height (default 4/3)")


class RayIn(In):
    origin: Vec3In
    direction: Vec3In


class WorldAnnotationIn(AnnotationFields):
    frame: Frame = Field("unity", description="frame of position, ray and viewpoint")
    position: Vec3In | None = Field(None, description="the pin (give this or ray)")
    ray: RayIn | None = Field(None, description="cast on the site model / cylinder instead")
    surface: Literal["auto", "mesh", "cylinder"] = "auto"
    viewpoint: ViewpointIn | None = None
    camera_id: int | None = Field(None, ge=1, le=2**31 - 1)
    photo_id: int | None = Field(None, ge=1, le=2**31 - 1)

    @model_validator(mode="after")
    def _one_of(self) -> WorldAnnotationIn:
        if (self.position is None) == (self.ray is None):
            raise ValueError("give exactly one of position or ray")
        return self


class AnnotationPatch(In):
    label: Label | None = None
    severity: Severity | None = None
    status: Status | None = None
    assignee: Person | None = None
    note: Note | None = None


class CommentIn(In):
    text: Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=20000)]


class AttachPhotoIn(In):
    photo_id: int = Field(ge=1, le=2**31 - 1)


class AnnotationQuery(PageQuery):
    frame: Frame = "unity"
    status: Status | None = None
    severity: Severity | None = None
    camera_id: int | None = Field(None, ge=1, le=2**31 - 1)
    assignee: Person | None = None


class ExportQuery(In):
    frame: Frame = "unity"
    status: Status | None = None
    severity: Severity | None = None
    camera_id: int | None = Field(None, ge=1, le=2**31 - 1)
    assignee: Person | None = None


class BcfExportQuery(In):
    status: Status | None = None
    severity: Severity | None = None
    camera_id: int | None = Field(None, ge=1, le=2**31 - 1)
    assignee: Person | None = None


class FileIn(In):
    file: UploadFile


class Quat4(Out):
    x: float
    y: float
    z: float
    w: float


class ViewpointOut(Out):
    position: Vec3
    rotation: Quat4 = Field(description="the frame's camera convention (DESIGN §4)")
    direction: Vec3
    up: Vec3
    vertical_fov_deg: float
    aspect_ratio: float


class PixelOut(Out):
    x: float
    y: float


class AnnotationPhotoOut(Out):
    photo_id: int | None = Field(description="a camera photo; null for a tour pin's rig photo")
    rig_photo_id: int | None = Field(
        None, description="a tour pin's capture photo (its rig camera's photo of the station)"
    )
    capture_id: int | None = None
    camera_index: int | None = None
    pixel: dict[str, float] | None = Field(None, description="the pin's pixel on that photo")
    url: str
    attached_by: str | None
    attached_at: dt.datetime


class CommentOut(Out):
    id: int
    guid: str
    annotation_id: int
    author: str | None
    text: str
    created_at: dt.datetime
    modified_by: str | None
    modified_at: dt.datetime | None


class AnnotationOut(Out):
    id: int
    guid: str = Field(description="the BCF topic GUID")
    site_id: int
    camera_id: int | None
    photo_id: int | None
    rig_photo_id: int | None = Field(
        None, description="a tour pin: the station's capture photo that sees it best"
    )
    registration_id: int | None
    label: str
    severity: Severity
    status: Status
    assignee: str | None
    note: str | None
    world: Vec3 = Field(description="the pin, WCS metres (z up)")
    frame: Frame
    axis_mapping: str
    position: Vec3 = Field(description="the pin in `frame`")
    surface: Literal["mesh", "cylinder", "overlay", "manual"]
    surface_detail: dict[str, Any]
    distance: float | None = Field(description="metres from the viewpoint along the ray")
    normal: Vec3 | None = Field(description="surface normal in `frame`, facing the viewer")
    pixel: PixelOut | None
    viewpoint: ViewpointOut | None
    viewpoint_guid: str | None
    photos: list[AnnotationPhotoOut]
    n_comments: int
    comments: list[CommentOut] = Field(default_factory=list)
    created_by: str | None
    created_at: dt.datetime
    updated_by: str | None
    updated_at: dt.datetime
    url: str


class AnnotationPage(Out):
    items: list[AnnotationOut]
    next_cursor: str | None


class CommentList(Out):
    items: list[CommentOut]


class ChangeOut(Out):
    id: int
    action: str
    changes: dict[str, Any]
    by: str | None
    at: dt.datetime


class ChangeList(Out):
    items: list[ChangeOut]


class ImportOut(Out):
    created: list[int]
    updated: list[int]
    unchanged: list[int]
    skipped: list[dict[str, Any]]
    warnings: list[dict[str, Any]] = Field(default_factory=list)


class BoundsOut(Out):
    min: Vec3
    max: Vec3


class SiteModelOut(Out):
    site_id: int
    sha256: str
    format: Literal["glb", "gltf"]
    content_type: str
    filename: str | None
    bytes: int
    n_vertices: int
    n_faces: int
    frame: Literal["gltf"] = Field(description="the file's frame: glTF (y up); WCS = (x, -z, y)")
    axis_mapping: str
    bounds_wcs: BoundsOut
    uploaded_by: str | None
    uploaded_at: dt.datetime
    url: str


class CameraAnnotationQuery(In):
    frame: Frame = "unity"
    status: Status | None = None
    severity: Severity | None = None
    assignee: Person | None = None


class CameraAnnotationOut(AnnotationOut):
    pixel: PixelOut | None = Field(
        description="where the pin shows in THIS camera's image (its current registration), "
        "image px; null when it is behind the camera"
    )
    marked_pixel: PixelOut | None = Field(
        description="the pixel it was marked at, on its own camera (null if placed in 3D)"
    )
    in_front: bool = Field(description="the pin lies in front of this camera")
    in_image: bool = Field(description="in front and inside the image")
    depth: float = Field(description="metres along this camera's optical axis (< 0: behind)")
    occluded: bool | None = Field(
        description="the site model hides the pin from this camera: the ray from the camera "
        "centre towards the pin first meets the model mesh nearer than the pin by more than "
        "max(1 cm, 0.1 % of the distance), so the pin's own surface never hides it; null when "
        "the site has no model mesh (a fitted tunnel cylinder is not used), so it cannot be known"
    )
    visible: bool = Field(
        description="the pin shows on this camera's photo: in front, in the image and not "
        "occluded (with `occluded` null: in front and in the image)"
    )


class CameraAnnotationPage(Out):
    camera_id: int
    site_id: int
    registration_id: int
    width: float = Field(description="the registration's image width (px)")
    height: float = Field(description="the registration's image height (px)")
    items: list[CameraAnnotationOut]
