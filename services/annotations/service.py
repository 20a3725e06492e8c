"""Annotations: anomalies pinned in 3D (paper 000; DESIGN §10).

A pixel of a registered photo becomes the ray of paper 001 eqs. 7–8 from the camera centre;
it is cast, in this order of preference, on the site's model mesh, on the latest fitted
tunnel cylinder of the site, and on the photo's overlay rectangle (eqs. 5–14), and the nearest
hit in front of the camera is the pin. Pins can also be placed directly in 3D (a point, or a
ray cast the same way) from a client frame. Everything is stored in WCS; answers are posed in
the frame asked for.

Life cycle: open → in_progress → resolved → verified; any status may go back to open or
in_progress, `verified` only follows `resolved`. Every change is a history row
{field: [old, new]}; events `annotation.created`, `annotation.updated`,
`annotation.commented` are published (announced after commit).
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, joinedload, selectinload

from models import (
    ANNOTATION_SEVERITIES,
    ANNOTATION_STATUSES,
    Annotation,
    AnnotationChange,
    AnnotationComment,
    AnnotationPhoto,
    Camera,
    CylinderFit,
    Photo,
    PointCloud,
    Registration,
    Site,
)
from models.base import utcnow
from services.annotations import checks, site_model
from services.catalog import axis_mapping_of, get_camera, get_row, get_site
from services.errors import Conflict, InvalidInput, NotFound
from services.events import publish
from services.geometry.errors import GeometryError
from services.geometry.frames import (
    AxisMapping,
    axis_mapping_name,
    position_in_frame,
    quaternion_xyzw_from_matrix,
    rotation_in_frame,
    world_camera_from_frame,
    world_from_gltf,
    world_from_unity,
)
from services.geometry.overlay import overlay_rectangle
from services.geometry.rays import (
    RayHit,
    intersect_cylinder,
    intersect_plane,
    occluded_from,
    pixel_ray,
)
from services.geometry.reprojection import BORDER_TOLERANCE_PX, Reprojection, project_points
from services.geometry.viewpoints import (
    Viewpoint,
    direction_in_frame,
    make_viewpoint,
    viewpoint_of_camera,
    world_direction_from_frame,
)
from services.pagination import Page, paginate

FRAMES = ("unity", "gltf", "wcs")
SURFACE_CHOICES = ("auto", "mesh", "cylinder", "overlay")
EDITABLE = ("label", "severity", "status", "assignee", "note")
# A piecewise axis: segments overlap this fraction of their length at the seams, so a ray
# through a bend's outer side is not lost between two finite pieces.
_SEAM_FRACTION = 0.02


# --------------------------------------------------------------------------- surfaces


@dataclass(frozen=True)
class Hit:
    point: np.ndarray  # (3,) WCS
    distance: float
    normal: np.ndarray
    surface: str  # mesh | cylinder | overlay
    detail: dict[str, Any]


def latest_fit(session: Session, site_id: int) -> CylinderFit | None:
    stmt = (
        select(CylinderFit)
        .join(PointCloud, CylinderFit.point_cloud_id == PointCloud.id)
        .where(PointCloud.site_id == site_id, PointCloud.status == "done")
        .order_by(CylinderFit.id.desc())
        .limit(1)
    )
    return session.scalar(stmt)


def _cylinder_hit(fit: CylinderFit, origin: np.ndarray, direction: np.ndarray) -> Hit | None:
    """The fitted tunnel: one infinite cylinder (straight fit) or its chained finite segments
    (piecewise axis, the outer ends left open)."""
    summary = fit.summary or {}
    segments = summary.get("segments") or []
    if fit.mode != "piecewise" or len(segments) <= 1:
        hit = intersect_cylinder(origin, direction, fit.axis_point, fit.axis_direction, fit.radius)
        if hit is None:
            return None
        detail = {"cylinder_fit_id": fit.id, "segment": 0, "chainage_m": hit.detail["chainage"]}
        return Hit(hit.point, hit.distance, hit.normal, "cylinder", detail)
    best: tuple[RayHit, int, float] | None = None
    last = len(segments) - 1
    for i, seg in enumerate(segments):
        length = float(seg["chainage_end_m"]) - float(seg["chainage_start_m"])
        seam = _SEAM_FRACTION * length
        hit = intersect_cylinder(
            origin,
            direction,
            seg["axis_point"],
            seg["axis_direction"],
            float(seg["radius"]),
            s_min=None if i == 0 else -seam,
            s_max=None if i == last else length + seam,
        )
        if hit is not None and (best is None or hit.distance < best[0].distance):
            best = (hit, i, float(seg["chainage_start_m"]) + hit.detail["chainage"])
    if best is None:
        return None
    hit, i, chainage = best
    detail = {"cylinder_fit_id": fit.id, "segment": i, "chainage_m": chainage}
    return Hit(hit.point, hit.distance, hit.normal, "cylinder", detail)


def cast_ray(
    session: Session,
    storage: Any,
    site: Site,
    origin: np.ndarray,
    direction: np.ndarray,
    *,
    surface: str = "auto",
    registration: Registration | None = None,
) -> Hit:
    """The pin of a world ray: the first surface in preference order (mesh, cylinder, overlay)
    that the ray meets in front of its origin. `surface` forces one; `overlay` needs the
    registration whose photo the ray came from. 422 (field `surface`) when nothing is hit."""
    if surface not in SURFACE_CHOICES:
        raise InvalidInput(f"surface must be one of {', '.join(SURFACE_CHOICES)}", field="surface")
    tried: list[str] = []
    if surface in ("auto", "mesh"):
        row = site_model.site_model(session, site.id)
        if row is not None:
            tried.append("the site model")
            h = site_model.mesh_of(storage, row).intersect(origin, direction)
            if h is not None:
                detail = {**h.detail, "model_sha256": row.sha256}
                return Hit(h.point, h.distance, h.normal, "mesh", detail)
        elif surface == "mesh":
            raise InvalidInput(
                f"site {site.id} has no model: PUT /sites/{site.id}/model", field="surface"
            )
    if surface in ("auto", "cylinder"):
        fit = latest_fit(session, site.id)
        if fit is not None:
            tried.append(f"cylinder fit {fit.id}")
            h2 = _cylinder_hit(fit, origin, direction)
            if h2 is not None:
                return h2
        elif surface == "cylinder":
            raise InvalidInput(f"site {site.id} has no fitted cylinder", field="surface")
    if surface in ("auto", "overlay") and registration is not None:
        tried.append("the photo's overlay plane")
        K, R, t = _arrays(registration)
        w, h = registration.intrinsics["width"], registration.intrinsics["height"]
        rect = overlay_rectangle(K, R, t, w, h, overlay_width=registration.overlay["width"])
        R_wc = rect.R_world_from_overlay
        h3 = intersect_plane(
            origin,
            direction,
            rect.center,
            R_wc[:, 2],
            axes=R_wc[:, :2].T,
            half_extent=(rect.width / 2.0, rect.height / 2.0),
        )
        if h3 is not None:
            detail = {"registration_id": registration.id, **h3.detail}
            return Hit(h3.point, h3.distance, h3.normal, "overlay", detail)
    elif surface == "overlay":
        raise InvalidInput("the overlay plane needs a pixel of a registered photo", field="surface")
    what = ", ".join(tried) if tried else "no surface (no model, cylinder or overlay)"
    raise InvalidInput(f"the ray hits no surface; tried {what}", field="surface")


# --------------------------------------------------------------------------- helpers


def _arrays(reg: Registration) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    i = reg.intrinsics
    K = np.array([[i["fx"], 0.0, i["cx"]], [0.0, i["fy"], i["cy"]], [0.0, 0.0, 1.0]])
    R = np.asarray(reg.R_cam_from_world, dtype=float).reshape(3, 3)
    t = np.asarray(reg.t_cam_from_world, dtype=float).reshape(3)
    return K, R, t


def check_frame(frame: str) -> str:
    if frame not in FRAMES:
        raise InvalidInput(f"frame must be one of {', '.join(FRAMES)}", field="frame")
    return frame


def world_point_from_frame(frame: str, point: Any, mapping: AxisMapping) -> np.ndarray:
    p = np.asarray(point, dtype=np.float64).reshape(3)
    if frame == "unity":
        return world_from_unity(p, mapping)
    if frame == "gltf":
        return world_from_gltf(p)
    return p.copy()


def _check_choice(value: str, choices: tuple[str, ...], field: str) -> str:
    if value not in choices:
        raise InvalidInput(f"{field} must be one of {', '.join(choices)}", field=field)
    return value


def _check_text(value: str | None, field: str, limit: int, *, required: bool = False) -> Any:
    return checks.clean_text(value, field, limit, field=field, required=required)


def get_annotation(session: Session, annotation_id: int) -> Annotation:
    row = get_row(session, Annotation, annotation_id)
    if row is None:
        raise NotFound(f"annotation {annotation_id} does not exist")
    return row


def _photo_of(session: Session, photo_id: int, camera_id: int | None = None) -> Photo:
    photo = get_row(session, Photo, photo_id)
    if photo is None:
        raise NotFound(f"photo {photo_id} does not exist", field="photo_id")
    if camera_id is not None and photo.camera_id != camera_id:
        raise InvalidInput(
            f"photo {photo_id} is not a photo of camera {camera_id}", field="photo_id"
        )
    return photo


def _site_of_camera(camera: Camera) -> Site:
    return camera.asset.site


def _record(session: Session, row: Annotation, action: str, changes: dict, by: str | None):
    session.add(AnnotationChange(annotation=row, action=action, changes=changes, by=by))


def _event_data(row: Annotation) -> dict[str, Any]:
    return {
        "annotation_id": row.id,
        "guid": row.guid,
        "site_id": row.site_id,
        "camera_id": row.camera_id,
        "label": row.label,
        "severity": row.severity,
        "status": row.status,
        "world": {"x": row.x, "y": row.y, "z": row.z},
    }


@dataclass(frozen=True)
class NewAnnotation:
    label: str
    severity: str = "medium"
    note: str | None = None
    assignee: str | None = None
    status: str = "open"


def new_row(site: Site, fields: NewAnnotation, point: np.ndarray, by: str | None) -> Annotation:
    return Annotation(
        guid=str(uuid.uuid4()),
        site_id=site.id,
        label=_check_text(fields.label, "label", 200, required=True),
        severity=_check_choice(fields.severity, ANNOTATION_SEVERITIES, "severity"),
        status=_check_choice(fields.status, ANNOTATION_STATUSES, "status"),
        note=_check_text(fields.note, "note", 20000),
        assignee=_check_text(fields.assignee, "assignee", 120),
        x=float(point[0]),
        y=float(point[1]),
        z=float(point[2]),
        created_by=by,
        updated_by=by,
    )


def apply_hit(row: Annotation, hit: Hit) -> None:
    row.surface = hit.surface
    row.surface_detail = hit.detail
    row.normal = [float(v) for v in hit.normal]
    row.distance = float(hit.distance)


def finish_create(session: Session, row: Annotation, by: str | None) -> Annotation:
    session.add(row)
    session.flush()
    if row.photo_id is not None:
        session.add(AnnotationPhoto(annotation=row, photo_id=row.photo_id, attached_by=by))
    _record(session, row, "created", {k: [None, getattr(row, k)] for k in EDITABLE}, by)
    session.flush()
    publish(session, "annotation.created", _event_data(row))
    return row


# --------------------------------------------------------------------------- create


def create_from_pixel(
    session: Session,
    storage: Any,
    camera_id: int,
    x: float,
    y: float,
    fields: NewAnnotation,
    *,
    photo_id: int | None = None,
    surface: str = "auto",
    created_by: str | None = None,
) -> Annotation:
    """Mark pixel (x, y) of the camera's registered view (or of one of its photos, whose size
    may differ from the registration's: the pixel is scaled) and pin it where its ray first
    meets a surface."""
    camera = get_camera(session, camera_id)
    reg = camera.current_registration
    if reg is None:
        raise Conflict(
            f"camera {camera_id} is not registered: POST /cameras/{camera_id}/calibrate first",
            field="camera_id",
        )
    w, h = float(reg.intrinsics["width"]), float(reg.intrinsics["height"])
    img_w, img_h = w, h
    photo = None
    if photo_id is not None:
        photo = _photo_of(session, photo_id, camera.id)
        img_w, img_h = float(photo.width), float(photo.height)
    for name, value, limit in (("x", x, img_w), ("y", y, img_h)):
        # The tolerance of the reprojection's in_image: a pin's own pixel, read back from
        # GET …/annotations (y = −1e-13 at the border on some CPUs), may be marked again.
        tol = BORDER_TOLERANCE_PX
        if not (np.isfinite(value) and -tol <= value <= limit + tol):
            raise InvalidInput(
                f"pixel {name}={value:g} lies outside the image (0..{limit:g})", field=name
            )
    x, y = min(max(x, 0.0), img_w), min(max(y, 0.0), img_h)
    px, py = x * w / img_w, y * h / img_h
    K, R, t = _arrays(reg)
    origin, direction = pixel_ray(K, R, t, (px, py))
    site = _site_of_camera(camera)
    hit = cast_ray(session, storage, site, origin, direction, surface=surface, registration=reg)
    row = new_row(site, fields, hit.point, created_by)
    apply_hit(row, hit)
    row.camera_id = camera.id
    row.registration_id = reg.id
    row.photo_id = photo.id if photo is not None else None
    row.pixel_x, row.pixel_y = float(x), float(y)
    vp = viewpoint_of_camera(K, R, t, w, h)
    row.viewpoint = vp.to_dict()
    row.viewpoint_guid = str(uuid.uuid4())
    return finish_create(session, row, created_by)


@dataclass(frozen=True)
class ViewpointIn:
    """A viewpoint in a client frame: position and either a camera rotation quaternion
    (x, y, z, w, the frame's camera convention) or direction + up vectors."""

    position: tuple[float, float, float]
    vertical_fov_deg: float
    rotation: tuple[float, float, float, float] | None = None
    direction: tuple[float, float, float] | None = None
    up: tuple[float, float, float] | None = None
    aspect_ratio: float | None = None


def viewpoint_from_frame(frame: str, vp: ViewpointIn, mapping: AxisMapping) -> Viewpoint:
    aspect = vp.aspect_ratio if vp.aspect_ratio is not None else 4.0 / 3.0
    if vp.rotation is not None:
        if vp.direction is not None or vp.up is not None:
            raise InvalidInput("give either rotation or direction + up", field="viewpoint.rotation")
        try:
            R_wc, centre = world_camera_from_frame(frame, vp.position, vp.rotation, mapping)
        except GeometryError as exc:
            raise InvalidInput(exc.message, field=exc.field and "viewpoint.rotation") from exc
        return make_viewpoint(centre, R_wc[:, 2], -R_wc[:, 1], vp.vertical_fov_deg, aspect)
    if vp.direction is None or vp.up is None:
        raise InvalidInput("a viewpoint needs rotation, or direction and up", field="viewpoint")
    centre = world_point_from_frame(frame, vp.position, mapping)
    d = world_direction_from_frame(frame, vp.direction, mapping)
    u = world_direction_from_frame(frame, vp.up, mapping)
    try:
        return make_viewpoint(centre, d, u, vp.vertical_fov_deg, aspect)
    except GeometryError as exc:
        raise InvalidInput(exc.message, field=exc.field) from exc


def create_in_3d(
    session: Session,
    storage: Any,
    site_id: int,
    frame: str,
    fields: NewAnnotation,
    *,
    position: tuple[float, float, float] | None = None,
    ray: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None,
    surface: str = "auto",
    viewpoint: ViewpointIn | None = None,
    camera_id: int | None = None,
    photo_id: int | None = None,
    created_by: str | None = None,
) -> Annotation:
    """Pin an annotation placed in a 3D view: at `position` (surface "manual"), or where a
    `ray` (origin, direction) in `frame` first meets the site's model or cylinder."""
    check_frame(frame)
    site = get_site(session, site_id)
    mapping = axis_mapping_of(site)
    if (position is None) == (ray is None):
        raise InvalidInput("give exactly one of position or ray", field="position")
    vp = viewpoint_from_frame(frame, viewpoint, mapping) if viewpoint is not None else None
    if vp is not None:
        checks.check_point(vp.position, "viewpoint.position", field="viewpoint.position")
    if position is not None:
        point = world_point_from_frame(frame, position, mapping)
        checks.check_point(point, "position", field="position")
        hit = None
    else:
        origin = world_point_from_frame(frame, ray[0], mapping)  # type: ignore[index]
        checks.check_point(origin, "ray.origin", field="ray.origin")
        d = world_direction_from_frame(frame, ray[1], mapping)  # type: ignore[index]
        scale = float(np.max(np.abs(d)))
        if not (np.isfinite(scale) and scale > 0):
            raise InvalidInput("ray direction must not be zero", field="ray.direction")
        d = d / scale  # only the direction matters; ‖d‖ of 1e300-sized components overflows
        if surface == "overlay":
            raise InvalidInput("a 3D ray cannot use the overlay plane", field="surface")
        hit = cast_ray(session, storage, site, origin, d, surface=surface)
        point = hit.point
    camera = None
    if camera_id is not None:
        camera = get_camera(session, camera_id)
        if camera.asset.site_id != site.id:
            raise InvalidInput(f"camera {camera_id} is not on site {site.id}", field="camera_id")
    photo = _photo_of(session, photo_id, camera_id) if photo_id is not None else None
    if photo is not None and camera is None:
        camera = get_camera(session, photo.camera_id)
        if camera.asset.site_id != site.id:
            raise InvalidInput(f"photo {photo_id} is not of site {site.id}", field="photo_id")
    row = new_row(site, fields, point, created_by)
    if hit is not None:
        apply_hit(row, hit)
    else:
        row.surface = "manual"
        row.surface_detail = {"frame": frame}
        row.normal = None
        row.distance = float(np.linalg.norm(point - vp.position)) if vp is not None else None
    row.camera_id = camera.id if camera is not None else None
    row.photo_id = photo.id if photo is not None else None
    if vp is not None:
        row.viewpoint = vp.to_dict()
        row.viewpoint_guid = str(uuid.uuid4())
    return finish_create(session, row, created_by)


# --------------------------------------------------------------------------- life cycle


def _check_transition(old: str, new: str) -> None:
    if new == "verified" and old not in ("resolved", "verified"):
        raise InvalidInput(
            f"only a resolved annotation can be verified (it is {old})", field="status"
        )


def update_annotation(
    session: Session, annotation_id: int, changes: dict[str, Any], *, by: str | None
) -> Annotation:
    """Change label, severity, status, assignee or note; one history row for the call."""
    row = get_annotation(session, annotation_id)
    unknown = set(changes) - set(EDITABLE)
    if unknown:
        raise InvalidInput(f"{sorted(unknown)[0]} cannot be changed", field=sorted(unknown)[0])
    clean: dict[str, Any] = {}
    for key, value in changes.items():
        if key == "label":
            clean[key] = _check_text(value, "label", 200, required=True)
        elif key == "severity":
            clean[key] = _check_choice(value, ANNOTATION_SEVERITIES, "severity")
        elif key == "status":
            clean[key] = _check_choice(value, ANNOTATION_STATUSES, "status")
            _check_transition(row.status, clean[key])
        elif key == "assignee":
            clean[key] = _check_text(value, "assignee", 120)
        else:
            clean[key] = _check_text(value, "note", 20000)
    diff = {k: [getattr(row, k), v] for k, v in clean.items() if getattr(row, k) != v}
    if not diff:
        return row
    for key, (_, new) in diff.items():
        setattr(row, key, new)
    row.updated_at = utcnow()
    row.updated_by = by
    _record(session, row, "updated", diff, by)
    session.flush()
    publish(session, "annotation.updated", {**_event_data(row), "changes": diff})
    return row


def add_comment(
    session: Session, annotation_id: int, text: str, *, by: str | None
) -> AnnotationComment:
    row = get_annotation(session, annotation_id)
    body = _check_text(text, "text", 20000, required=True)
    comment = AnnotationComment(annotation=row, guid=str(uuid.uuid4()), author=by, text=body)
    session.add(comment)
    row.updated_at = utcnow()
    row.updated_by = by
    session.flush()
    _record(session, row, "commented", {"comment_id": [None, comment.id]}, by)
    session.flush()
    publish(
        session,
        "annotation.commented",
        {**_event_data(row), "comment_id": comment.id, "author": by, "text": body[:500]},
    )
    return comment


def attach_photo(
    session: Session, annotation_id: int, photo_id: int, *, by: str | None
) -> AnnotationPhoto:
    """Attach a photo of the annotation's site (e.g. a later shot of the same defect)."""
    row = get_annotation(session, annotation_id)
    photo = _photo_of(session, photo_id)
    if photo.camera.asset.site_id != row.site_id:
        raise InvalidInput(f"photo {photo_id} is not of site {row.site_id}", field="photo_id")
    existing = session.scalar(
        select(AnnotationPhoto).where(
            AnnotationPhoto.annotation_id == row.id, AnnotationPhoto.photo_id == photo.id
        )
    )
    if existing is not None:
        return existing
    link = AnnotationPhoto(annotation=row, photo_id=photo.id, attached_by=by)
    session.add(link)
    row.updated_at = utcnow()
    row.updated_by = by
    _record(session, row, "photo_attached", {"photo_id": [None, photo.id]}, by)
    session.flush()
    changes = {"photo_id": [None, photo.id]}
    publish(session, "annotation.updated", {**_event_data(row), "changes": changes})
    return link


def delete_annotation(session: Session, annotation_id: int, *, by: str | None) -> None:
    row = get_annotation(session, annotation_id)
    data = {**_event_data(row), "deleted": True, "by": by}
    session.delete(row)
    session.flush()
    publish(session, "annotation.deleted", data)


@dataclass(frozen=True)
class ListFilters:
    status: str | None = None
    severity: str | None = None
    camera_id: int | None = None
    assignee: str | None = None


def _filtered(site_id: int, filters: ListFilters) -> Any:
    stmt = (
        select(Annotation)
        .where(Annotation.site_id == site_id)
        # One query per relation for the whole page, not one per annotation.
        .options(
            selectinload(Annotation.comments),
            selectinload(Annotation.photos),
            joinedload(Annotation.site),
        )
    )
    if filters.status:
        stmt = stmt.where(Annotation.status == filters.status)
    if filters.severity:
        stmt = stmt.where(Annotation.severity == filters.severity)
    if filters.camera_id:
        stmt = stmt.where(Annotation.camera_id == filters.camera_id)
    if filters.assignee:
        stmt = stmt.where(Annotation.assignee == filters.assignee)
    return stmt


def list_annotations(
    session: Session, site_id: int, filters: ListFilters, *, limit: int, cursor: str | None
) -> Page[Annotation]:
    get_site(session, site_id)
    return paginate(session, _filtered(site_id, filters), Annotation.id, limit=limit, cursor=cursor)


def all_annotations(session: Session, site_id: int, filters: ListFilters) -> list[Annotation]:
    get_site(session, site_id)
    return list(session.scalars(_filtered(site_id, filters).order_by(Annotation.id)))


def history(session: Session, annotation_id: int) -> list[dict[str, Any]]:
    row = get_annotation(session, annotation_id)
    return [
        {"id": c.id, "action": c.action, "changes": c.changes, "by": c.by, "at": c.at}
        for c in row.changes
    ]


# --------------------------------------------------------------------------- presenting


def _xyz(v: Any) -> dict[str, float]:
    return {"x": float(v[0]) + 0.0, "y": float(v[1]) + 0.0, "z": float(v[2]) + 0.0}


def present_viewpoint(vp: Viewpoint, frame: str, mapping: AxisMapping) -> dict[str, Any]:
    """A viewpoint as a client in `frame` applies it: position, camera rotation (the frame's
    camera convention, DESIGN §4), direction, up, vertical FoV and aspect ratio."""
    R = rotation_in_frame(frame, vp.R_world_from_cam, mapping)
    q = quaternion_xyzw_from_matrix(R)
    return {
        "position": _xyz(position_in_frame(frame, vp.position, mapping)),
        "rotation": dict(zip("xyzw", (float(v) + 0.0 for v in q), strict=True)),
        "direction": _xyz(direction_in_frame(frame, vp.direction, mapping)),
        "up": _xyz(direction_in_frame(frame, vp.up, mapping)),
        "vertical_fov_deg": vp.vertical_fov_deg,
        "aspect_ratio": vp.aspect_ratio,
    }


def comment_dict(c: AnnotationComment) -> dict[str, Any]:
    return {
        "id": c.id,
        "guid": c.guid,
        "annotation_id": c.annotation_id,
        "author": c.author,
        "text": c.text,
        "created_at": c.created_at,
        "modified_by": c.modified_by,
        "modified_at": c.modified_at,
    }


def present(row: Annotation, frame: str, *, comments: bool = True) -> dict[str, Any]:
    """The annotation posed in `frame`: `world` always WCS metres, `position` in `frame`."""
    frame = check_frame(frame)
    mapping = axis_mapping_of(row.site)
    world = np.array([row.x, row.y, row.z])
    out: dict[str, Any] = {
        "id": row.id,
        "guid": row.guid,
        "site_id": row.site_id,
        "camera_id": row.camera_id,
        "photo_id": row.photo_id,
        "rig_photo_id": row.rig_photo_id,
        "registration_id": row.registration_id,
        "label": row.label,
        "severity": row.severity,
        "status": row.status,
        "assignee": row.assignee,
        "note": row.note,
        "world": _xyz(world),
        "frame": frame,
        "axis_mapping": axis_mapping_name(frame, mapping),
        "position": _xyz(position_in_frame(frame, world, mapping)),
        "surface": row.surface,
        "surface_detail": row.surface_detail,
        "distance": row.distance,
        "normal": _xyz(direction_in_frame(frame, row.normal, mapping)) if row.normal else None,
        "pixel": {"x": row.pixel_x, "y": row.pixel_y} if row.pixel_x is not None else None,
        "viewpoint": (
            present_viewpoint(Viewpoint.from_dict(row.viewpoint), frame, mapping)
            if row.viewpoint
            else None
        ),
        "viewpoint_guid": row.viewpoint_guid,
        "photos": [
            {
                "photo_id": p.photo_id,
                "url": f"/api/v1/photos/{p.photo_id}",
                "attached_by": p.attached_by,
                "attached_at": p.attached_at,
            }
            for p in row.photos
        ]
        + _rig_photo_views(row),
        "n_comments": len(row.comments),
        "created_by": row.created_by,
        "created_at": row.created_at,
        "updated_by": row.updated_by,
        "updated_at": row.updated_at,
        "url": f"/api/v1/annotations/{row.id}",
    }
    if comments:
        out["comments"] = [comment_dict(c) for c in row.comments]
    return out


def _rig_photo_views(row: Annotation) -> list[dict[str, Any]]:
    """A tour pin's capture photo among its photos (a rig photo is no `photos` row: its
    `rig_photo_id`, its URL and the pin's pixel there, from the pin's `surface_detail`)."""
    source = (row.surface_detail or {}).get("source") if row.rig_photo_id is not None else None
    if not source or source.get("rig_photo_id") != row.rig_photo_id:
        return []
    return [
        {
            "photo_id": None,
            "rig_photo_id": row.rig_photo_id,
            "capture_id": source["capture_id"],
            "camera_index": source["camera_index"],
            "url": source["photo_url"],
            "pixel": source["pixel"],
            "attached_by": row.created_by,
            "attached_at": row.created_at,
        }
    ]


# --------------------------------------------------------------------------- reprojection


@dataclass(frozen=True)
class PinOnCamera:
    """One pin as a camera sees it: where it projects, and whether the site model hides it
    from the camera's centre (``None``: the site has no model mesh, so it cannot be known)."""

    annotation: Annotation
    where: Reprojection
    occluded: bool | None

    @property
    def visible(self) -> bool:
        return self.where.in_image and self.occluded is not True


@dataclass(frozen=True)
class OnCamera:
    """A camera's current registration and the site's pins projected through it."""

    camera: Camera
    registration: Registration
    items: list[PinOnCamera]


def _occlusion(
    session: Session, storage: Any, site_id: int, eye: np.ndarray, points: np.ndarray
) -> list[bool | None]:
    """Per point: hidden from `eye` by the site's model mesh, or None without a mesh. Only the
    mesh counts: a fitted tunnel cylinder is open-ended (infinite for a straight fit), so it
    would hide pins a camera sees through a portal, and from inside a straight tube it hides
    nothing anyway."""
    row = site_model.site_model(session, site_id)
    if row is None:
        return [None] * len(points)
    mesh = site_model.mesh_of(storage, row)
    return [bool(v) for v in occluded_from(eye, points, mesh)]


def reproject_on_camera(
    session: Session, storage: Any, camera_id: int, filters: ListFilters
) -> OnCamera:
    """The pins of the camera's site (filtered) projected through the camera's current
    registration (K, R, t): where each shows on its photos, and whether the site model hides
    it from the camera centre. 409 (field `camera_id`) when the camera is not registered."""
    camera = get_camera(session, camera_id)
    reg = camera.current_registration
    if reg is None:
        raise Conflict(
            f"camera {camera_id} is not registered: POST /cameras/{camera_id}/calibrate first",
            field="camera_id",
        )
    rows = all_annotations(session, camera.asset.site_id, filters)
    if not rows:
        return OnCamera(camera, reg, [])
    K, R, t = _arrays(reg)
    points = np.array([[a.x, a.y, a.z] for a in rows], dtype=np.float64)
    w, h = float(reg.intrinsics["width"]), float(reg.intrinsics["height"])
    where = project_points(K, R, t, points, w, h)
    hidden = _occlusion(session, storage, camera.asset.site_id, -R.T @ t, points)
    items = [PinOnCamera(*z) for z in zip(rows, where, hidden, strict=True)]
    return OnCamera(camera, reg, items)


def present_on_camera(pin: PinOnCamera, frame: str) -> dict[str, Any]:
    """An annotation as seen by one camera: `pixel` is its reprojection there (None behind
    the camera); the pixel it was marked at (on its own camera) is `marked_pixel`; `visible`
    when it is on the photo and the site model does not hide it (`occluded`)."""
    where = pin.where
    out = present(pin.annotation, frame, comments=False)
    out["marked_pixel"] = out["pixel"]
    out["pixel"] = {"x": where.x, "y": where.y} if where.in_front else None
    out["in_front"] = where.in_front
    out["in_image"] = where.in_image
    out["depth"] = where.depth
    out["occluded"] = pin.occluded
    out["visible"] = pin.visible
    return out
