"""BCF import: the topics of a ``.bcfzip`` (read and checked by
services/annotations/bcf_read.py) into the site's annotations, in the caller's unit of work.

Topics are matched by GUID within the site and updated, or created. The pin comes from our
sidecar, else from the first viewpoint Line's end point, else from casting the viewpoint's
view direction on the site's model or cylinder; a topic without any of these is reported
as skipped. A topic whose fields equal the stored ones within the tolerances of
services/annotations/checks.py is `unchanged` (and is left byte for byte as it was).
Every refusal happens while reading, so a refused archive writes nothing.
"""

from __future__ import annotations

import uuid
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Annotation, AnnotationComment, AnnotationPhoto, Camera, Photo, Site
from models.base import utcnow
from services.annotations import checks, service
from services.annotations.bcf_read import ParsedTopic, parse_bcf
from services.catalog import get_row, get_site
from services.errors import InvalidInput
from services.events import publish

# --------------------------------------------------------------------------- import


def _owned_camera(session: Session, site: Site, camera_id: int | None) -> int | None:
    if camera_id is None:
        return None
    camera = get_row(session, Camera, camera_id)
    return camera.id if camera is not None and camera.asset.site_id == site.id else None


def _owned_photo(session: Session, site: Site, photo_id: int | None) -> int | None:
    if photo_id is None:
        return None
    photo = get_row(session, Photo, photo_id)
    return photo.id if photo is not None and photo.camera.asset.site_id == site.id else None


def import_bcf(
    session: Session, storage: Any, site_id: int, data: bytes, *, by: str | None
) -> dict[str, Any]:
    """Create or update the site's annotations from a BCF archive (matched by topic GUID)."""
    site = get_site(session, site_id)
    report: dict[str, Any] = {"created": [], "updated": [], "unchanged": [], "skipped": []}
    for t in parse_bcf(data):
        side = t.sidecar or {}
        pin = side.get("world")
        surface_info: dict[str, Any] | None = None
        if pin is None and t.line_end is not None:
            pin = t.line_end
            surface_info = {"surface": "manual", "surface_detail": {"source": "bcf line"}}
        if pin is None and t.viewpoint is not None:
            try:
                hit = service.cast_ray(
                    session, storage, site, t.viewpoint.position, t.viewpoint.direction
                )
            except InvalidInput:
                hit = None
            if hit is not None:
                pin = hit.point
                surface_info = {
                    "surface": hit.surface,
                    "surface_detail": {**hit.detail, "source": "bcf view direction"},
                    "normal": [float(v) for v in hit.normal],
                    "distance": hit.distance,
                }
        if pin is None:
            report["skipped"].append(
                {"guid": t.guid, "title": t.title, "reason": "no pin: no point, line or hit"}
            )
            continue
        row = session.scalar(
            select(Annotation).where(Annotation.site_id == site.id, Annotation.guid == t.guid)
        )
        created = row is None
        before = None if created else _snapshot_fields(row)
        if row is None:
            row = Annotation(guid=t.guid, site_id=site.id, surface="manual", surface_detail={})
            session.add(row)
        _apply_topic(session, site, row, t, pin, side, surface_info)
        session.flush()
        _merge_comments(session, row, t.comments)
        _merge_photos(session, site, row, side.get("photo_ids"), by)
        session.flush()
        if created:
            after = _snapshot_fields(row)
            service._record(session, row, "imported", {k: [None, v] for k, v in after.items()}, by)
            session.flush()
            publish(session, "annotation.created", service._event_data(row))
            report["created"].append(row.id)
        else:
            diff = _changes(row, before)  # type: ignore[arg-type]
            if diff:
                service._record(session, row, "imported", diff, by)
                session.flush()
                data = {**service._event_data(row), "changes": diff}
                publish(session, "annotation.updated", data)
                report["updated"].append(row.id)
            else:
                report["unchanged"].append(row.id)
        if t.warnings:
            report.setdefault("warnings", []).append({"guid": t.guid, "warnings": t.warnings})
    return report


