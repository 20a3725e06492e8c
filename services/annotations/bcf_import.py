"""BCF import: a ``.bcfzip`` (BCF 3.0, and the 2.x markup shape where it is the same) read
into the site's annotations (layout and sidecar: services/annotations/bcf.py).

Topics are matched by GUID within the site and updated, or created. The pin comes from our
sidecar, else from the first viewpoint Line's end point, else from casting the viewpoint's
view direction on the site's model or cylinder; a topic without any of these is reported
as skipped. A topic whose fields equal the stored ones within the tolerances of
services/annotations/checks.py is `unchanged` (and is left byte for byte as it was).

Refused with 422 (field `file`, the detail naming the member and the element or key), all
before anything is written: an archive or member that cannot be read (bad CRC, corrupt or
truncated data, encryption, an unknown compression method), members that unpack past
`MAX_MEMBER_BYTES` or together past `MAX_IMPORT_BYTES` (413), XML that is not well-formed or
carries a DTD, a string with a NUL or longer than its column, a date that is not ISO 8601
or not representable in UTC, a number that is not a finite number or lies beyond
±checks.MAX_COORD_M, and a sidecar that is not strict JSON (services/safejson) or whose
values are not what we write. Missing optional elements stay warnings, as before.
"""

from __future__ import annotations

import datetime as dt
import io
import lzma
import math
import re
import uuid
import xml.etree.ElementTree as ET
import zipfile
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Annotation, AnnotationComment, AnnotationPhoto, Camera, Photo, Site
from models.base import utcnow
from services import safejson
from services.annotations import checks, service
from services.annotations.bcf import SIDECAR
from services.annotations.checks import LABEL_MAX, PERSON_MAX, TEXT_MAX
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
MAX_MEMBERS = 100_000
MAX_TOPICS = 10_000
MAX_PHOTO_IDS = 1000  # photos linked from one sidecar
MAX_DETAIL_KEYS = 32  # keys of a sidecar's surface_detail (ours hold one to four)
MAX_DETAIL_TEXT = 200
# What opening the archive or reading a member raises besides our own errors: a bad CRC or
# header (BadZipFile), corrupt deflate/bzip2/lzma data, a truncated member (EOFError), a
# seek past the end (OSError, ValueError), an encrypted member (RuntimeError), an unknown
# compression method (NotImplementedError).
_ZIP_ERRORS = (
    zipfile.BadZipFile,
    zlib.error,
    lzma.LZMAError,
    EOFError,
    OSError,
    RuntimeError,
    NotImplementedError,
    ValueError,
)
_SURFACES = ("mesh", "cylinder", "overlay", "manual")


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


def _string(el: ET.Element | None, name: str, where: str, limit: int) -> str | None:
    """The text of child `name`, checked for NUL and for the length of its column."""
    return checks.clean_text(_text(el, name), f"{where}/{name}", limit, field="file")


def _parse_dt(value: str | None, where: str) -> dt.datetime | None:
    """An ISO 8601 date-time as aware UTC (a naive one is taken as UTC)."""
    if value is None:
        return None
    try:
        parsed = dt.datetime.fromisoformat(value.replace("Z", "+00:00"))
        if parsed.tzinfo is None:
            parsed = parsed.replace(tzinfo=dt.UTC)
        # 0001-01-01T00:00+01:00 and 9999-12-31T23:59-01:00 parse but have no UTC value
        return parsed.astimezone(dt.UTC)
    except (ValueError, OverflowError) as exc:
        raise InvalidInput(
            f"{where}: {value[:64]!r} is not an ISO 8601 date-time within years 1 to 9999 UTC",
            field="file",
        ) from exc


def _number(text: str | None, where: str, *, bound: float = checks.MAX_COORD_M) -> float:
    try:
        value = float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise InvalidInput(f"{where}: {str(text)[:64]!r} is not a number", field="file") from exc
    if not math.isfinite(value) or abs(value) > bound:
        raise InvalidInput(
            f"{where}: {str(text)[:64]!r} is not a finite number within ±{bound:g}", field="file"
        )
    return value


