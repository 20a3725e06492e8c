"""Sites, assets, model keypoints, cameras and their keypoints. Services flush; the request
or command boundary commits (STYLE 3)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from sqlalchemy import delete, insert, select
from sqlalchemy.orm import Session

from models import Asset, Camera, Keypoint, ModelKeypoint, Site
from services.errors import Conflict, InvalidInput, NotFound
from services.geometry.calibrated import distortion_vector
from services.geometry.errors import GeometryError
from services.geometry.frames import AxisMapping
from services.pagination import Page, paginate

T = TypeVar("T")


MAX_ID = 2**31 - 1  # ids are 32-bit columns; anything beyond is simply not found


def get_row(session: Session, model: type[T], row_id: int) -> T | None:
    """session.get that answers None for ids no row can have (instead of a driver overflow)."""
    if not 0 < row_id <= MAX_ID:
        return None
    return session.get(model, row_id)


def get_site(session: Session, site_id: int) -> Site:
    site = get_row(session, Site, site_id)
    if site is None:
        raise NotFound(f"site {site_id} does not exist")
    return site


def get_asset(session: Session, asset_id: int) -> Asset:
    asset = get_row(session, Asset, asset_id)
    if asset is None:
        raise NotFound(f"asset {asset_id} does not exist")
    return asset


def get_camera(session: Session, camera_id: int) -> Camera:
    camera = get_row(session, Camera, camera_id)
    if camera is None:
        raise NotFound(f"camera {camera_id} does not exist")
    return camera


def axis_mapping_of(site: Site) -> AxisMapping:
    return AxisMapping.from_spec(site.axis_mapping) if site.axis_mapping else AxisMapping.DEFAULT


def _validated_mapping(spec: dict[str, Any] | None) -> dict[str, Any] | None:
    if spec is None:
        return None
    try:
        return AxisMapping.from_spec(spec).to_spec()
    except GeometryError as exc:
        raise InvalidInput(str(exc), field="axis_mapping") from exc


def create_site(
    session: Session,
    *,
    name: str,
    kind: str,
    description: str | None = None,
    timezone: str = "UTC",
    axis_mapping: dict[str, Any] | None = None,
) -> Site:
    if session.scalar(select(Site.id).where(Site.name == name)) is not None:
        raise Conflict(f"a site named {name!r} exists", field="name")
    site = Site(
        name=name,
        kind=kind,
        description=description,
        timezone=timezone,
        axis_mapping=_validated_mapping(axis_mapping),
    )
    session.add(site)
    session.flush()
    return site


def update_site(session: Session, site_id: int, changes: dict[str, Any]) -> Site:
    site = get_site(session, site_id)
    if "name" in changes and changes["name"] != site.name:
        taken = session.scalar(select(Site.id).where(Site.name == changes["name"]))
        if taken is not None:
            raise Conflict(f"a site named {changes['name']!r} exists", field="name")
    if "axis_mapping" in changes:
        changes["axis_mapping"] = _validated_mapping(changes["axis_mapping"])
    for key, value in changes.items():
        setattr(site, key, value)
    session.flush()
    return site


def list_sites(session: Session, *, limit: int, cursor: str | None) -> Page[Site]:
    return paginate(session, select(Site), Site.id, limit=limit, cursor=cursor)


def create_asset(
    session: Session, site_id: int, *, name: str, kind: str, scada_tag: str | None = None
) -> Asset:
    site = get_site(session, site_id)
    if (
        session.scalar(select(Asset.id).where(Asset.site_id == site.id, Asset.name == name))
        is not None
    ):
        raise Conflict(f"site {site.id} already has an asset named {name!r}", field="name")
    if (
        scada_tag is not None
        and session.scalar(select(Asset.id).where(Asset.scada_tag == scada_tag)) is not None
    ):
        raise Conflict(f"SCADA tag {scada_tag!r} is already mapped to an asset", field="scada_tag")
    asset = Asset(site_id=site.id, name=name, kind=kind, scada_tag=scada_tag)
    session.add(asset)
    session.flush()
    return asset


def list_assets(session: Session, site_id: int, *, limit: int, cursor: str | None) -> Page[Asset]:
    get_site(session, site_id)
    stmt = select(Asset).where(Asset.site_id == site_id)
    return paginate(session, stmt, Asset.id, limit=limit, cursor=cursor)


def _check_unique_names(names: Sequence[str], field: str) -> None:
    seen: set[str] = set()
    for i, name in enumerate(names):
        if name in seen:
            raise InvalidInput(f"duplicate keypoint name {name!r}", field=f"{i}.name")
        seen.add(name)


def _check_finite(values: Iterable[float], index: int, field: str) -> None:
    for value in values:
        if not math.isfinite(value):
            raise InvalidInput("coordinates must be finite numbers", field=f"{index}.{field}")


def replace_model_keypoints(
    session: Session, asset_id: int, points: Sequence[tuple[str, float, float, float]]
) -> list[ModelKeypoint]:
    """Replace the asset's model keypoints (world metres) with `points`."""
    asset = get_asset(session, asset_id)
    _check_unique_names([p[0] for p in points], "name")
    for i, (_, x, y, z) in enumerate(points):
        _check_finite((x, y, z), i, "x")
    session.execute(delete(ModelKeypoint).where(ModelKeypoint.asset_id == asset.id))
    if points:
        session.execute(
            insert(ModelKeypoint),
            [{"asset_id": asset.id, "name": n, "x": x, "y": y, "z": z} for n, x, y, z in points],
        )
    session.expire(asset, ["model_keypoints"])
    session.flush()
    return model_keypoints(session, asset.id)


