"""BCF 3.0 (buildingSMART BIM Collaboration Format, BCF-XML) export and import of a site's
annotations as a ``.bcfzip``.

Layout written (BCF-XML 3.0):

* ``bcf.version`` — ``<Version VersionId="3.0"/>``;
* ``project.bcfp`` — the site as the project (ProjectId = a UUID derived from the site);
* ``extensions.xml`` — the topic types, statuses, priorities, labels and users used;
* ``<topic guid>/markup.bcf`` — one topic per annotation: Title = label, Priority = severity,
  TopicStatus = status, AssignedTo, Description = note, creation/modification date and
  author, Labels = [label], Comments, Viewpoints;
* ``<topic guid>/<viewpoint guid>.bcfv`` — the viewpoint the pin was made from: a
  PerspectiveCamera (CameraViewPoint, CameraDirection, CameraUpVector, FieldOfView = the
  vertical field of view in degrees, AspectRatio), which for a pixel mark is the photo's real
  registered pose; and a Line from the camera to the pin;
* ``<topic guid>/snapshot.<jpg|png>`` — the photo the pin was marked on, when there is one;
* ``<topic guid>/avreg-annotation.json`` — what BCF has no element for (the pin in WCS, the
  surface hit and its distance, the pixel, cameras and photos). BCF readers ignore it.

BCF coordinates are metres in a right-handed z-up world: our WCS, unchanged.

Import accepts BCF 3.0 (and the 2.x markup shape where it is the same): topics are matched
by GUID within the site and updated, or created. The pin comes from our sidecar, else from
the first viewpoint Line's end point, else from casting the viewpoint's view direction on the
site's model or cylinder; a topic without any of these is reported as skipped.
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
from services.catalog import get_row, get_site
from services.errors import InvalidInput, PayloadTooLarge
from services.events import publish
from services.geometry.errors import GeometryError
from services.geometry.viewpoints import Viewpoint, make_viewpoint
from services.photos.storage import StorageError

BCF_VERSION = "3.0"
SIDECAR = "avreg-annotation.json"
TOPIC_TYPE = "Anomaly"
STATUS_TO_BCF = {
    "open": "Open",
    "in_progress": "In Progress",
    "resolved": "Resolved",
    "verified": "Verified",
}
SEVERITY_TO_BCF = {"low": "Low", "medium": "Medium", "high": "High", "critical": "Critical"}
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
_NS_SITE = uuid.UUID("6b1f6f2e-5d6a-4c1e-9a39-0a7f3b2c4d10")  # UUID5 namespace of site ids
_GUID = re.compile(r"^[a-f0-9]{8}-[a-f0-9]{4}-[a-f0-9]{4}-[a-f0-9]{4}-[a-f0-9]{12}$")
MAX_IMPORT_BYTES = 512 * 1024**2  # uncompressed, all members together
MAX_MEMBER_BYTES = 64 * 1024**2


# --------------------------------------------------------------------------- export


def _dt(value: dt.datetime | None) -> str | None:
    if value is None:
        return None
    return value.astimezone(dt.UTC).isoformat()


def _sub(parent: ET.Element, tag: str, text: Any = None, **attrs: str) -> ET.Element:
    el = ET.SubElement(parent, tag, attrs)
    if text is not None:
        el.text = str(text)
    return el


def _xyz(parent: ET.Element, tag: str, v: Any) -> None:
    el = _sub(parent, tag)
    for name, value in zip(("X", "Y", "Z"), v, strict=True):
        _sub(el, name, repr(float(value)))


def _xml(root: ET.Element) -> bytes:
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


def visinfo_xml(guid: str, vp: Viewpoint, pin: np.ndarray | None) -> bytes:
    """A ``.bcfv``: the perspective camera and, with ``pin``, a line from it to the pin."""
    root = ET.Element("VisualizationInfo", {"Guid": guid})
    cam = _sub(root, "PerspectiveCamera")
    _xyz(cam, "CameraViewPoint", vp.position)
    _xyz(cam, "CameraDirection", vp.direction)
    _xyz(cam, "CameraUpVector", vp.up)
    _sub(cam, "FieldOfView", repr(float(vp.vertical_fov_deg)))
    _sub(cam, "AspectRatio", repr(float(vp.aspect_ratio)))
    if pin is not None:
        lines = _sub(root, "Lines")
        line = _sub(lines, "Line")
        _xyz(line, "StartPoint", vp.position)
        _xyz(line, "EndPoint", pin)
    return _xml(root)


def markup_xml(row: Annotation, snapshot: str | None) -> bytes:
    root = ET.Element("Markup")
    topic = _sub(
        root,
        "Topic",
        Guid=row.guid,
        TopicType=TOPIC_TYPE,
        TopicStatus=STATUS_TO_BCF[row.status],
    )
    _sub(topic, "Title", row.label)
    _sub(topic, "Priority", SEVERITY_TO_BCF[row.severity])
    labels = _sub(topic, "Labels")
    _sub(labels, "Label", row.label)
    _sub(topic, "CreationDate", _dt(row.created_at))
    _sub(topic, "CreationAuthor", row.created_by or "unknown")
    _sub(topic, "ModifiedDate", _dt(row.updated_at))
    if row.updated_by:
        _sub(topic, "ModifiedAuthor", row.updated_by)
    if row.assignee:
        _sub(topic, "AssignedTo", row.assignee)
    if row.note:
        _sub(topic, "Description", row.note)
    if row.comments:
        comments = _sub(topic, "Comments")
        for c in row.comments:
            el = _sub(comments, "Comment", Guid=c.guid)
            _sub(el, "Date", _dt(c.created_at))
            _sub(el, "Author", c.author or "unknown")
            _sub(el, "Comment", c.text)
            if c.modified_at is not None:
                _sub(el, "ModifiedDate", _dt(c.modified_at))
                _sub(el, "ModifiedAuthor", c.modified_by or c.author or "unknown")
    if row.viewpoint and row.viewpoint_guid:
        vps = _sub(topic, "Viewpoints")
        vp = _sub(vps, "ViewPoint", Guid=row.viewpoint_guid)
        _sub(vp, "Viewpoint", f"{row.viewpoint_guid}.bcfv")
        if snapshot:
            _sub(vp, "Snapshot", snapshot)
        _sub(vp, "Index", 0)
    return _xml(root)


def _sidecar(row: Annotation) -> dict[str, Any]:
    return {
        "schema": "avreg-annotation/1",
        "id": row.id,
        "site_id": row.site_id,
        "world": [row.x, row.y, row.z],
        "severity": row.severity,
        "status": row.status,
        "surface": row.surface,
        "surface_detail": row.surface_detail,
        "normal": row.normal,
        "distance": row.distance,
        "pixel": [row.pixel_x, row.pixel_y] if row.pixel_x is not None else None,
        "camera_id": row.camera_id,
        "photo_id": row.photo_id,
        "registration_id": row.registration_id,
        "photo_ids": [p.photo_id for p in row.photos],
        "viewpoint": row.viewpoint,
    }


def _extensions_xml(rows: list[Annotation]) -> bytes:
    root = ET.Element("Extensions")
    for group, tag, values in (
        ("TopicTypes", "TopicType", [TOPIC_TYPE]),
        ("TopicStatuses", "TopicStatus", list(STATUS_TO_BCF.values())),
        ("Priorities", "Priority", list(SEVERITY_TO_BCF.values())),
        ("TopicLabels", "TopicLabel", sorted({r.label for r in rows})),
        (
            "Users",
            "User",
            sorted(
                {
                    u
                    for r in rows
                    for u in (
                        r.created_by or "unknown",
                        r.updated_by,
                        r.assignee,
                        *(c.author or "unknown" for c in r.comments),
                        *(c.modified_by for c in r.comments),
                    )
                    if u
                }
            ),
        ),
    ):
        if values:
            el = _sub(root, group)
            for v in values:
                _sub(el, tag, v)
    return _xml(root)


def _project_xml(site: Site) -> bytes:
    root = ET.Element("ProjectInfo")
    project = _sub(root, "Project", ProjectId=str(uuid.uuid5(_NS_SITE, str(site.id))))
    _sub(project, "Name", site.name)
    return _xml(root)


def _snapshot(storage: Any, session: Session, row: Annotation) -> tuple[str, bytes] | None:
    if row.photo_id is None or storage is None:
        return None
    photo = session.get(Photo, row.photo_id)
    ext = {"image/jpeg": "jpg", "image/png": "png"}.get(photo.content_type if photo else "")
    if photo is None or ext is None:
        return None
    try:
        return f"snapshot.{ext}", storage.get(photo.storage_key)
    except StorageError:
        return None


def export_bcf(
    session: Session, storage: Any, site_id: int, filters: service.ListFilters | None = None
) -> bytes:
    """The site's annotations (optionally filtered) as a BCF 3.0 ``.bcfzip``."""
    site = get_site(session, site_id)
    rows = service.all_annotations(session, site_id, filters or service.ListFilters())
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("bcf.version", _xml(ET.Element("Version", {"VersionId": BCF_VERSION})))
        z.writestr("project.bcfp", _project_xml(site))
        z.writestr("extensions.xml", _extensions_xml(rows))
        for row in rows:
            snap = _snapshot(storage, session, row) if row.viewpoint else None
            z.writestr(f"{row.guid}/markup.bcf", markup_xml(row, snap[0] if snap else None))
            if row.viewpoint and row.viewpoint_guid:
                vp = Viewpoint.from_dict(row.viewpoint)
                pin = np.array([row.x, row.y, row.z])
                visinfo = visinfo_xml(row.viewpoint_guid, vp, pin)
                z.writestr(f"{row.guid}/{row.viewpoint_guid}.bcfv", visinfo)
            if snap:
                z.writestr(f"{row.guid}/{snap[0]}", snap[1])
            z.writestr(f"{row.guid}/{SIDECAR}", json.dumps(_sidecar(row), indent=1))
    return buf.getvalue()


# --------------------------------------------------------------------------- import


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