def _vec(el: ET.Element | None, name: str, where: str) -> np.ndarray | None:
    """A BCF point or direction (X, Y, Z children); None when the element is absent."""
    c = _child(el, name)
    if c is None:
        return None
    return np.array([_number(_text(c, k), f"{where}/{name}/{k}") for k in ("X", "Y", "Z")])


class _DoctypeFound(Exception):
    pass


class _NoDoctype(ET.TreeBuilder):
    """A tree builder that stops at a DOCTYPE, whatever the document's encoding: the byte
    test below misses a UTF-16 or UTF-7 `<!DOCTYPE` (and the entities it declares)."""

    def doctype(self, name: str, pubid: str | None, system: str | None) -> None:
        raise _DoctypeFound


def _parse_xml(data: bytes, where: str) -> ET.Element:
    dtd = InvalidInput(f"{where}: DTDs and entities are not accepted", field="file")
    if b"<!DOCTYPE" in data[:2048] or b"<!ENTITY" in data:
        raise dtd
    parser = ET.XMLParser(target=_NoDoctype())
    try:
        parser.feed(data)
        return parser.close()
    except _DoctypeFound:
        raise dtd from None
    except (ET.ParseError, ValueError) as exc:  # ValueError: an encoding expat cannot read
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
        where = f"{path} PerspectiveCamera"
        pos, d, up = (
            _vec(cam, k, where) for k in ("CameraViewPoint", "CameraDirection", "CameraUpVector")
        )
        fov_text, aspect_text = _text(cam, "FieldOfView"), _text(cam, "AspectRatio")
        fov = _number(fov_text, f"{where}/FieldOfView") if fov_text else math.nan
        aspect = _number(aspect_text, f"{where}/AspectRatio") if aspect_text else 4.0 / 3.0
        try:
            vp = make_viewpoint(pos, d, up, fov, aspect)  # type: ignore[arg-type]
        except (GeometryError, ValueError, TypeError) as exc:
            warnings.append(f"viewpoint {name}: {exc}")
    else:
        warnings.append(f"viewpoint {name} has no perspective camera")
    line_end = None
    for line in _children(_child(root, "Lines"), "Line"):
        end = _vec(line, "EndPoint", f"{path} Lines/Line")
        if end is not None:
            line_end = end
            break
    return vp, guid if guid and _GUID.match(guid) else None, line_end


def _read(z: zipfile.ZipFile, name: str) -> bytes:
    """One member's bytes; KeyError when absent, 413 when too large, 422 when unreadable."""
    info = z.getinfo(name)
    if info.file_size > MAX_MEMBER_BYTES:
        raise PayloadTooLarge(f"{name} is larger than {MAX_MEMBER_BYTES:,} bytes", field="file")
    try:
        with z.open(info) as member:
            # never more than the cap, whatever the header claims
            data = member.read(MAX_MEMBER_BYTES + 1)
    except _ZIP_ERRORS as exc:
        raise InvalidInput(f"{name} cannot be read from the archive: {exc}", field="file") from exc
    if len(data) > MAX_MEMBER_BYTES:
        raise PayloadTooLarge(f"{name} is larger than {MAX_MEMBER_BYTES:,} bytes", field="file")
    return data


def _has(z: zipfile.ZipFile, name: str) -> bool:
    try:
        z.getinfo(name)
    except KeyError:
        return False
    return True


def parse_bcf(data: bytes) -> list[ParsedTopic]:
    """Every topic of a ``.bcfzip``. 422 (field `file`) for a broken archive or XML."""
    try:
        z = zipfile.ZipFile(io.BytesIO(data))
    except _ZIP_ERRORS as exc:
        raise InvalidInput(f"the file is not a BCF zip: {exc}", field="file") from exc
    with z:
        infos = z.infolist()
        if len(infos) > MAX_MEMBERS:
            raise PayloadTooLarge(
                f"the BCF archive has {len(infos):,} members; at most {MAX_MEMBERS:,}",
                field="file",
            )
        total = sum(i.file_size for i in infos)
        if total > MAX_IMPORT_BYTES:
            raise PayloadTooLarge("the BCF archive unpacks to too many bytes", field="file")
        names = {i.filename for i in infos}
        if "bcf.version" in names:
            version = _parse_xml(_read(z, "bcf.version"), "bcf.version").get("VersionId", "")
            if not version.startswith(("3.", "2.")):
                raise InvalidInput(f"BCF version {version[:32]!r} is not supported", field="file")
        markups = sorted(n for n in names if n.endswith("/markup.bcf") and n.count("/") == 1)
        if len(markups) > MAX_TOPICS:
            raise PayloadTooLarge(
                f"the BCF archive has {len(markups):,} topics; at most {MAX_TOPICS:,}",
                field="file",
            )
        topics = []
        for name in markups:
            folder = name.split("/", 1)[0]
            topics.append(_parse_topic(z, folder, _parse_xml(_read(z, name), name)))
    return topics