def model_keypoints(session: Session, asset_id: int) -> list[ModelKeypoint]:
    get_asset(session, asset_id)
    stmt = select(ModelKeypoint).where(ModelKeypoint.asset_id == asset_id)
    return list(session.scalars(stmt.order_by(ModelKeypoint.id)))


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float


def _stored_intrinsics(intrinsics: dict[str, Any] | None) -> dict[str, float] | None:
    """Known intrinsics as kept: {fx, fy, cx, cy} plus the distortion coefficients given
    (k1, k2, p1, p2, k3; an omitted one is 0), validated like the geometry uses them."""
    if intrinsics is None:
        return None
    kept = {k: float(v) for k, v in intrinsics.items() if v is not None}
    try:
        distortion_vector(kept)
    except GeometryError as exc:
        raise InvalidInput(exc.message, field=exc.field) from exc
    return kept


def create_camera(
    session: Session,
    asset_id: int,
    *,
    name: str,
    mode: str,
    width: int,
    height: int,
    device: str | None = None,
    preset: str | None = None,
    intrinsics: dict[str, float] | None = None,
    dav_threshold_px: float | None = None,
) -> Camera:
    asset = get_asset(session, asset_id)
    if (
        session.scalar(select(Camera.id).where(Camera.asset_id == asset.id, Camera.name == name))
        is not None
    ):
        raise Conflict(f"asset {asset.id} already has a camera named {name!r}", field="name")
    camera = Camera(
        asset_id=asset.id,
        name=name,
        mode=mode,
        width=width,
        height=height,
        device=device,
        preset=preset,
        intrinsics=_stored_intrinsics(intrinsics),
        dav_threshold_px=50.0 if dav_threshold_px is None else dav_threshold_px,
    )
    session.add(camera)
    session.flush()
    return camera


def update_camera(session: Session, camera_id: int, changes: dict[str, Any]) -> Camera:
    camera = get_camera(session, camera_id)
    if "name" in changes and changes["name"] != camera.name:
        taken = session.scalar(
            select(Camera.id).where(
                Camera.asset_id == camera.asset_id, Camera.name == changes["name"]
            )
        )
        if taken is not None:
            raise Conflict(
                f"the asset already has a camera named {changes['name']!r}", field="name"
            )
    if ("width" in changes or "height" in changes) and camera.keypoints:
        width = changes.get("width", camera.width)
        height = changes.get("height", camera.height)
        for kp in camera.keypoints:
            if not (0 <= kp.x <= width and 0 <= kp.y <= height):
                raise InvalidInput(
                    f"keypoint {kp.name!r} would fall outside a {width}×{height} image",
                    field="width",
                )
    if "intrinsics" in changes:
        changes = {**changes, "intrinsics": _stored_intrinsics(changes["intrinsics"])}
    for key, value in changes.items():
        setattr(camera, key, value)
    for kp in camera.keypoints:
        kp.xn, kp.yn = kp.x / camera.width, kp.y / camera.height
    session.flush()
    return camera


def list_cameras(
    session: Session,
    *,
    limit: int,
    cursor: str | None,
    asset_id: int | None = None,
    site_id: int | None = None,
) -> Page[Camera]:
    stmt = select(Camera)
    if asset_id is not None:
        stmt = stmt.where(Camera.asset_id == asset_id)
    if site_id is not None:
        stmt = stmt.join(Asset).where(Asset.site_id == site_id)
    return paginate(session, stmt, Camera.id, limit=limit, cursor=cursor)


def replace_keypoints(
    session: Session,
    camera_id: int,
    points: Sequence[tuple[str, float, float]],
    *,
    max_keypoints: int,
) -> list[Keypoint]:
    """Replace the camera's keypoints (pixels, origin at the top-left pixel corner)."""
    camera = get_camera(session, camera_id)
    if len(points) > max_keypoints:
        raise InvalidInput(f"at most {max_keypoints} keypoints per camera", field="keypoints")
    _check_unique_names([p[0] for p in points], "name")
    for i, (_, x, y) in enumerate(points):
        _check_finite((x, y), i, "x")
        if not 0 <= x <= camera.width:
            raise InvalidInput(
                f"x must lie in [0, {camera.width}] (the image width)", field=f"{i}.x"
            )
        if not 0 <= y <= camera.height:
            raise InvalidInput(
                f"y must lie in [0, {camera.height}] (the image height)", field=f"{i}.y"
            )
    session.execute(delete(Keypoint).where(Keypoint.camera_id == camera.id))
    if points:
        w, h = camera.width, camera.height
        session.execute(
            insert(Keypoint),
            [
                {"camera_id": camera.id, "name": n, "x": x, "y": y, "xn": x / w, "yn": y / h}
                for n, x, y in points
            ],
        )
    session.expire(camera, ["keypoints"])
    session.flush()
    return keypoints(session, camera.id)


def keypoints(session: Session, camera_id: int) -> list[Keypoint]:
    get_camera(session, camera_id)
    stmt = select(Keypoint).where(Keypoint.camera_id == camera_id).order_by(Keypoint.id)
    return list(session.scalars(stmt))
