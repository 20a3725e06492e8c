"""BCF import: a ``.bcfzip`` (BCF 3.0, and the 2.x markup shape where it is the same) read
into the site's annotations (layout and sidecar: services/annotations/bcf.py).

Topics are matched by GUID within the site and updated, or created. The pin comes from our
sidecar, else from the first viewpoint Line's end point, else from casting the viewpoint's
view direction on the site's model or cylinder; a topic without any of these is reported
as skipped.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import re
import uuid
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Annotation, AnnotationComment, AnnotationPhoto, Camera, Photo, Site
from models.base import utcnow
from services.annotations import service
from services.annotations.bcf import SIDECAR
from services.catalog import get_row, get_site
from services.errors import InvalidInput, PayloadTooLarge
from services.events import publish
from services.geometry.errors import GeometryError
from services.geometry.viewpoints import Viewpoint, make_viewpoint

_STATUS_ALIASES = {
    "open": "open",
    "new": "open",
    "reopened": "open",
    "in_progress": "in_progress",
    "inprogress": "in_progress",
    "active": "in_progress",
    "assigned": "in_progress",
    "resolved": "resolved",
    "fixed": "resolved",
    "done": "resolved",
    "verified": "verified",
    "closed": "verified",
}
_SEVERITY_ALIASES = {
    "low": "low",
    "minor": "low",
    "medium": "medium",
    "normal": "medium",
    "moderate": "medium",
    "high": "high",
    "major": "high",
    "critical": "critical",
    "blocker": "critical",
}
_GUID = re.compile(r"^[a-f0-9]{8}-[a-f0-9]{4}-[a-f0-9]{4}-[a-f0-9]{4}-[a-f0-9]{12}$")
MAX_IMPORT_BYTES = 512 * 1024**2  # uncompressed, all members together
MAX_MEMBER_BYTES = 64 * 1024**2


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _child(el: ET.Element | None, name: str) -> ET.Element | None:
    if el is None:
        return None
    for c in el:
        if _local(c.tag) == name:
            return c
    return None


def _children(el: ET.Element | None, name: str) -> list[ET.Element]:
    return [] if el is None else [c for c in el if _local(c.tag) == name]


def _text(el: ET.Element | None, name: str) -> str | None:
    c = _child(el, name)
    if c is None or c.text is None:
        return None
    return c.text.strip() or None


def _parse_dt(value: str | None, where: str) -> dt.datetime | None:
    if value is None:
        return None
    try:
        parsed = dt.datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError as exc:
        raise InvalidInput(
            f"{where}: {value!r} is not an ISO 8601 date-time", field="file"
        ) from exc
    return parsed if parsed.tzinfo else parsed.replace(tzinfo=dt.UTC)


def _vec(el: ET.Element | None, name: str) -> np.ndarray | None:
    c = _child(el, name)
    if c is None:
        return None
    try:
        return np.array([float(_text(c, k) or "nan") for k in ("X", "Y", "Z")])
    except ValueError:
        return None


def _parse_xml(data: bytes, where: str) -> ET.Element:
    if b"<!DOCTYPE" in data[:2048] or b"<!ENTITY" in data:
        raise InvalidInput(f"{where}: DTDs and entities are not accepted", field="file")
    try:
        return ET.fromstring(data)
    except ET.ParseError as exc:
        raise InvalidInput(f"{where} is not well-formed XML: {exc}", field="file") from exc


@dataclass
class ParsedTopic:
    guid: str
    title: str
    status: str
    severity: str
    assignee: str | None
    note: str | None
    created_at: dt.datetime | None
    created_by: str | None
    updated_at: dt.datetime | None
    updated_by: str | None
    comments: list[dict[str, Any]]
    viewpoint: Viewpoint | None
    viewpoint_guid: str | None
    line_end: np.ndarray | None
    sidecar: dict[str, Any] | None
    warnings: list[str] = field(default_factory=list)


def _norm(value: str | None) -> str:
    return re.sub(r"[\s\-]+", "_", (value or "").strip().lower())


def _parse_viewpoint(
    z: zipfile.ZipFile, folder: str, vp_el: ET.Element, warnings: list[str]
) -> tuple[Viewpoint | None, str | None, np.ndarray | None]:
    name = _text(vp_el, "Viewpoint")
    guid = vp_el.get("Guid")
    if not name:
        return None, None, None
    path = f"{folder}/{name}"
    try:
        data = _read(z, path)
    except KeyError:
        warnings.append(f"viewpoint file {name} is missing")
        return None, None, None
    root = _parse_xml(data, path)
    guid = root.get("Guid") or guid
    cam = _child(root, "PerspectiveCamera")
    vp = None
    if cam is not None:
        pos, d, up = (
            _vec(cam, k) for k in ("CameraViewPoint", "CameraDirection", "CameraUpVector")
        )
        try:
            fov = float(_text(cam, "FieldOfView") or "nan")
            aspect = float(_text(cam, "AspectRatio") or 4.0 / 3.0)
            vp = make_viewpoint(pos, d, up, fov, aspect)  # type: ignore[arg-type]
        except (GeometryError, ValueError, TypeError) as exc:
            warnings.append(f"viewpoint {name}: {exc}")
    else:
        warnings.append(f"viewpoint {name} has no perspective camera")
    line_end = None
    for line in _children(_child(root, "Lines"), "Line"):
        end = _vec(line, "EndPoint")
        if end is not None and np.all(np.isfinite(end)):
            line_end = end
            break
    return vp, guid if guid and _GUID.match(guid) else None, line_end


def _read(z: zipfile.ZipFile, name: str) -> bytes:
    info = z.getinfo(name)
    if info.file_size > MAX_MEMBER_BYTES:
        raise PayloadTooLarge(f"{name} is larger than {MAX_MEMBER_BYTES:,} bytes", field="file")
    return z.read(info)


def parse_bcf(data: bytes) -> list[ParsedTopic]:
    """Every topic of a ``.bcfzip``. 422 (field `file`) for a broken archive or XML."""
    try:
        z = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as exc:
        raise InvalidInput(f"the file is not a BCF zip: {exc}", field="file") from exc
    with z:
        total = sum(i.file_size for i in z.infolist())
        if total > MAX_IMPORT_BYTES:
            raise PayloadTooLarge("the BCF archive unpacks to too many bytes", field="file")
        names = set(z.namelist())
        if "bcf.version" in names:
            version = _parse_xml(_read(z, "bcf.version"), "bcf.version").get("VersionId", "")
            if not version.startswith(("3.", "2.")):
                raise InvalidInput(f"BCF version {version!r} is not supported", field="file")
        topics = []
        for name in sorted(n for n in names if n.endswith("/markup.bcf") and n.count("/") == 1):
            folder = name.split("/", 1)[0]
            topics.append(_parse_topic(z, folder, _parse_xml(_read(z, name), name)))
    return topics


def _index(el: ET.Element) -> int:
    try:
        return int(_text(el, "Index") or 0)
    except ValueError:
        return 0


def _parse_topic(z: zipfile.ZipFile, folder: str, root: ET.Element) -> ParsedTopic:
    topic = _child(root, "Topic")
    if topic is None:
        raise InvalidInput(f"{folder}/markup.bcf has no Topic", field="file")
    guid = (topic.get("Guid") or folder).lower()
    if not _GUID.match(guid):
        raise InvalidInput(f"{folder}: topic Guid {guid!r} is not a GUID", field="file")
    warnings: list[str] = []
    status_raw = _norm(topic.get("TopicStatus"))
    status = _STATUS_ALIASES.get(status_raw.replace("_", "")) or _STATUS_ALIASES.get(status_raw)
    if status is None:
        warnings.append(f"unknown status {topic.get('TopicStatus')!r}: open")
        status = "open"
    prio_raw = _norm(_text(topic, "Priority"))
    severity = _SEVERITY_ALIASES.get(prio_raw) if prio_raw else "medium"
    if severity is None:
        warnings.append(f"unknown priority {_text(topic, 'Priority')!r}: medium")
        severity = "medium"
    comment_els = _children(_child(topic, "Comments"), "Comment") or _children(root, "Comment")
    comments = []
    for c in comment_els:
        text = _text(c, "Comment")
        cguid = (c.get("Guid") or "").lower()
        if not text:
            continue
        comments.append(
            {
                "guid": cguid if _GUID.match(cguid) else str(uuid.uuid4()),
                "author": _text(c, "Author"),
                "text": text,
                "created_at": _parse_dt(_text(c, "Date"), f"{folder} comment"),
                "modified_at": _parse_dt(_text(c, "ModifiedDate"), f"{folder} comment"),
                "modified_by": _text(c, "ModifiedAuthor"),
            }
        )
    vp_els = _children(_child(topic, "Viewpoints"), "ViewPoint") or _children(root, "Viewpoints")
    vp_els.sort(key=_index)
    viewpoint = vp_guid = line_end = None
    for vp_el in vp_els:
        viewpoint, vp_guid, line_end = _parse_viewpoint(z, folder, vp_el, warnings)
        if viewpoint is not None:
            break
    sidecar = None
    if f"{folder}/{SIDECAR}" in z.namelist():
        try:
            sidecar = json.loads(_read(z, f"{folder}/{SIDECAR}"))
        except ValueError:
            warnings.append(f"{SIDECAR} is not JSON; ignored")
    return ParsedTopic(
        guid=guid,
        title=_text(topic, "Title") or "(untitled)",
        status=status,
        severity=severity,
        assignee=_text(topic, "AssignedTo"),
        note=_text(topic, "Description"),
        created_at=_parse_dt(_text(topic, "CreationDate"), f"{folder} CreationDate"),
        created_by=_text(topic, "CreationAuthor"),
        updated_at=_parse_dt(_text(topic, "ModifiedDate"), f"{folder} ModifiedDate"),
        updated_by=_text(topic, "ModifiedAuthor"),
        comments=comments,
        viewpoint=viewpoint,
        viewpoint_guid=vp_guid,
        line_end=line_end,
        sidecar=sidecar if isinstance(sidecar, dict) else None,
        warnings=warnings,
    )


def _finite3(value: Any) -> np.ndarray | None:
    try:
        v = np.asarray(value, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        return None
    return v if np.all(np.isfinite(v)) else None


def _owned_camera(session: Session, site: Site, camera_id: Any) -> int | None:
    if not isinstance(camera_id, int):
        return None
    camera = get_row(session, Camera, camera_id)
    return camera.id if camera is not None and camera.asset.site_id == site.id else None


def _owned_photo(session: Session, site: Site, photo_id: Any) -> int | None:
    if not isinstance(photo_id, int):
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
        pin = _finite3(side.get("world"))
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
        after = _snapshot_fields(row)
        if created:
            service._record(session, row, "imported", {k: [None, v] for k, v in after.items()}, by)
            session.flush()
            publish(session, "annotation.created", service._event_data(row))
            report["created"].append(row.id)
        else:
            diff = {k: [before[k], v] for k, v in after.items() if before[k] != v}  # type: ignore[index]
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


def _apply_topic(
    session: Session,
    site: Site,
    row: Annotation,
    t: ParsedTopic,
    pin: np.ndarray,
    side: dict[str, Any],
    surface_info: dict[str, Any] | None,
) -> None:
    row.label = t.title[:200]
    row.severity = t.severity
    row.status = t.status
    row.assignee = t.assignee[:120] if t.assignee else None
    row.note = t.note
    row.x, row.y, row.z = (float(v) for v in pin)
    if t.created_at is not None:
        row.created_at = t.created_at
    row.created_by = t.created_by if t.created_by != "unknown" else None
    row.updated_at = t.updated_at or utcnow()
    row.updated_by = t.updated_by
    if side:
        surface = side.get("surface")
        row.surface = surface if surface in ("mesh", "cylinder", "overlay", "manual") else "manual"
        detail = side.get("surface_detail")
        row.surface_detail = detail if isinstance(detail, dict) else {}
        normal = _finite3(side.get("normal"))
        row.normal = normal.tolist() if normal is not None else None
        distance = side.get("distance")
        row.distance = float(distance) if isinstance(distance, int | float) else None
        pixel = side.get("pixel")
        if (
            isinstance(pixel, list)
            and len(pixel) == 2
            and all(isinstance(v, int | float) for v in pixel)
        ):
            row.pixel_x, row.pixel_y = float(pixel[0]), float(pixel[1])
        row.camera_id = _owned_camera(session, site, side.get("camera_id"))
        row.photo_id = _owned_photo(session, site, side.get("photo_id"))
        reg = side.get("registration_id")
        owned = row.camera_id is not None and isinstance(reg, int)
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
    session: Session, site: Site, row: Annotation, photo_ids: Any, by: str | None
) -> None:
    have = {p.photo_id for p in row.photos}
    for pid in photo_ids if isinstance(photo_ids, list) else []:
        owned = _owned_photo(session, site, pid)
        if owned is not None and owned not in have:
            session.add(AnnotationPhoto(annotation=row, photo_id=owned, attached_by=by))
            have.add(owned)