def _index(el: ET.Element) -> int:
    try:
        return int(_text(el, "Index") or 0)
    except ValueError:
        return 0


def _parse_comments(topic: ET.Element, root: ET.Element, where: str) -> list[dict[str, Any]]:
    comment_els = _children(_child(topic, "Comments"), "Comment") or _children(root, "Comment")
    comments = []
    seen: set[str] = set()
    for i, c in enumerate(comment_els):
        at = f"{where} Comment[{i}]"
        text = _string(c, "Comment", at, TEXT_MAX)
        if not text:
            continue
        cguid = (c.get("Guid") or "").lower()
        cguid = cguid if _GUID.match(cguid) else str(uuid.uuid4())
        if cguid in seen:
            raise InvalidInput(f"{at}: comment Guid {cguid} appears twice", field="file")
        seen.add(cguid)
        comments.append(
            {
                "guid": cguid,
                "author": _string(c, "Author", at, PERSON_MAX),
                "text": text,
                "created_at": _parse_dt(_text(c, "Date"), f"{at}/Date"),
                "modified_at": _parse_dt(_text(c, "ModifiedDate"), f"{at}/ModifiedDate"),
                "modified_by": _string(c, "ModifiedAuthor", at, PERSON_MAX),
            }
        )
    return comments


def _parse_topic(z: zipfile.ZipFile, folder: str, root: ET.Element) -> ParsedTopic:
    where = f"{folder}/markup.bcf"
    topic = _child(root, "Topic")
    if topic is None:
        raise InvalidInput(f"{where} has no Topic", field="file")
    guid = (topic.get("Guid") or folder).lower()
    if not _GUID.match(guid):
        raise InvalidInput(f"{folder}: topic Guid {guid[:64]!r} is not a GUID", field="file")
    where = f"{where} Topic"
    warnings: list[str] = []
    status_raw = _norm(topic.get("TopicStatus"))
    status = _STATUS_ALIASES.get(status_raw.replace("_", "")) or _STATUS_ALIASES.get(status_raw)
    if status is None:
        warnings.append(f"unknown status {topic.get('TopicStatus', '')[:64]!r}: open")
        status = "open"
    prio_raw = _norm(_text(topic, "Priority"))
    severity = _SEVERITY_ALIASES.get(prio_raw) if prio_raw else "medium"
    if severity is None:
        warnings.append(f"unknown priority {(_text(topic, 'Priority') or '')[:64]!r}: medium")
        severity = "medium"
    comments = _parse_comments(topic, root, where)
    vp_els = _children(_child(topic, "Viewpoints"), "ViewPoint") or _children(root, "Viewpoints")
    vp_els.sort(key=_index)
    viewpoint = vp_guid = line_end = None
    for vp_el in vp_els:
        viewpoint, vp_guid, line_end = _parse_viewpoint(z, folder, vp_el, warnings)
        if viewpoint is not None:
            break
    sidecar = None
    if _has(z, f"{folder}/{SIDECAR}"):
        sidecar = parse_sidecar(_read(z, f"{folder}/{SIDECAR}"), f"{folder}/{SIDECAR}")
    return ParsedTopic(
        guid=guid,
        title=_string(topic, "Title", where, LABEL_MAX) or "(untitled)",
        status=status,
        severity=severity,
        assignee=_string(topic, "AssignedTo", where, PERSON_MAX),
        note=_string(topic, "Description", where, TEXT_MAX),
        created_at=_parse_dt(_text(topic, "CreationDate"), f"{where}/CreationDate"),
        created_by=_string(topic, "CreationAuthor", where, PERSON_MAX),
        updated_at=_parse_dt(_text(topic, "ModifiedDate"), f"{where}/ModifiedDate"),
        updated_by=_string(topic, "ModifiedAuthor", where, PERSON_MAX),
        comments=comments,
        viewpoint=viewpoint,
        viewpoint_guid=vp_guid,
        line_end=line_end,
        sidecar=sidecar,
        warnings=warnings,
    )


