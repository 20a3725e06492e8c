"""Schemas of 360° tours (issue 16 §2): stations along the chainage, their poses in the
answer's `frame`, the panorama sphere for Unity or three.js, levels and neighbours."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from pydantic import Field

from app.api.annotations_schemas import AnnotationFields
from app.api.schemas import Finite, Frame, In, JobOut, Out, PageQuery, Quat, Vec3

CaptureId = Annotated[int, Field(ge=1, le=2**31 - 1)]
Level = Annotated[int, Field(ge=0, le=8)]


class TourIn(In):
    capture_ids: list[CaptureId] = Field(
        min_length=1, max_length=500, description="registered rig captures with their photos"
    )
    name: str | None = Field(None, min_length=1, max_length=120)
    width: int = Field(
        8192, ge=16, le=16384, description="panorama width, px (height = width/2); even"
    )
    method: Literal["feather", "naive"] = Field(
        "feather",
        description="feather: rays cast on the fitted tunnel, exposure gains, feathered seams; "
        "naive: the paper's (a sphere, nearest camera, no gains)",
    )
    exposure_compensation: bool = True
    vignetting: bool = Field(
        True, description="fit the rig's common lens fall-off with the gains (Goldman & Chen)"
    )
    sphere_radius_m: Annotated[float, Field(gt=0, le=10000, allow_inf_nan=False)] = Field(
        10.0, description="where the site has no cylinder fit (and for naive): sphere radius, m"
    )
    tile_size: int = Field(
        1024, ge=64, le=4096, multiple_of=16,
        description="levels wider than this are also stored as square tiles of this size, px",
    )  # fmt: skip


class TilesOut(Out):
    size: int = Field(description="tile edge, px (the last row and column may be narrower)")
    rows: int
    cols: int
    bytes: int = Field(description="all the level's tiles together")
    url_template: str = Field(description="{row} (0 at the top) and {col} (0 at u = 0)")


class LevelOut(Out):
    level: int
    width: int
    height: int
    bytes: int
    url: str
    tiles: TilesOut | None = Field(None, description="null: the level is a single image")


class SphereOut(Out):
    position: Vec3 = Field(description="the station in `frame`")
    rotation: Quat = Field(
        description="rotation of the panorama sphere: Unity, of an inverted sphere whose local "
        "frame is the default mapping's (Skybox/Panoramic UVs); gltf, of a three.js "
        "SphereGeometry scaled (1, 1, -1); wcs, identity"
    )
    skybox_rotation_deg: float | None = Field(
        None, description="Unity Skybox/Panoramic _Rotation (null: the mapping is not about y)"
    )


class NeighboursOut(Out):
    previous: int | None
    next: int | None


class StationWorldOut(Out):
    position: Vec3
    R_world_from_rig: list[list[float]]


class StationOut(Out):
    index: int
    capture_id: int | None
    chainage_m: float = Field(description="along the fitted tunnel (or the captures' path)")
    position: Vec3 = Field(description="the rig centre in `frame`")
    rotation: Quat = Field(description="the rig's orientation in `frame`")
    world: StationWorldOut
    sphere: SphereOut
    neighbours: NeighboursOut
    surface: Literal["cylinder", "sphere"]
    surface_detail: dict[str, Any]
    coverage: float = Field(description="fraction of the panorama seen by a camera")
    photometry: dict[str, Any] = Field(
        description="gains per camera (B, G, R) and the vignetting [c1, c2]: "
        "V(ρ) = exp(c1·ρ² + c2·ρ⁴), ρ from the principal point over the half-diagonal"
    )
    seams: dict[str, Any] = Field(
        description="mean |ΔBGR| across seams, inside cameras, ratio, number of seam pairs"
    )
    levels: list[LevelOut]
    annotations_url: str


class TourOut(Out):
    id: int
    site_id: int
    name: str
    status: Literal["queued", "processing", "done", "failed"]
    error: str | None
    capture_ids: list[int]
    params: dict[str, Any]
    stats: dict[str, Any] | None
    frame: Frame
    axis_mapping: str
    panorama_convention: str
    stations: list[StationOut]
    job: JobOut | None
    created_by: str | None
    created_at: dt.datetime
    finished_at: dt.datetime | None
    url: str


class TourSummaryOut(Out):
    id: int
    site_id: int
    name: str
    status: Literal["queued", "processing", "done", "failed"]
    error: str | None
    n_stations: int
    capture_ids: list[int]
    created_at: dt.datetime
    url: str


class TourPage(Out):
    items: list[TourSummaryOut]
    next_cursor: str | None


class TourAccepted(Out):
    tour: TourOut
    job: JobOut


class PanoramaQuery(In):
    level: Level = Field(0, description="0: full size; 1, 2…: the smaller levels")


class TourAnnotationIn(AnnotationFields):
    u: Finite = Field(description="panorama pixels from the left edge (of level `level`)")
    v: Finite = Field(description="panorama pixels from the top edge")
    level: Level = 0
    surface: Literal["auto", "mesh", "cylinder"] = Field(
        "auto", description="auto: the site model, else the fitted cylinder"
    )


__all__ = ["PageQuery"]