def _snapshot_fields(row: Annotation) -> dict[str, Any]:
    return {
        "label": row.label,
        "severity": row.severity,
        "status": row.status,
        "assignee": row.assignee,
        "note": row.note,
        "world": [row.x, row.y, row.z],
        "viewpoint": row.viewpoint,
        "n_comments": len(row.comments),
        "comments": sorted((c.guid, c.text) for c in row.comments),
        "photo_ids": sorted(p.photo_id for p in row.photos),
    }


def _changes(row: Annotation, before: dict[str, Any]) -> dict[str, list[Any]]:
    """{field: [old, new]} of what the import changed. The pin and the viewpoint count as
    unchanged within the tolerances of checks.py (a re-derived viewpoint may differ in the
    last digit), and are then put back exactly as they were, so "unchanged" is true of the
    stored row too."""
    after = _snapshot_fields(row)
    if checks.same_position(before["world"], after["world"]):
        row.x, row.y, row.z = before["world"]
        after["world"] = before["world"]
    if checks.same_viewpoint(before["viewpoint"], after["viewpoint"]):
        row.viewpoint = before["viewpoint"]
        after["viewpoint"] = before["viewpoint"]
    return {k: [before[k], v] for k, v in after.items() if before[k] != v}


def _apply_topic(
    session: Session,
    site: Site,
    row: Annotation,
    t: ParsedTopic,
    pin: np.ndarray,
    side: dict[str, Any],
    surface_info: dict[str, Any] | None,
) -> None:
    row.label = t.title
    row.severity = t.severity
    row.status = t.status
    row.assignee = t.assignee
    row.note = t.note
    row.x, row.y, row.z = (float(v) for v in checks.check_point(pin, "the pin", field="file"))
    if t.created_at is not None:
        row.created_at = t.created_at
    row.created_by = t.created_by if t.created_by != "unknown" else None
    row.updated_at = t.updated_at or utcnow()
    row.updated_by = t.updated_by
    if side:
        row.surface = side["surface"]
        row.surface_detail = side["surface_detail"]
        row.normal = side["normal"]
        row.distance = side["distance"]
        if side["pixel"] is not None:
            row.pixel_x, row.pixel_y = (float(v) for v in side["pixel"])
        row.camera_id = _owned_camera(session, site, side["camera_id"])
        row.photo_id = _owned_photo(session, site, side["photo_id"])
        reg = side["registration_id"]
        owned = row.camera_id is not None and reg is not None
        row.registration_id = reg if owned and _reg_of(session, reg, row.camera_id) else None
    elif surface_info is not None:
        row.surface = surface_info["surface"]
        row.surface_detail = surface_info["surface_detail"]
        row.normal = surface_info.get("normal")
        row.distance = surface_info.get("distance")
    if t.viewpoint is not None:
        row.viewpoint = t.viewpoint.to_dict()
        row.viewpoint_guid = t.viewpoint_guid or row.viewpoint_guid or str(uuid.uuid4())
        if not side and row.distance is None:
            row.distance = float(np.linalg.norm(pin - t.viewpoint.position))


def _reg_of(session: Session, registration_id: int, camera_id: int) -> bool:
    from models import Registration

    reg = get_row(session, Registration, registration_id)
    return reg is not None and reg.camera_id == camera_id


def _merge_comments(session: Session, row: Annotation, comments: list[dict[str, Any]]) -> None:
    existing = {c.guid: c for c in row.comments}
    for c in comments:
        author = c["author"] if c["author"] != "unknown" else None
        old = existing.get(c["guid"])
        if old is None:
            new = AnnotationComment(annotation=row, guid=c["guid"], author=author, text=c["text"])
            if c["created_at"] is not None:
                new.created_at = c["created_at"]
            new.modified_at = c["modified_at"]
            new.modified_by = c["modified_by"]
            session.add(new)
        else:
            old.text = c["text"]
            old.author = author
            if c["created_at"] is not None:
                old.created_at = c["created_at"]
            old.modified_at = c["modified_at"]
            old.modified_by = c["modified_by"]


def _merge_photos(
    session: Session, site: Site, row: Annotation, photo_ids: list[int] | None, by: str | None
) -> None:
    have = {p.photo_id for p in row.photos}
    for pid in photo_ids or []:
        owned = _owned_photo(session, site, pid)
        if owned is not None and owned not in have:
            session.add(AnnotationPhoto(annotation=row, photo_id=owned, attached_by=by))
            have.add(owned)