# --------------------------------------------------------------------------- sidecar


def _id(value: Any, where: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidInput(f"{where} must be an integer id", field="file")
    return value


def _surface_detail(value: Any, where: str) -> dict[str, Any]:
    """A flat object of short strings, finite numbers, booleans and nulls (what we write:
    triangle and model hash, cylinder fit and chainage, plane coordinates, a source)."""
    if value is None:
        return {}
    if not isinstance(value, dict) or len(value) > MAX_DETAIL_KEYS:
        raise InvalidInput(
            f"{where} must be an object of at most {MAX_DETAIL_KEYS} keys", field="file"
        )
    clean: dict[str, Any] = {}
    for key, v in value.items():
        name = checks.clean_text(key, f"{where} key", 64, field="file", required=True)
        at = f"{where}.{name}"
        if v is None or isinstance(v, bool):
            clean[name] = v  # type: ignore[index]
        elif isinstance(v, int | float):
            number = checks.finite_number(v, at, field="file")
            clean[name] = v if isinstance(v, int) else number  # type: ignore[index]
        elif isinstance(v, str):
            clean[name] = checks.clean_text(v, at, MAX_DETAIL_TEXT, field="file")  # type: ignore[index]
        else:
            raise InvalidInput(f"{at} must be a string, number, boolean or null", field="file")
    return clean


def parse_sidecar(data: bytes, where: str) -> dict[str, Any]:
    """Our ``avreg-annotation.json``: strict JSON (services/safejson) whose values are checked
    as the columns they fill; 422 naming `where` and the key otherwise."""
    try:
        # non-finite literals parse to inf here, so the check below names their key
        doc = safejson.loads(data, field="file", allow_non_finite=True)
    except InvalidInput as exc:
        raise InvalidInput(f"{where}: {exc.detail}", field="file") from exc
    if not isinstance(doc, dict):
        raise InvalidInput(f"{where} must hold a JSON object", field="file")
    if not doc:
        return {}
    side: dict[str, Any] = {}
    if doc.get("world") is not None:
        side["world"] = checks.coordinates(doc["world"], f"{where}: world", field="file")
    surface = doc.get("surface")
    side["surface"] = surface if surface in _SURFACES else "manual"
    side["surface_detail"] = _surface_detail(doc.get("surface_detail"), f"{where}: surface_detail")
    side["normal"] = None
    if doc.get("normal") is not None:
        n = checks.coordinates(doc["normal"], f"{where}: normal", field="file")
        n = n / max(float(np.max(np.abs(n))), 1e-300)
        norm = float(np.linalg.norm(n))
        if not norm > 0:
            raise InvalidInput(f"{where}: normal must not be zero", field="file")
        side["normal"] = (n / norm).tolist()
    side["distance"] = None
    if doc.get("distance") is not None:
        distance = checks.finite_number(
            doc["distance"], f"{where}: distance", field="file", bound=checks.MAX_DISTANCE_M
        )
        if distance < 0:
            raise InvalidInput(f"{where}: distance must not be negative", field="file")
        side["distance"] = distance
    side["pixel"] = None
    if doc.get("pixel") is not None:
        side["pixel"] = checks.coordinates(doc["pixel"], f"{where}: pixel", field="file", n=2)
    for key in ("camera_id", "photo_id", "registration_id"):
        side[key] = _id(doc.get(key), f"{where}: {key}")
    photo_ids = doc.get("photo_ids")
    if photo_ids is not None and (
        not isinstance(photo_ids, list) or len(photo_ids) > MAX_PHOTO_IDS
    ):
        raise InvalidInput(
            f"{where}: photo_ids must be a list of at most {MAX_PHOTO_IDS} ids", field="file"
        )
    side["photo_ids"] = [_id(v, f"{where}: photo_ids[{i}]") for i, v in enumerate(photo_ids or [])]
    return side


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
