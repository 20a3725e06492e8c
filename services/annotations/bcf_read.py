"""BCF archives read, without a database: a ``.bcfzip`` (BCF 3.0, and the 2.x markup shape
where it is the same) into ParsedTopic values, every topic checked before anything is
written (the import: services/annotations/bcf_import.py; the layout and our sidecar:
services/annotations/bcf.py).

Refused with 422 (field `file`, the detail naming the member and the element or key): an
archive or member that cannot be read (bad CRC, corrupt or truncated data, encryption, an
unknown compression method), XML that is not well-formed or carries a DTD (in any
encoding), a string with a NUL or a character XML cannot carry or longer than its column,
a date that is not ISO 8601 or not representable in UTC, a number that is not finite or
lies beyond ±checks.MAX_COORD_M, and a sidecar that is not strict JSON (services/safejson)
or whose values are not what we write. 413: members that unpack past `MAX_MEMBER_BYTES`,
together past `MAX_IMPORT_BYTES`, or too many members or topics. Missing optional elements
stay warnings.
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

from services import safejson
from services.annotations import checks
from services.annotations.bcf import SIDECAR
from services.annotations.checks import LABEL_MAX, PERSON_MAX, TEXT_MAX
from services.errors import InvalidInput, PayloadTooLarge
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
