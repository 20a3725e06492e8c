"""CSV and JSON exports of a site's annotations in a chosen frame (unity, gltf, wcs).

Both carry the pin in the frame (`x, y, z`) and in WCS (`wcs_x, wcs_y, wcs_z`, metres), and
the viewpoint in the frame; JSON holds the full API representation of each annotation."""

from __future__ import annotations

import csv
import io
from typing import Any

from sqlalchemy.orm import Session

from services import safejson
from services.annotations import service
from services.catalog import axis_mapping_of, get_site
from services.geometry.frames import axis_mapping_name

CSV_COLUMNS = (
    "id",
    "guid",
    "label",
    "severity",
    "status",
    "assignee",
    "note",
    "frame",
    "x",
    "y",
    "z",
    "wcs_x",
    "wcs_y",
    "wcs_z",
    "surface",
    "distance_m",
    "camera_id",
    "photo_id",
    "pixel_x",
    "pixel_y",
    "viewpoint_x",
    "viewpoint_y",
    "viewpoint_z",
    "direction_x",
    "direction_y",
    "direction_z",
    "up_x",
    "up_y",
    "up_z",
    "vertical_fov_deg",
    "aspect_ratio",
    "n_comments",
    "created_by",
    "created_at",
    "updated_by",
    "updated_at",
)


def _iso(value: Any) -> str:
    return value.isoformat() if value is not None else ""


def _csv_row(a: dict[str, Any]) -> dict[str, Any]:
    vp = a["viewpoint"] or {}
    row: dict[str, Any] = {k: a.get(k) for k in ("id", "guid", "label", "severity", "status")}
    row.update(
        assignee=a["assignee"] or "",
        note=a["note"] or "",
        frame=a["frame"],
        x=a["position"]["x"],
        y=a["position"]["y"],
        z=a["position"]["z"],
        wcs_x=a["world"]["x"],
        wcs_y=a["world"]["y"],
        wcs_z=a["world"]["z"],
        surface=a["surface"],
        distance_m="" if a["distance"] is None else a["distance"],
        camera_id=a["camera_id"] or "",
        photo_id=a["photo_id"] or "",
        pixel_x=a["pixel"]["x"] if a["pixel"] else "",
        pixel_y=a["pixel"]["y"] if a["pixel"] else "",
        vertical_fov_deg=vp.get("vertical_fov_deg", ""),
        aspect_ratio=vp.get("aspect_ratio", ""),
        n_comments=a["n_comments"],
        created_by=a["created_by"] or "",
        created_at=_iso(a["created_at"]),
        updated_by=a["updated_by"] or "",
        updated_at=_iso(a["updated_at"]),
    )
    for key, prefix in (("position", "viewpoint"), ("direction", "direction"), ("up", "up")):
        for axis in "xyz":
            row[f"{prefix}_{axis}"] = vp[key][axis] if vp else ""
    return row


def export_csv(
    session: Session, site_id: int, frame: str, filters: service.ListFilters | None = None
) -> str:
    rows = service.all_annotations(session, site_id, filters or service.ListFilters())
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(_csv_row(service.present(row, frame, comments=False)))
    return out.getvalue()


def export_json(
    session: Session, site_id: int, frame: str, filters: service.ListFilters | None = None
) -> str:
    site = get_site(session, site_id)
    rows = service.all_annotations(session, site_id, filters or service.ListFilters())
    doc = {
        "site_id": site.id,
        "site": site.name,
        "frame": frame,
        "axis_mapping": axis_mapping_name(frame, axis_mapping_of(site)),
        "units": "metres",
        "items": [service.present(r, frame) for r in rows],
    }
    return safejson.dumps(doc, default=_iso, indent=1)  # never NaN/Infinity in a file
