"""BCF 3.0 (buildingSMART BIM Collaboration Format, BCF-XML) export of a site's annotations
as a ``.bcfzip``.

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

Import: services/annotations/bcf_import.py.
"""

from __future__ import annotations

import datetime as dt
import io
import uuid
import xml.etree.ElementTree as ET
import zipfile
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from models import Annotation, Photo, Site
from services import safejson
from services.annotations import checks, service
from services.catalog import get_site
from services.geometry.viewpoints import Viewpoint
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
_NS_SITE = uuid.UUID("6b1f6f2e-5d6a-4c1e-9a39-0a7f3b2c4d10")  # UUID5 namespace of site ids


# --------------------------------------------------------------------------- export


def _dt(value: dt.datetime | None) -> str | None:
    if value is None:
        return None
    return value.astimezone(dt.UTC).isoformat()


# Characters XML 1.0 cannot carry: ElementTree writes them as they are, and the file no
# longer parses. Annotation strings refuse them (checks.py); a site or user name from
# elsewhere may still hold one, so the export replaces them with U+FFFD.
_NOT_XML = checks.NOT_XML


def _sub(parent: ET.Element, tag: str, text: Any = None, **attrs: str) -> ET.Element:
    el = ET.SubElement(parent, tag, {k: _NOT_XML.sub("\ufffd", v) for k, v in attrs.items()})
    if text is not None:
        el.text = _NOT_XML.sub("\ufffd", str(text))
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
            z.writestr(f"{row.guid}/{SIDECAR}", safejson.dumps(_sidecar(row), indent=1))
    return buf.getvalue()
